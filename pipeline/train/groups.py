"""Train groups: every run on one dataset, trained together by ``train@<group>``, and the α they select.

A *train group* is the set of ``experiments`` runs that share a dataset
(:attr:`pipeline.train.runs.RunSpec.group`, ``<material>-<ratio>``); params.yaml
lists the groups under ``train_groups`` (:class:`TrainGroupConfig`). The
stage trains a group in (at most) two phases:

1. the *fixed* runs, those with a numeric α (the sweeps' points), all at
   once: stacked into one process by the ``stacked`` backend
   (:mod:`pipeline.train.stacked`), one after another by ``d3rlpy``;
2. when the group has *select* runs (``alpha: select``, e.g. Table I's
   extra seeds): every fixed run is evaluated in the sim on the **selection
   goals** (``split.train``, or ``split.val`` where ``ingest.n_val_episodes``
   made one: :func:`pipeline.evaluation.protocol.selection_split`;
   ``evaluate.selection_protocols``; never a test goal), the α with the lowest mean ``selection_rmse_m`` over its seeds is
   chosen (ties: the smaller α), and the select runs are trained at it.

The choice is written to ``<models>/<group>/selection.json``
(:data:`pipeline.train.runs.SELECTION_FILE`, :func:`selection_record`); its ``runs`` are
Table I's RL runs of the group (the fixed runs at the chosen α and the
select runs, one per seed). Each candidate's selection-goal metrics are kept in
its model folder (:data:`pipeline.train.runs.SELECTION_GOALS_FILE`).

Incremental: ``<models>/<group>`` is a persistent DVC output. A run whose
model folder records the same :meth:`GroupTrainer.fingerprint` (learning
config ``train.td3plusbc``, run spec with its resolved α, workspace, dataset
digest, backend, resolved precision and device) is kept as it is, and a selection-goal evaluation whose config digest
matches is reused; so editing one run retrains that run only, and the other
runs' folders (and their evaluations) stay untouched. Folders of runs no
longer in the group are removed, and so are files of the kept folders that
no code writes any more (:data:`pipeline.train.runs.RETIRED_RUN_FILES`).
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pipeline.core.config import MAX_RATIO, ConfigError, Params, check, check_material, check_range, from_mapping, to_dict
from pipeline.core.digests import arrays_digest, input_digest, json_digest
from pipeline.core.errors import DataError
from pipeline.core.mdp import ACTION_LAYOUT, OBSERVATION_LAYOUT
from pipeline.core.workspace import Workspace
from pipeline.dataset.relabel import CONFIG_FILE as DATASET_CONFIG_FILE
from pipeline.dataset.relabel import STATS_FILE, GoalDataset
from pipeline.edges import mlflow_runs
from pipeline.train.checkpoints import clear_checkpoints, run_fingerprint
from pipeline.train.config import RunExecution, TrainConfig, learning_config
from pipeline.train.d3rlpy_backend import TrainResult, train_policy
from pipeline.train.export import export_model, final_metrics, perf_metrics, versions
from pipeline.train.runs import (
    CONFIG_FILE,
    METRICS_FILE,
    POLICY_FILE,
    RETIRED_RUN_FILES,
    SELECT,
    WEIGHTS_FILE,
    RunSpec,
    check_name,
    load_experiments,
)

log = logging.getLogger("pipeline.train")


@dataclass(frozen=True)
class TrainGroupConfig:
    """One ``train_groups`` entry: the dataset its runs share."""

    material: str
    ratio: float

    def validate(self, prefix: str) -> None:
        check_name(self.material, f"{prefix}.material")
        check_range(self.ratio, f"{prefix}.ratio", lo=1.0, hi=MAX_RATIO)

    @property
    def name(self) -> str:
        return f"{self.material}-{self.ratio:g}"


def load_groups(params: Params) -> dict[str, TrainGroupConfig]:
    """The ``train_groups`` section; a key must be its dataset's name (``soft-8``)."""
    raw = params.raw("train_groups")
    check(
        isinstance(raw, Mapping) and len(raw) > 0,
        "train_groups",
        "must map group names (<material>-<ratio>) to {material, ratio}",
    )
    materials = params.materials()
    groups: dict[str, TrainGroupConfig] = {}
    for key, entry in raw.items():
        prefix = f"train_groups.{key}"
        check_name(str(key), prefix)
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{prefix}: expected a mapping {{material, ratio}}, got {type(entry).__name__}")
        group = from_mapping(TrainGroupConfig, dict(entry), prefix)
        check_material(group.material, materials, f"{prefix}.material")
        check(str(key) == group.name, prefix, f"must be named after its dataset, {group.name!r}")
        groups[str(key)] = group
    return groups


