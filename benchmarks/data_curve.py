"""How Table I's RL moves with the number of training episodes (issue 11, item 6; prints figures, not a test).

    python -m pipeline.tools.preset data_curve --repro -- track@soft      # in .presets/data_curve/ (use --root there)
    python benchmarks/data_curve.py --counts 90 250 1000 --selection <default run>/reports/selection/soft.json

Reads the tracked folder of the ``data_curve`` profile (1040 soft episodes,
the last 40 held out). For each count N it builds the ``ratio``x dataset from
the **first N training episodes** (``augment`` section as in params.yaml),
trains the seeds together with the stacked trainer (the ``train`` section:
same steps, batch and network at every N), and evaluates every seed on the
same 40 test goals with the ``paper`` and ``single`` protocols. The tuned
baseline (``--selection``: a k/gain selection made on selection goals, by
default the default run's), ``do_nothing`` and ``end_pose_replay`` are
evaluated once on the same goals. Prints per N RL's mean RMSE with its
two-way bootstrap CI over seeds x goals and the paired RL - baseline
difference with its CI (pipeline/report/stats.py), and the wall time of the
dataset, training and evaluation. Models and logs go to ``--work``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.core.config import Params  # noqa: E402
from pipeline.core.workspace import Workspace  # noqa: E402
from pipeline.dataset.relabel import AugmentConfig, GoalDataset, TrackedSet, augment_tracked, read_tracked  # noqa: E402
from pipeline.evaluation.evaluate import EvaluationConfigs, EvaluationPaths, evaluate_policy  # noqa: E402
from pipeline.evaluation.policies import PolicySource, baseline_source, reference_source, trained_source  # noqa: E402
from pipeline.evaluation.servo import BaselineConfig  # noqa: E402
from pipeline.evaluation.tuning import apply_selection, read_selection  # noqa: E402
from pipeline.report.inputs import Evaluation, read_evaluation  # noqa: E402
from pipeline.report.stats import goal_matrix, versus_line  # noqa: E402
from pipeline.train.config import TrainConfig  # noqa: E402
from pipeline.train.export import export_model  # noqa: E402
from pipeline.train.runs import RunSpec  # noqa: E402
from pipeline.train.stacked import StackedConfig, train_group  # noqa: E402

PROTOCOLS = ("paper", "single")


def first_train_episodes(tracked: TrackedSet, n: int) -> TrackedSet:
    """The first ``n`` training episodes in collection order (sessions kept)."""
    if n > len(tracked.train_ids):
        raise SystemExit(f"{tracked.folder}: {len(tracked.train_ids)} training episodes, fewer than {n}")
    keep = tracked.train_ids[:n]
    return dataclasses.replace(tracked, episodes={k: tracked.episodes[k] for k in keep}, train_ids=keep)


def read_setup(
    root: Path, steps: int | None, protocols: tuple[str, ...] | None
) -> tuple[Params, TrainConfig, Workspace, EvaluationConfigs]:
    """``root``'s params: the train section (``steps`` overriding ``td3plusbc.n_steps``), the workspace, and the
    evaluation sections with ``protocols`` as the test protocols (None: ``evaluate.selection_protocols``)."""
    params = Params.read(root / "params.yaml")
    cfg = params.section(TrainConfig, "train")
    if steps is not None:
        cfg = dataclasses.replace(cfg, td3plusbc=dataclasses.replace(cfg.td3plusbc, n_steps=steps))
    workspace = params.section(Workspace, "rig.workspace", optional=True)
    cfgs = EvaluationConfigs.from_params(params)
    chosen = tuple(cfgs.evaluate.selection_protocols) if protocols is None else protocols
    return params, cfg, workspace, dataclasses.replace(cfgs, evaluate=dataclasses.replace(cfgs.evaluate, protocols=chosen))


def train_and_export(
    dataset: GoalDataset, specs: list[RunSpec], cfg: TrainConfig, workspace: Workspace, folder: Path
) -> tuple[dict[str, Path], float]:
    """Train ``specs`` together on ``dataset`` (:func:`pipeline.train.stacked.train_group`, checkpoints under
    ``folder``), export each to ``folder/<run>``; the model folders and the training wall time."""
    run = cfg.execution
    options = StackedConfig(precision=run.precision, device=run.device, torch_threads=run.torch_threads)
    t0 = time.perf_counter()
    results = train_group([dataset] * len(specs), specs, cfg.td3plusbc, workspace, folder / "checkpoints", options)
    wall = time.perf_counter() - t0
    models = {}
    for spec, result in zip(specs, results, strict=True):
        models[spec.run] = folder / spec.run
        export_model(models[spec.run], result, {"run": dataclasses.asdict(spec)}, {"total_steps": result.total_steps})
    return models, wall


def evaluate(source: PolicySource, tracked: Path, out: Path, cfgs: EvaluationConfigs, material: str) -> Evaluation:
    paths = EvaluationPaths(tracked, out / f"{source.name}.json", None, out / f"{source.name}-logs")
    evaluate_policy(source, "sim", paths, cfgs)
    ev = read_evaluation(paths.out_json, source.name, material, "sim")
    if not isinstance(ev, Evaluation):
        raise SystemExit(f"{paths.out_json}: {ev}")
    return ev


def matrix(evals: list[Evaluation], protocol: str):  # noqa: ANN201 - pipeline.report.stats.GoalMatrix
    m = goal_matrix({ev.name: [(g.episode, g.rmse_m) for g in ev.protocols[protocol]] for ev in evals})
    assert m is not None
    return m


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("."), help="the data_curve run (its params.yaml and processed/)")
    parser.add_argument("--material", default="soft")
    parser.add_argument("--counts", type=int, nargs="+", default=[90, 250, 1000])
    parser.add_argument("--ratio", type=float, default=8.0)
    parser.add_argument("--alpha", type=float, default=0.1, help="the alpha the default run selected on its selection goals")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=None, help="default: train.td3plusbc.n_steps")
    parser.add_argument(
        "--selection", type=Path, default=None, help="the baseline's k/gain selection (reports/selection/<material>.json)"
    )
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--n-bootstrap", type=int, default=2000)
    args = parser.parse_args()
    params, cfg, workspace, cfgs = read_setup(args.root, args.steps, PROTOCOLS)
    augment = params.section(AugmentConfig, "augment")
    tracked_dir = args.root / "processed" / args.material / "tracked"
    tracked = read_tracked(tracked_dir)
    work = args.work or Path(tempfile.mkdtemp(prefix="data-curve-"))
    print(f"{tracked_dir}: {len(tracked.train_ids)} training episodes, {len(tracked.test_ids)} test; work in {work}", flush=True)

    base_cfg = params.section(BaselineConfig, "baseline")
    if args.selection is not None:
        base_cfg = apply_selection(base_cfg, read_selection(args.selection, args.material))
    rate = cfgs.evaluate.policy_rate_hz
    references = {
        "baseline": evaluate(baseline_source(base_cfg, rate, args.material), tracked_dir, work, cfgs, args.material),
        "do_nothing": evaluate(reference_source("do_nothing", args.material), tracked_dir, work, cfgs, args.material),
        "end_pose_replay": evaluate(reference_source("end_pose_replay", args.material), tracked_dir, work, cfgs, args.material),
    }
    rows = []
    for n in args.counts:
        t0 = time.perf_counter()
        dataset = augment_tracked(first_train_episodes(tracked, n), args.ratio, augment)
        t_data = time.perf_counter() - t0
        specs = [
            RunSpec(f"{args.material}-n{n}-a{args.alpha:g}-s{s}".replace(".", "p"), args.material, args.ratio, args.alpha, s)
            for s in args.seeds
        ]
        models, t_train = train_and_export(dataset, specs, cfg, workspace, work / f"n{n}")
        t2 = time.perf_counter()
        evals = [
            evaluate(
                trained_source(spec.run, models[spec.run], args.material, {}), tracked_dir, work / f"n{n}", cfgs, args.material
            )
            for spec in specs
        ]
        t_eval = time.perf_counter() - t2
        print(
            f"N={n}: {dataset.n_episodes} relabelled episodes, {dataset.n_transitions} transitions; "
            f"dataset {t_data:.0f} s, train {len(specs)} x {cfg.td3plusbc.n_steps} steps {t_train:.0f} s, evaluate {t_eval:.0f} s",
            flush=True,
        )
        rows.append((n, evals))

    print(f"\n{args.material} {args.ratio:g}x alpha {args.alpha:g}, seeds {args.seeds}, {cfg.td3plusbc.n_steps} steps; RMSE in m")
    for p in PROTOCOLS:
        base = matrix([references["baseline"]], p)
        refs = "  ".join(f"{name} {matrix([ev], p).values.mean():.4f}" for name, ev in references.items())
        print(f"{p}: {refs}")
        for n, evals in rows:
            rl = matrix(evals, p)
            print(f"  N={n:>5}  {versus_line(rl, base, args.n_bootstrap, 0)}", flush=True)
    print(json.dumps({"work": str(work)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
