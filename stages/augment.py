"""DVC stage ``augment@<material>-<ratio>``: tracked episodes -> goal-relabelled dataset.

``python -m stages.augment --params params.yaml --material soft --ratio 8
--tracked processed/soft/tracked --out processed/datasets/soft-8``

Reads the ``augment`` section (:class:`pipeline.dataset.relabel.AugmentConfig`);
``--strategy`` / ``--seed`` override its keys for one dataset (a strategy
sweep passes them from dvc.yaml's foreach). Writes ``dataset.npz``,
``stats.json`` and ``config.json`` into ``--out`` and logs the stats to
MLflow (experiment ``--study``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.config import Params, check_material, to_dict
from pipeline.core.errors import DataError
from pipeline.dataset.episodes import SchemaError
from pipeline.dataset.relabel import STATS_FILE, AugmentConfig, check_ratio, run_augment
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import make_parser, run_stage
from pipeline.train.runs import check_name


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument("--ratio", type=float, required=True, help="augmentation ratio r >= 1 (1 = originals only)")
    parser.add_argument("--tracked", type=Path, required=True, help="processed/<material>/tracked")
    parser.add_argument("--out", type=Path, required=True, help="processed/datasets/<material>-<ratio>")
    parser.add_argument("--strategy", default=None, help="override augment.strategy")
    parser.add_argument("--seed", type=int, default=None, help="override augment.seed")
    parser.add_argument("--study", default="datasets", help="MLflow experiment")
    parser.add_argument("--run-name", default=None, help="MLflow run name (default: the output folder name)")
    args = parser.parse_args(argv)
    params_file = Params.read(args.params)
    cfg = params_file.section(AugmentConfig, "augment", {"strategy": args.strategy, "seed": args.seed})
    check_material(args.material, params_file.materials(), "augment.material")
    ratio = check_ratio(args.ratio)
    params = {
        "material": args.material,
        "ratio": int(ratio) if ratio.is_integer() else ratio,
        "strategy": cfg.strategy,
        "seed": cfg.seed,
        "augment": to_dict(cfg),
    }
    run_name = args.run_name or args.out.name
    check_name(args.study, "--study")
    check_name(run_name, "--run-name")
    with mlflow_runs.stage_run("augment", args.study, run_name, params, inputs=[args.tracked]) as run:
        try:
            result = run_augment(args.tracked, args.out, args.material, ratio, cfg)
        except SchemaError as exc:
            raise DataError(str(exc)) from exc
        stats = result.stats
        run.log_metrics(
            {
                "dataset/n_episodes": stats["n_episodes"],
                "dataset/n_transitions": stats["n_transitions"],
                "dataset/reward_mean": stats["reward_mean"],
                "dataset/reward_min": stats["reward_min"],
                "dataset/mean_episode_length": stats["mean_episode_length"],
            }
        )
        run.log_artifact(args.out / STATS_FILE)
        run.log_dict(result.config, "config.json")
    print(
        f"{args.out}: {stats['n_episodes']} episodes ({stats['n_original_episodes']} original), "
        f"{stats['n_transitions']} transitions, mean length {stats['mean_episode_length']:.1f}"
    )


if __name__ == "__main__":
    sys.exit(run_stage(main))
