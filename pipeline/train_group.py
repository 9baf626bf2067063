"""Train groups: every run on one dataset, trained together by ``train@<group>``, and the α they select.

A *train group* is the set of ``experiments`` runs that share a dataset
(:attr:`pipeline.runs.RunSpec.group`, ``<material>-<ratio>``); params.yaml
lists the groups under ``train_groups`` (:class:`TrainGroupConfig`). The
stage trains a group in (at most) two phases:

1. the *fixed* runs, those with a numeric α (the sweeps' points), all at
   once: stacked into one process by the ``stacked`` backend
   (:mod:`pipeline.stacked`), one after another by ``d3rlpy``;
2. when the group has *select* runs (``alpha: select``, e.g. Table I's
   extra seeds): every fixed run is evaluated in the sim on the **selection
   goals** (``split.train``, or ``split.val`` where ``ingest.n_val_episodes``
   made one: :func:`pipeline.evaluation.protocol.selection_split`;
   ``evaluate.selection_protocols``; never a test goal), the α with the lowest mean ``selection_rmse_m`` over its seeds is
   chosen (ties: the smaller α), and the select runs are trained at it.

The choice is written to ``<models>/<group>/selection.json``
(:data:`pipeline.runs.SELECTION_FILE`, :func:`selection_record`); its ``runs`` are
Table I's RL runs of the group (the fixed runs at the chosen α and the
select runs, one per seed). Each candidate's selection-goal metrics are kept in
its model folder (:data:`TRAIN_GOALS_FILE`).

Incremental: ``<models>/<group>`` is a persistent DVC output. A run whose
model folder records the same :func:`model_fingerprint` (train config, run
spec with its resolved α, workspace, dataset digest, backend and resolved
precision) is kept as it is, and a selection-goal evaluation whose config digest
matches is reused; so editing one run retrains that run only, and the other
runs' folders (and their evaluations) stay untouched. Folders of runs no
longer in the group are removed.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pipeline.config import MATERIALS, ConfigError, Params, check, check_range, from_mapping
from pipeline.runs import CONFIG_FILE, NO_SELECTION, POLICY_FILE, SELECT, RunSpec, check_name, load_experiments

TRAIN_GOALS_FILE = "train_goals.json"  # <models>/<group>/<run>/train_goals.json: a candidate's train-goal metrics
BY_TRAIN_GOALS = "train-goal evaluations"


@dataclass(frozen=True)
class TrainGroupConfig:
    """One ``train_groups`` entry: the dataset its runs share."""

    material: str
    ratio: float

    def validate(self, prefix: str) -> None:
        check(self.material in MATERIALS, f"{prefix}.material", f"must be one of {list(MATERIALS)}, got {self.material!r}")
        check_range(self.ratio, f"{prefix}.ratio", lo=1.0)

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
    groups: dict[str, TrainGroupConfig] = {}
    for key, entry in raw.items():
        prefix = f"train_groups.{key}"
        check_name(str(key), prefix)
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{prefix}: expected a mapping {{material, ratio}}, got {type(entry).__name__}")
        group = from_mapping(TrainGroupConfig, dict(entry), prefix)
        check(str(key) == group.name, prefix, f"must be named after its dataset, {group.name!r}")
        groups[str(key)] = group
    return groups


def group_runs(params: Params, group: str) -> tuple[list[RunSpec], list[RunSpec]]:
    """(fixed runs, select runs) of ``group``, each by name; every run must belong to a listed group."""
    groups = load_groups(params)
    if group not in groups:
        raise ConfigError(f"--group: {group!r} is not in train_groups (known: {', '.join(groups)})")
    runs = load_experiments(params.raw("experiments"))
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


def digest(value: Any) -> str:
    return hashlib.md5(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()


def reusable(model_dir: Path, fingerprint: str) -> bool:
    """A finished model folder trained with exactly this fingerprint."""
    try:
        config = json.loads((Path(model_dir) / CONFIG_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(config, Mapping) and config.get("fingerprint") == fingerprint and (Path(model_dir) / POLICY_FILE).is_file()


def read_train_goals(model_dir: Path, config_digest: str, goal_split: str = "train") -> dict[str, Any] | None:
    """A candidate's cached selection-goal metrics if they were computed with this evaluation config on this split."""
    try:
        data = json.loads((Path(model_dir) / TRAIN_GOALS_FILE).read_text())
    except (OSError, ValueError):
        return None
    usable = isinstance(data, dict) and data.get("config_digest") == config_digest and data.get("goal_split") == goal_split
    return data if usable else None