def group_runs(params: Params, group: str) -> tuple[list[RunSpec], list[RunSpec]]:
    """(fixed runs, select runs) of ``group``, each by name; every run must belong to a listed group."""
    groups = load_groups(params)
    if group not in groups:
        raise ConfigError(f"--group: {group!r} is not in train_groups (known: {', '.join(groups)})")
    runs = load_experiments(params.raw("experiments"), params.materials())
    for run in runs.values():
        check(
            run.group in groups,
            f"experiments.{run.run}",
            f"its dataset {run.group!r} has no train group: add it to train_groups",
        )
    members = sorted((r for r in runs.values() if r.group == group), key=lambda r: r.run)
    check(len(members) > 0, f"train_groups.{group}", "no experiments run trains on this dataset")
    fixed = [r for r in members if not r.selects_alpha]
    select = [r for r in members if r.selects_alpha]
    if select:
        check(
            len(fixed) > 0,
            f"experiments.{select[0].run}.alpha",
            f"{SELECT!r} needs runs with a numeric alpha in group {group!r} to choose from",
        )
        seeds = [r.seed for r in select]
        check(
            len(set(seeds)) == len(seeds), f"experiments.{select[0].run}.seed", f"select runs of {group!r} repeat a seed: {seeds}"
        )
    return fixed, select


def reusable(model_dir: Path, fingerprint: str) -> bool:
    """A finished model folder trained with exactly this fingerprint."""
    try:
        config = json.loads((Path(model_dir) / CONFIG_FILE).read_text())
    except (OSError, ValueError):
        return False
    # The weights file too: a folder exported before it existed is retrained, not kept (evaluation loads it).
    exported = all((Path(model_dir) / name).is_file() for name in (POLICY_FILE, WEIGHTS_FILE))
    return isinstance(config, Mapping) and config.get("fingerprint") == fingerprint and exported


def resolve(spec: RunSpec, alpha: float) -> RunSpec:
    """A select run at the chosen α."""
    return replace(spec, alpha=alpha) if spec.selects_alpha else spec


def remove_strays(group_dir: Path, keep: Sequence[str]) -> list[str]:
    """Remove run folders of ``group_dir`` that are no longer in the group (their names are returned)
    and the :data:`~pipeline.train.runs.RETIRED_RUN_FILES` of the kept ones (a kept folder, a persistent
    DVC output, would otherwise carry an older version's files for good)."""
    removed: list[str] = []
    if not Path(group_dir).is_dir():
        return removed
    for child in sorted(Path(group_dir).iterdir()):
        if not child.is_dir() or child.name.startswith("."):
            continue
        if child.name not in keep:
            shutil.rmtree(child)
            removed.append(child.name)
            continue
        for name in RETIRED_RUN_FILES:
            (child / name).unlink(missing_ok=True)
    return removed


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


def _options(execution: RunExecution, cls: Any) -> Any:
    return cls(precision=execution.precision, device=execution.device, torch_threads=execution.torch_threads)


def _precision(execution: RunExecution) -> str:
    """The precision the runs train at (``auto`` resolved on this machine); ConfigError naming the key."""
    if execution.backend != "stacked":
        return "fp32"
    from pipeline.train.stacked import StackedConfig, resolve_precision

    return resolve_precision(_options(execution, StackedConfig), "train.execution.precision")


def check_train_params(params: Params) -> None:
    """What :class:`GroupTrainer` reads of params (``train``, ``rig.workspace``, the precision on this
    machine), checked before the stage reads any data: a bad value is reported before a missing dataset."""
    _precision(params.section(TrainConfig, "train").execution)
    params.section(Workspace, "rig.workspace", optional=True)


