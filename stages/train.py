"""DVC stage ``train@<run>``: goal-relabelled dataset -> TD3+BC policy.

``python -m stages.train --params params.yaml --run <name>
--dataset processed/datasets/soft-8 --out processed/models/<name>``

Shared hyperparameters come from the ``train`` section
(:class:`pipeline.train.TrainConfig`), the workspace bounds from
``rig.workspace`` (the paper's W_k when absent), and the run's own values
(material, ratio, α, seed, strategy, study) from its ``experiments.<name>``
entry (:class:`pipeline.runs.RunSpec`), the one param dvc.yaml lists per run.
A run whose ``strategy`` differs from the dataset's ``augment.strategy`` is
refused, as is a dataset of another material or ratio.

Checkpoints go to ``--checkpoints`` (default ``<out>.checkpoints``, beside the
model folder, which is swapped in whole when the run finishes). DVC deletes a
stage's outs before running it, so for a killed ``dvc repro`` to resume, the
folder must be outside the outs (dvc.yaml passes ``processed/checkpoints/<run>``).
A resumed run logs into the same MLflow run.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline import experiment
from pipeline.augment import CONFIG_FILE as DATASET_CONFIG_FILE
from pipeline.augment import STATS_FILE, read_dataset
from pipeline.config import Params, check, to_dict
from pipeline.episodes import SchemaError
from pipeline.layout import ACTION_LAYOUT, OBSERVATION_LAYOUT
from pipeline.runs import CONFIG_FILE, METRICS_FILE, POLICY_FILE, RunSpec, load_run
from pipeline.stage import DataError, make_parser, run_stage
from pipeline.train import (
    MLflowAdapterFactory,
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


def load_run_spec(params: Params, run: str) -> RunSpec:
    """``experiments.<run>`` of params.yaml, validated."""
    return load_run(run, params.raw(f"experiments.{run}"), f"experiments.{run}")


def check_dataset_matches(spec: RunSpec, dataset_dir: Path) -> None:
    """The dataset was built for this run: same material, ratio and relabelling strategy."""
    path = dataset_dir / DATASET_CONFIG_FILE
    try:
        built = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: dataset config not found (run the augment stage)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: unreadable dataset config ({exc})") from None
    key = f"experiments.{spec.run}"
    strategy = (built.get("augment") or {}).get("strategy")
    check(
        strategy == spec.strategy,
        f"{key}.strategy",
        f"{spec.strategy!r} differs from the dataset's augment.strategy {strategy!r} ({path})",
    )
    check(
        built.get("material") == spec.material,
        f"{key}.material",
        f"{spec.material!r} differs from the dataset's {built.get('material')!r} ({path})",
    )
    ratio = built.get("ratio")
    check(
        ratio is not None and float(ratio) == spec.ratio,
        f"{key}.ratio",
        f"{spec.ratio:g} differs from the dataset's {ratio!r} ({path})",
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--run", required=True, help="run name: its experiments.<run> entry in params.yaml")
    parser.add_argument("--dataset", type=Path, required=True, help="processed/datasets/<material>-<ratio>")
    parser.add_argument("--out", type=Path, required=True, help="processed/models/<run>")
    parser.add_argument("--checkpoints", type=Path, default=None, help="default: <out>.checkpoints, next to the model folder")
    args = parser.parse_args(argv)
    params = Params.read(args.params)
    cfg = params.section(TrainConfig, "train")
    workspace = params.section(Workspace, "rig.workspace", optional=True)
    spec = load_run_spec(params, args.run)
    checkpoints = args.checkpoints or args.out.with_name(f"{args.out.name}.checkpoints")
    try:
        dataset = read_dataset(args.dataset)
    except SchemaError as exc:
        raise DataError(str(exc)) from exc
    check_dataset_matches(spec, args.dataset)

    fingerprint = run_fingerprint(cfg, spec, workspace, dataset_fingerprint(dataset))
    latest = read_latest(checkpoints)
    resume_id = latest.get("mlflow_run_id") if latest and latest.get("fingerprint") == fingerprint else None
    digest, digest_source = experiment.dataset_digest(args.dataset)
    run_params = {**spec.params(), "train": to_dict(cfg), "workspace": to_dict(workspace)}
    with experiment.stage_run(
        "train",
        spec.study,
        spec.run,
        run_params,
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
