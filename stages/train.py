"""DVC stage ``train@<run>``: goal-relabelled dataset -> TD3+BC policy.

``python -m stages.train --params params.yaml --run <name> --material soft
--ratio 8 --alpha 2.5 --seed 0 --strategy intra --study aug_sweep
--dataset processed/datasets/soft-8 --out processed/models/<name>``

Shared hyperparameters come from the ``train`` section
(:class:`pipeline.train.TrainConfig`), the workspace bounds from
``rig.workspace`` (the paper's W_k when absent); the per-run values come on
the command line (dvc.yaml's foreach) and are checked as ``train.<key>``.

Checkpoints go to ``--checkpoints`` (default ``<out>/checkpoints``). DVC
deletes a stage's outs before running it, so for a killed ``dvc repro`` to
resume, pass a folder outside the outs (``processed/checkpoints/<run>``) or
mark the out ``persist: true``. A resumed run logs into the same MLflow run.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline import experiment
from pipeline.augment import STATS_FILE, read_dataset
from pipeline.config import ConfigError, from_mapping, load_section, read_params, to_dict
from pipeline.episodes import SchemaError
from pipeline.stage import DataError, make_parser, run_stage
from pipeline.train import (
    CONFIG_FILE,
    METRICS_FILE,
    POLICY_FILE,
    MLflowAdapterFactory,
    RunSpec,
    TrainConfig,
    clear_checkpoints,
    dataset_fingerprint,
    export_model,
    final_metrics,
    read_latest,
    run_fingerprint,
    train_policy,
    versions,
)
from pipeline.workspace import Workspace

OBSERVATION_LAYOUT = "[goal shape (36) | shape (36) | p_l (2) | p_r (2) | o_l | o_r]"
ACTION_LAYOUT = "[p_l^d (2) | p_r^d (2) | o_l^d | o_r^d] = [xl, yl, xr, yr, yaw_l, yaw_r]"


def _number(text: str, key: str, kind: type) -> Any:
    try:
        return kind(text)
    except ValueError:
        raise ConfigError(f"{key}: expected {'an integer' if kind is int else 'a number'}, got {text!r}") from None


def load_workspace(params: Path) -> Workspace:
    """``rig.workspace`` of params.yaml; the paper's bounds when the section is absent."""
    rig = read_params(params).get("rig") or {}
    if "workspace" not in rig:
        return Workspace()
    return from_mapping(Workspace, rig["workspace"], "rig.workspace")


def parse_spec(args: Any) -> RunSpec:
    return from_mapping(
        RunSpec,
        {
            "run": args.run,
            "material": args.material,
            "ratio": _number(args.ratio, "train.ratio", float),
            "alpha": _number(args.alpha, "train.alpha", float),
            "seed": _number(args.seed, "train.seed", int),
            "strategy": args.strategy,
            "study": args.study,
        },
        "train",
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--run", required=True, help="run name (the model folder name)")
    parser.add_argument("--material", required=True)
    parser.add_argument("--ratio", required=True, help="augmentation ratio of the dataset")
    parser.add_argument("--alpha", required=True, help="TD3+BC alpha (> 0)")
    parser.add_argument("--seed", required=True)
    parser.add_argument("--strategy", default="intra", help="goal relabelling the dataset was built with")
    parser.add_argument("--study", required=True, help="MLflow experiment")
    parser.add_argument("--dataset", type=Path, required=True, help="processed/datasets/<material>-<ratio>")
    parser.add_argument("--out", type=Path, required=True, help="processed/models/<run>")
    parser.add_argument("--checkpoints", type=Path, default=None, help="default: <out>/checkpoints")
    args = parser.parse_args(argv)
    cfg = load_section(TrainConfig, "train", args.params)
    workspace = load_workspace(args.params)
    spec = parse_spec(args)
    checkpoints = args.checkpoints or args.out / "checkpoints"
    try:
        dataset = read_dataset(args.dataset)
    except SchemaError as exc:
        raise DataError(str(exc)) from exc

    fingerprint = run_fingerprint(cfg, spec, workspace, dataset_fingerprint(dataset))
    latest = read_latest(checkpoints)
    resume_id = latest.get("mlflow_run_id") if latest and latest.get("fingerprint") == fingerprint else None
    digest, digest_source = experiment.dataset_digest(args.dataset)
    params = {**spec.params(), "train": to_dict(cfg), "workspace": to_dict(workspace)}
    with experiment.stage_run(
        "train",
        spec.study,
        spec.run,
        params,
        tags={"model_dir": str(args.out)},
        inputs=[args.dataset],
        run_id=resume_id,
    ) as run:
        result = train_policy(
            dataset,
            cfg,
            spec,
            workspace,
            checkpoints,
            logger_adapter=MLflowAdapterFactory(run),
            checkpoint_meta={"mlflow_run_id": run.run_id},
        )
        stats_path = args.dataset / STATS_FILE
        config = {
            "train": to_dict(cfg),
            "run": to_dict(spec),
            "workspace": to_dict(workspace),
            "dataset": {
                "path": str(args.dataset),
                "digest": digest,
                "digest_source": digest_source,
                "n_transitions": dataset.n_transitions,
                "n_episodes": dataset.n_episodes,
                "stats": str(stats_path) if stats_path.exists() else None,
            },
            "observation_layout": OBSERVATION_LAYOUT,
            "action_layout": ACTION_LAYOUT,
            "mlflow_run_id": run.run_id,
            "git_commit": experiment.git_commit()[0],
            "versions": versions(),
        }
        metrics = final_metrics(result)
        export_model(args.out, result, config, metrics)
        run.log_metrics(
            {
                **{f"final/{k}": v for k, v in metrics["losses"].items()},
                "perf/steps_per_s": metrics["steps_per_s"],
                "perf/wall_s": metrics["wall_s"],
            },
            step=result.total_steps,
        )
        for name in (CONFIG_FILE, METRICS_FILE, POLICY_FILE):
            run.log_artifact(args.out / name)
    if not cfg.keep_checkpoints:
        clear_checkpoints(checkpoints)
    resumed = f", resumed from step {result.resumed_from_step}" if result.resumed_from_step else ""
    print(f"{args.out}: {result.total_steps} steps{resumed}, {result.steps_per_s:.1f} steps/s, {result.wall_s:.0f} s")


if __name__ == "__main__":
    sys.exit(run_stage(main))
