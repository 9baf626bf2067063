"""How Table I's RL moves with the gradient-step budget (issue 10: "the budget that closes the gap").

    python benchmarks/budget_curve.py --material soft --alpha 0.1 --seeds 0 1 2 --steps 3000 10000 20000

Run in a repository after a default ``dvc repro`` (it reads
``processed/datasets/<material>-8``, the tracked test goals and
``reports/eval/sim/baseline-<material>.json``). Trains the seeds together
with the stacked trainer (the default ``train`` section, ``n_steps`` = the
largest budget), exports every seed at every budget on the way (the same
run: a 3000-step snapshot of a 20000-step run is the 3000-step run), and
evaluates each snapshot on the test goals with the ``paper``, ``single`` and ``from_source``
protocols (the last from ``raw/sim/<material>``'s recorded starts). Prints, per budget, RL's mean
RMSE with its two-way bootstrap CI over rollouts x goals and the paired difference RL - baseline per goal with
its CI (pipeline/report/stats.py), next to the tuned baseline.
``--relabel-actions cut_pose`` rebuilds the dataset with that relabelling
first (the ablation of ``augment.relabel_actions``); ``--precision fp32``
trains the same runs without bf16 (does bf16 change learning?). Snapshots
and their evaluations go to ``--work`` (default: a temporary folder).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.core.config import Params  # noqa: E402
from pipeline.core.workspace import Workspace  # noqa: E402
from pipeline.dataset.relabel import AugmentConfig, augment_tracked, read_dataset, read_tracked  # noqa: E402
from pipeline.evaluation.evaluate import EvaluationConfigs, EvaluationPaths, evaluate_policy  # noqa: E402
from pipeline.evaluation.policies import trained_source  # noqa: E402
from pipeline.report.inputs import Evaluation, read_evaluation  # noqa: E402
from pipeline.report.stats import goal_matrix, versus_line  # noqa: E402
from pipeline.train.config import TrainConfig  # noqa: E402
from pipeline.train.d3rlpy_backend import TrainResult, TransitionSampler, observation_stats  # noqa: E402
from pipeline.train.export import export_model  # noqa: E402
from pipeline.train.runs import RunSpec  # noqa: E402
from pipeline.train.stacked import StackedConfig, export_run, init_trainer  # noqa: E402

PROTOCOLS = ("paper", "single", "from_source")


def evaluation(path: Path, name: str, material: str) -> Evaluation:
    ev = read_evaluation(path, name, material, "sim")
    if not isinstance(ev, Evaluation):
        raise SystemExit(f"{path}: {ev}")
    return ev


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--material", default="soft")
    parser.add_argument("--ratio", type=int, default=8)
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, nargs="+", default=[3000, 10000, 20000])
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument(
        "--relabel-actions",
        choices=("recorded", "cut_pose"),
        default=None,
        help="rebuild the dataset with this augment.relabel_actions (default: the stage's dataset as it is)",
    )
    parser.add_argument("--n-bootstrap", type=int, default=2000)
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=None, help="override train.execution.precision")
    args = parser.parse_args()
    params = Params.read(REPO / "params.yaml")
    train = params.section(TrainConfig, "train")
    cfg = dataclasses.replace(train.td3plusbc, n_steps=max(args.steps))
    run = train.execution if args.precision is None else dataclasses.replace(train.execution, precision=args.precision)
    workspace = params.section(Workspace, "rig.workspace", optional=True)
    cfgs = EvaluationConfigs.from_params(params)
    cfgs = dataclasses.replace(cfgs, evaluate=dataclasses.replace(cfgs.evaluate, protocols=PROTOCOLS))
    group = f"{args.material}-{args.ratio}"
    tracked = REPO / "processed" / args.material / "tracked"
    if args.relabel_actions is None:
        dataset = read_dataset(REPO / "processed/datasets" / group)
    else:
        augment = dataclasses.replace(params.section(AugmentConfig, "augment"), relabel_actions=args.relabel_actions)
        dataset = augment_tracked(read_tracked(tracked), float(args.ratio), augment)
    specs = [
        RunSpec(f"{group}x-a{args.alpha:g}-s{s}-budget".replace(".", "p"), args.material, float(args.ratio), args.alpha, s)
        for s in args.seeds
    ]
    work = args.work or Path(tempfile.mkdtemp(prefix="budget-curve-"))
    options = StackedConfig(precision=run.precision, device=run.device, torch_threads=run.torch_threads)
    samplers = [TransitionSampler(dataset, workspace) for _ in specs]
    mean, std = observation_stats(samplers[0].observations)
    trainer = init_trainer(cfg, specs, workspace, np.stack([mean] * len(specs)), np.stack([std] * len(specs)), options)
    rngs = [np.random.default_rng(s.seed) for s in specs]
    budgets = sorted(set(args.steps))
    t0 = time.perf_counter()
    for step in range(1, budgets[-1] + 1):
        trainer.update([s.sample(cfg.batch_size, r) for s, r in zip(samplers, rngs, strict=True)])
        if step in budgets:
            for k, spec in enumerate(specs):
                result = TrainResult(export_run(trainer, k, spec, workspace), step, 0, {}, [], 0.0, 0.0, 0)
                export_model(work / f"{step}" / spec.run, result, {"run": dataclasses.asdict(spec)}, {"total_steps": step})
            print(f"step {step}: exported {len(specs)} seeds ({time.perf_counter() - t0:.0f} s)", flush=True)
    baseline = evaluation(REPO / "reports/eval/sim" / f"baseline-{args.material}.json", "baseline", args.material)
    relabel = args.relabel_actions or "as in processed/datasets"
    print(
        f"\n{args.material} {args.ratio}x alpha {args.alpha:g}, seeds {args.seeds}, precision {trainer.precision}, relabel_actions {relabel}; RMSE in m"
    )
    for step in budgets:
        evals = []
        for spec in specs:
            model = work / f"{step}" / spec.run
            out = work / f"{step}" / f"{spec.run}.json"
            paths = EvaluationPaths(tracked, out, None, work / f"{step}" / f"{spec.run}-logs", REPO / "raw/sim" / args.material)
            evaluate_policy(trained_source(spec.run, model, args.material, {}), "sim", paths, cfgs)
            evals.append(evaluation(out, spec.run, args.material))
        for p in PROTOCOLS:
            rl = goal_matrix({ev.name: [(g.episode, g.rmse_m) for g in ev.protocols[p]] for ev in evals})
            base = goal_matrix({"baseline": [(g.episode, g.rmse_m) for g in baseline.protocols[p]]})
            assert rl is not None and base is not None
            print(f"{step:>6} steps  {p:<6}  {versus_line(rl, base, args.n_bootstrap, 0)}", flush=True)
    print(json.dumps({"work": str(work)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
