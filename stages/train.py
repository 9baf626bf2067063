"""DVC stage ``train@<group>``: one goal-relabelled dataset -> the TD3+BC policies of every run on it.

``python -m stages.train --params params.yaml --group soft-8
--dataset processed/datasets/soft-8 --tracked processed/soft/tracked
--out processed/models/soft-8 --checkpoints processed/checkpoints/soft-8``

The group's runs are the ``experiments`` entries on this dataset
(:mod:`pipeline.train_group`). Shared hyperparameters come from the
``train`` section (:class:`pipeline.train.TrainConfig`; ``train.backend``
``stacked`` trains a phase's runs in one process, ``d3rlpy`` one after
another), the workspace bounds from ``rig.workspace``, each run's own values
from its ``experiments.<run>`` entry. Runs with ``alpha: select`` are
trained after the others, at the α chosen on the TRAINING goals of
``--tracked`` (``selection.json``); ``--tracked`` is read only then, and
only its ``split.train`` episodes.

Outputs: ``<out>/<run>/`` per run (policy.pt, model.d3, config.json,
metrics.json, losses.csv; train_goals.json for a selection candidate) and
``<out>/selection.json``. A run whose folder already holds its fingerprint
is kept (the folder is a persistent DVC output), so an edit retrains only
the runs it changes. Checkpoints go to ``--checkpoints`` (outside the
outputs, so a killed ``dvc repro`` resumes). MLflow: one run per trained
policy, named after it, in its study's experiment, with its per-epoch
losses and timings. No timing or MLflow id goes into a model folder (a DVC
output must be a function of its inputs): evaluations find their training
run by study and name.
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline import experiment
from pipeline.augment import CONFIG_FILE as DATASET_CONFIG_FILE
from pipeline.augment import STATS_FILE, GoalDataset, read_dataset
from pipeline.config import Params, check, to_dict
from pipeline.episodes import SchemaError
from pipeline.files import atomic_write_json
from pipeline.layout import ACTION_LAYOUT, OBSERVATION_LAYOUT
from pipeline.runs import CONFIG_FILE, METRICS_FILE, POLICY_FILE, SELECTION_FILE, RunSpec
from pipeline.stage import DataError, make_parser, run_stage
from pipeline.train import (
    TrainConfig,
    TrainResult,
    clear_checkpoints,
    dataset_fingerprint,
    export_model,
    final_metrics,
    learning_config,
    perf_metrics,
    run_fingerprint,
    train_policy,
    versions,
)
from pipeline.train_group import (
    TRAIN_GOALS_FILE,
    choose_alpha,
    digest,
    group_runs,
    load_groups,
    read_train_goals,
    remove_strays,
    resolve,
    reusable,
    selection_record,
)
from pipeline.workspace import Workspace

log = logging.getLogger("stages.train")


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


class GroupTrainer:
    """Trains and exports runs of one group, skipping those whose folder is up to date."""

    def __init__(self, params: Params, dataset: GoalDataset, dataset_dir: Path, out: Path, checkpoints: Path) -> None:
        self.cfg = params.section(TrainConfig, "train")
        self.workspace = params.section(Workspace, "rig.workspace", optional=True)
        self.dataset, self.dataset_dir, self.out, self.checkpoints = dataset, dataset_dir, out, checkpoints
        self.dataset_digest = dataset_fingerprint(dataset)
        self.precision = self._precision()

    def _precision(self) -> str:
        if self.cfg.backend != "stacked":
            return "fp32"
        from pipeline.stacked import StackedConfig, resolve_precision

        return resolve_precision(self.options(StackedConfig), "train.precision")

    def options(self, cls: Any) -> Any:
        return cls(precision=self.cfg.precision, device=self.cfg.device, torch_threads=self.cfg.torch_threads)

    def fingerprint(self, spec: RunSpec) -> str:
        run = run_fingerprint(self.cfg, spec, self.workspace, self.dataset_digest)
        return digest({"run": run, "backend": self.cfg.backend, "precision": self.precision})

    def train(self, specs: Sequence[RunSpec], phase: str) -> None:
        todo = [s for s in specs if not reusable(self.out / s.run, self.fingerprint(s))]
        for s in specs:
            if s not in todo:
                log.info("%s: up to date, kept", s.run)
        if not todo:
            return
        checkpoints = self.checkpoints / phase
        workers = 1
        if self.cfg.device == "cpu" and self.cfg.backend == "stacked":
            from pipeline.stacked.parallel import worker_layout

            workers = len(worker_layout(len(todo), self.cfg.workers, self.cfg.torch_threads).parts)
        if workers > 1:
            from pipeline.stacked import StackedConfig
            from pipeline.stacked.parallel import train_group_in_workers

            results = train_group_in_workers(
                self.dataset_dir, todo, self.cfg, self.workspace, checkpoints, self.options(StackedConfig), self.cfg.workers
            )
        elif self.cfg.backend == "stacked":
            from pipeline.stacked import StackedConfig, train_group

            results = train_group(
                [self.dataset] * len(todo), todo, self.cfg, self.workspace, checkpoints, self.options(StackedConfig)
            )
        else:
            results = [train_policy(self.dataset, self.cfg, s, self.workspace, checkpoints / s.run) for s in todo]
        for spec, result in zip(todo, results, strict=True):
            self.export(spec, result)
        if not self.cfg.keep_checkpoints:
            clear_checkpoints(checkpoints)
            for sub in todo:
                clear_checkpoints(checkpoints / sub.run)
            if workers > 1:
                from pipeline.stacked.parallel import part_folders

                for folder in part_folders(checkpoints, workers):
                    clear_checkpoints(folder)

    def export(self, spec: RunSpec, result: TrainResult) -> None:
        model_dir = self.out / spec.run
        run_digest, digest_source = experiment.dataset_digest(self.dataset_dir)
        run_params = {
            **spec.params(),
            "train": to_dict(self.cfg),  # MLflow: the execution keys too
            "workspace": to_dict(self.workspace),
            "precision_resolved": self.precision,
        }
        tags = {"model_dir": str(model_dir), "train_group": spec.group}
        with experiment.stage_run("train", spec.study, spec.run, run_params, tags=tags, inputs=[self.dataset_dir]) as run:
            for row in result.history:
                metrics = {f"{'perf' if k.startswith('time_') else 'losses'}/{k}": v for k, v in row.items() if k != "step"}
                run.log_metrics(metrics, step=int(row["step"]))
            stats_path = self.dataset_dir / STATS_FILE
            config = {
                "train": learning_config(self.cfg),  # no execution keys: the folder is a function of what is learnt
                "run": to_dict(spec),
                "workspace": to_dict(self.workspace),
                "train_group": spec.group,
                "precision": self.precision,
                "fingerprint": self.fingerprint(spec),
                "dataset": {
                    "path": str(self.dataset_dir),
                    "digest": run_digest,
                    "digest_source": digest_source,
                    "n_transitions": self.dataset.n_transitions,
                    "n_episodes": self.dataset.n_episodes,
                    "stats": str(stats_path) if stats_path.exists() else None,
                },
                "observation_layout": OBSERVATION_LAYOUT,
                "action_layout": ACTION_LAYOUT,
                "versions": versions(),
            }
            metrics = final_metrics(result)
            export_model(model_dir, result, config, metrics)
            run.log_metrics(
                {**{f"final/{k}": v for k, v in metrics["losses"].items()}, **perf_metrics(result)},
                step=result.total_steps,
            )
            for name in (CONFIG_FILE, METRICS_FILE, POLICY_FILE):
                run.log_artifact(model_dir / name)
        print(
            f"{model_dir}: {result.total_steps} steps at alpha {spec.alpha:g}, {result.steps_per_s:.1f} steps/s, {result.wall_s:.0f} s"
        )


def selection_configs(params: Params, tracked: Path | None) -> Any:
    """The evaluation sections the selection runs with, checked before any training starts."""
    from pipeline.evaluation.evaluate import EvaluationConfigs

    if tracked is None:
        raise DataError("--tracked: the group has alpha: select runs; their selection needs the tracked folder's selection goals")
    if not (Path(tracked) / "meta" / "info.json").is_file():
        raise DataError(f"--tracked {tracked}: no meta/info.json (run the track stage)")
    return EvaluationConfigs.from_params(params)


def train_goal_scores(
    params: Params, fixed: Sequence[RunSpec], out: Path, tracked: Path | None
) -> tuple[dict[str, float | None], list[int], tuple[str, ...], str]:
    """Every candidate's ``selection_rmse_m`` on the selection goals (training goals, or validation goals where the
    tracked folder has them; cached in its folder), the goal episodes, the protocols, the goal split."""
    from pipeline.evaluation.config import resolved_config
    from pipeline.evaluation.policies import read_model_info, trained_source
    from pipeline.evaluation.protocol import selection_split
    from pipeline.evaluation.tuning import score_on_selection_goals

    cfgs = selection_configs(params, tracked)
    split = selection_split(Path(tracked))
    config_digest = digest(
        {**resolved_config(cfgs.evaluate), "sim": to_dict(cfgs.sim), "rig": to_dict(cfgs.rig), "logs": to_dict(cfgs.logs)}
    )
    scores: dict[str, float | None] = {}
    episodes: list[int] = []
    for spec in fixed:
        model_dir = out / spec.run
        cached = read_train_goals(model_dir, config_digest, split)
        if cached is None:
            source = trained_source(spec.run, model_dir, spec.material, read_model_info(model_dir))
            score = score_on_selection_goals(source, Path(tracked), cfgs, split=split)
            cached = {
                "config_digest": config_digest,
                **{k: score[k] for k in ("goal_split", "selection_rmse_m", "protocols", "goal_episodes")},
            }
            atomic_write_json(model_dir / TRAIN_GOALS_FILE, cached)
        scores[spec.run] = cached["selection_rmse_m"]
        episodes = list(cached.get("goal_episodes") or episodes)
        log.info("%s: %s-goal RMSE %s", spec.run, split, cached["selection_rmse_m"])
    return scores, episodes, tuple(cfgs.evaluate.selection_protocols), split


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--group", required=True, help="train group: its train_groups.<group> entry in params.yaml")
    parser.add_argument("--dataset", type=Path, required=True, help="processed/datasets/<group>")
    parser.add_argument(
        "--tracked",
        type=Path,
        help="processed/<material>/tracked: selection goals (split.val, else split.train) for alpha selection",
    )
    parser.add_argument("--out", type=Path, required=True, help="processed/models/<group>")
    parser.add_argument("--checkpoints", type=Path, default=None, help="default: <out>.checkpoints, next to the group folder")
    args = parser.parse_args(argv)
    params = Params.read(args.params)
    fixed, select = group_runs(params, args.group)  # refuses a group not in train_groups
    group_cfg = load_groups(params)[args.group]
    checkpoints = args.checkpoints or args.out.with_name(f"{args.out.name}.checkpoints")
    try:
        dataset = read_dataset(args.dataset)
    except SchemaError as exc:
        raise DataError(str(exc)) from exc
    for spec in (*fixed, *select):
        check_dataset_matches(spec, args.dataset)
    trainer = GroupTrainer(params, dataset, args.dataset, args.out, checkpoints)
    if select:
        selection_configs(params, args.tracked)  # fail now, not after the fixed runs have trained
    trainer.train(fixed, "fixed")
    remove_strays(args.out, [r.run for r in (*fixed, *select)])
    choice = None
    episodes: list[int] = []
    protocols: tuple[str, ...] = ()
    split = "train"
    if select:
        scores, episodes, protocols, split = train_goal_scores(params, fixed, args.out, args.tracked)
        choice = choose_alpha(fixed, scores)
        alpha = choice[0]
        print(f"{args.group}: alpha {alpha:g} chosen on {split} goals ({', '.join(f'{r.run}: {scores[r.run]}' for r in fixed)})")
        trainer.train([resolve(s, alpha) for s in select], "select")
    record: Mapping[str, Any] = selection_record(args.group, group_cfg, fixed, select, protocols, choice, episodes, split)
    atomic_write_json(args.out / SELECTION_FILE, record)


if __name__ == "__main__":
    sys.exit(run_stage(main))