class GroupTrainer:
    """Trains and exports runs of one group, skipping those whose folder is up to date."""

    def __init__(self, params: Params, dataset: GoalDataset, dataset_dir: Path, out: Path, checkpoints: Path) -> None:
        self.cfg = params.section(TrainConfig, "train")
        self.execution = self.cfg.execution
        self.workspace = params.section(Workspace, "rig.workspace", optional=True)
        self.dataset, self.dataset_dir, self.out, self.checkpoints = dataset, dataset_dir, out, checkpoints
        self.dataset_digest = arrays_digest(dataset.rows)
        self.precision = _precision(self.execution)

    def options(self, cls: Any) -> Any:
        return _options(self.execution, cls)

    def fingerprint(self, spec: RunSpec) -> str:
        run = run_fingerprint(self.cfg.td3plusbc, spec, self.workspace, self.dataset_digest)
        # The execution keys that change the numbers; the others (threads, workers) never do.
        return json_digest({"run": run, **self.numerics()})

    def numerics(self) -> dict[str, str]:
        """What of ``train.execution`` a trained run's bits depend on (with the precision resolved)."""
        return {"backend": self.execution.backend, "precision": self.precision, "device": self.execution.device}

    def train(self, specs: Sequence[RunSpec], phase: str) -> None:
        todo = [s for s in specs if not reusable(self.out / s.run, self.fingerprint(s))]
        for s in specs:
            if s not in todo:
                log.info("%s: up to date, kept", s.run)
        if not todo:
            return
        checkpoints = self.checkpoints / phase
        started_ms = mlflow_runs.now_ms()  # each run's MLflow start: when its training began
        starts_ms = [started_ms] * len(todo)  # stacked: the group's runs train together
        workers = 1
        if self.execution.device == "cpu" and self.execution.backend == "stacked":
            from pipeline.train.stacked.parallel import worker_layout

            workers = len(worker_layout(len(todo), self.execution.workers, self.execution.torch_threads).parts)
        if workers > 1:
            from pipeline.train.stacked import StackedConfig
            from pipeline.train.stacked.parallel import train_group_in_workers

            results = train_group_in_workers(
                self.dataset_dir,
                todo,
                self.cfg.td3plusbc,
                self.workspace,
                checkpoints,
                self.options(StackedConfig),
                self.execution.workers,
            )
        elif self.execution.backend == "stacked":
            from pipeline.train.stacked import StackedConfig, train_group

            results = train_group(
                [self.dataset] * len(todo), todo, self.cfg.td3plusbc, self.workspace, checkpoints, self.options(StackedConfig)
            )
        else:
            results = []
            for i, s in enumerate(todo):  # d3rlpy: one after another
                starts_ms[i] = mlflow_runs.now_ms()
                results.append(train_policy(self.dataset, self.cfg, s, self.workspace, checkpoints / s.run))
        for spec, result, start_ms in zip(todo, results, starts_ms, strict=True):
            self.export(spec, result, start_ms)
        if not self.execution.keep_checkpoints:
            clear_checkpoints(checkpoints)
            for sub in todo:
                clear_checkpoints(checkpoints / sub.run)
            if workers > 1:
                from pipeline.train.stacked.parallel import part_folders

                for folder in part_folders(checkpoints, workers):
                    clear_checkpoints(folder)

    def export(self, spec: RunSpec, result: TrainResult, started_ms: int | None = None) -> None:
        """Write the run's model folder and record its MLflow run, dated from ``started_ms`` (its training's
        start, :func:`pipeline.edges.mlflow_runs.now_ms`) to the end of its export."""
        model_dir = self.out / spec.run
        run_digest, digest_source = input_digest(self.dataset_dir)
        run_params = {
            **spec.params(),
            "train": to_dict(self.cfg),  # MLflow: the execution keys too
            "workspace": to_dict(self.workspace),
            "precision_resolved": self.precision,
        }
        tags = {"model_dir": str(model_dir), "train_group": spec.group, mlflow_runs.RUN_KEY_TAG: spec.run}
        name = mlflow_runs.train_run_name(spec)
        with mlflow_runs.stage_run(
            "train", spec.study, name, run_params, tags=tags, inputs=[self.dataset_dir], start_time_ms=started_ms
        ) as run:
            for row in result.history:
                metrics = {f"{'perf' if k.startswith('time_') else 'losses'}/{k}": v for k, v in row.items() if k != "step"}
                run.log_metrics(metrics, step=int(row["step"]))
            stats_path = self.dataset_dir / STATS_FILE
            config = {
                "train": learning_config(self.cfg),  # train.td3plusbc: the folder is a function of what is learnt
                "run": to_dict(spec),
                "workspace": to_dict(self.workspace),
                "train_group": spec.group,
                **self.numerics(),  # and of these execution keys (in its fingerprint), not of threads or workers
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
            final = final_metrics(result)
            export_model(model_dir, result, config, final)
            run.log_metrics(
                {**{f"final/{k}": v for k, v in final["losses"].items()}, **perf_metrics(result)},
                step=result.total_steps,
            )
            for name in (CONFIG_FILE, METRICS_FILE, POLICY_FILE, WEIGHTS_FILE):
                run.log_artifact(model_dir / name)
        print(
            f"{model_dir}: {result.total_steps} steps at alpha {spec.fixed_alpha:g}, {result.steps_per_s:.1f} steps/s, {result.wall_s:.0f} s"
        )