def choose_alpha(fixed: Sequence[RunSpec], scores: Mapping[str, float | None]) -> tuple[float, list[dict[str, Any]]]:
    """The α with the lowest mean selection-goal score over its seeds (ties: the smaller α), and every candidate."""
    by_alpha: dict[float, list[RunSpec]] = {}
    for r in fixed:
        by_alpha.setdefault(float(r.alpha or 0.0), []).append(r)
    candidates: list[dict[str, Any]] = []
    for alpha in sorted(by_alpha):
        usable = {r.run: float(s) for r in by_alpha[alpha] if (s := scores.get(r.run)) is not None and math.isfinite(s)}
        candidates.append(
            {
                "alpha": alpha,
                "runs": sorted(r.run for r in by_alpha[alpha]),
                "train_rmse": usable,
                "train_rmse_mean": sum(usable.values()) / len(usable) if usable else None,
                "n_seeds_scored": len(usable),
            }
        )
    scored = [c for c in candidates if c["train_rmse_mean"] is not None]
    if not scored:
        raise ConfigError("train group: no candidate run has a usable selection-goal RMSE; cannot select alpha")
    best = min(scored, key=lambda c: (c["train_rmse_mean"], c["alpha"]))
    return float(best["alpha"]), candidates


def table_runs(fixed: Sequence[RunSpec], select: Sequence[RunSpec], alpha: float) -> list[str]:
    """Table I's runs: the fixed runs at ``alpha`` and the select runs, one per seed (first name wins), by seed."""
    kept: dict[int, str] = {}
    at_alpha = [r for r in fixed if r.alpha is not None and math.isclose(r.alpha, alpha)]
    for r in sorted([*at_alpha, *select], key=lambda r: (r.seed, r.selects_alpha, r.run)):
        kept.setdefault(r.seed, r.run)
    return [kept[s] for s in sorted(kept)]


def selection_record(
    group: str,
    cfg: TrainGroupConfig,
    fixed: Sequence[RunSpec],
    select: Sequence[RunSpec],
    protocols: Sequence[str],
    choice: tuple[float, list[dict[str, Any]]] | None,
    train_episodes: Sequence[int] = (),
    goal_split: str = "train",
) -> dict[str, Any]:
    """``selection.json``: the candidates' scores on the selection goals (``goal_split``: train, or val
    where the tracked folder has a validation split), the α chosen and Table I's runs (no wall times).
    The ``train_*`` keys name the selection goals' scores and episodes, whichever split they are."""
    strategy = (fixed or select)[0].strategy
    base = {"group": group, "material": cfg.material, "ratio": cfg.ratio, "strategy": strategy, "goal_split": goal_split}
    if choice is None:
        return {
            **base,
            "protocols": [],
            "candidates": [],
            "alpha": None,
            "source": NO_SELECTION,
            "runs": [],
            "selected_runs": [],
            "notes": [],
        }
    alpha, candidates = choice
    return {
        **base,
        "protocols": list(protocols),
        "train_episodes": list(train_episodes),
        "criterion": f"lowest mean over seeds of selection_rmse_m (mean RMSE over the protocols) on {goal_split} goals; ties: smaller alpha",
        "candidates": candidates,
        "alpha": alpha,
        "source": f"{goal_split}-goal evaluations",  # BY_TRAIN_GOALS on training goals
        "runs": table_runs(fixed, select, alpha),
        "selected_runs": [r.run for r in select],
        "notes": [],
    }


def resolve(spec: RunSpec, alpha: float) -> RunSpec:
    """A select run at the chosen α."""
    return replace(spec, alpha=alpha) if spec.selects_alpha else spec


def remove_strays(group_dir: Path, keep: Sequence[str]) -> list[str]:
    """Remove run folders of ``group_dir`` that are no longer in the group; their names."""
    removed: list[str] = []
    if not Path(group_dir).is_dir():
        return removed
    for child in sorted(Path(group_dir).iterdir()):
        if child.is_dir() and child.name not in keep and not child.name.startswith("."):
            shutil.rmtree(child)
            removed.append(child.name)
    return removed
