"""Evaluation wall time over worker processes (prints figures; not a test).

``python benchmarks/eval_speed.py --run-dir <a default run> [--model processed/models/soft-8/soft-8x-sel-s1]
[--material soft] [--workers 1 2] [--mode sim]``

Evaluates one policy on the test protocols of ``params.yaml``'s ``evaluate``
section, as ``evaluate_sim@<run>`` does, once per worker count, into a
temporary folder; prints the wall time of each, the speed-up, and whether the
logs are byte-identical to those of the first count (they must be:
``pipeline/evaluation/parallel.py``). Run it in a folder that holds a default
run (its tracked goals and a trained model); ``--policy do_nothing`` or
``baseline`` need no model.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from pipeline.core.config import Params
from pipeline.evaluation.evaluate import EvaluationConfigs, EvaluationPaths, evaluate_policy
from pipeline.evaluation.policies import baseline_source, reference_source, trained_source
from pipeline.evaluation.rollout import load_online_tracker
from pipeline.evaluation.servo import BaselineConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", type=Path, default=Path("."))
    parser.add_argument("--params", type=Path, default=None, help="default: <run-dir>/params.yaml")
    parser.add_argument("--material", default="soft")
    parser.add_argument("--model", default="processed/models/soft-8/soft-8x-sel-s1", help="relative to --run-dir")
    parser.add_argument("--policy", choices=["model", "baseline", "do_nothing"], default="model")
    parser.add_argument("--mode", choices=["sim", "robot"], default="sim")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    root = args.run_dir
    params = Params.read(args.params or root / "params.yaml")
    base = EvaluationConfigs.from_params(params)
    if args.policy == "model":
        source = trained_source(Path(args.model).name, root / args.model, args.material, {})
    elif args.policy == "baseline":
        cfg = params.section(BaselineConfig, "baseline")
        source = baseline_source(cfg, base.evaluate.policy_rate_hz, args.material)
    else:
        source = reference_source("do_nothing", args.material)
    tracked = root / "processed" / args.material / "tracked"
    first: dict[str, bytes] | None = None
    first_wall = None
    with tempfile.TemporaryDirectory() as tmp:
        for workers in args.workers:
            cfgs = dataclasses.replace(base, evaluate=dataclasses.replace(base.evaluate, workers=workers))
            out = Path(tmp) / f"w{workers}"
            paths = EvaluationPaths(tracked, out / "metrics.json", None, out / "logs")
            tracker = load_online_tracker(params, args.material, base.sim.camera) if args.mode == "robot" else None
            t0 = time.perf_counter()
            metrics = evaluate_policy(source, args.mode, paths, cfgs, tracker=tracker)
            wall = time.perf_counter() - t0
            logs = {p.name: p.read_bytes() for p in sorted(paths.log_dir.glob("*.mcap"))}
            same = "reference" if first is None else ("byte-identical" if logs == first else "DIFFERENT")
            first = first if first is not None else logs
            first_wall = first_wall or wall
            print(
                f"workers={workers}: {wall:6.1f} s wall for {metrics['sim_time_s']:.0f} s simulated "
                f"({len(logs)} sequences), {first_wall / wall:.2f}x, logs {same}, paper RMSE {metrics['rmse_mean']:.4f}"
            )


if __name__ == "__main__":
    main()
