"""Which RL runs Table I shows: those ``train@<group>`` chose on selection goals, as its ``selection.json`` lists them.

Selection goals are the held-out VALIDATION goals where
``ingest.n_val_episodes`` made a validation split (``goal_split: val``), else
the TRAINING goals (``goal_split: train``); never test goals.

Contract: ``report.rl_groups[material]`` names a train group
(``<material>-<ratio>``, :attr:`pipeline.train.runs.RunSpec.group`). That group's
train stage, ``train@<group>``, chooses the α of the group's ``select``
runs among its numeric-α runs, on their evaluations on the selection goals, and
writes ``<models>/<group>/selection.json`` (:data:`SELECTION_FILE`)::

    {"group", "material", "ratio", "strategy", "goal_split": "train" | "val", "protocols",
     "selection_episodes", "criterion",
     "candidates": [{"alpha", "runs", "selection_rmse_m_by_run", "selection_rmse_m_mean", "n_seeds_scored"}, ...],
     "alpha", "source", "runs", "selected_runs", "notes"}

``runs`` are Table I's RL runs, one per seed, by seed: the group's
numeric-α runs at the chosen ``alpha`` plus its ``select`` runs (a seed
both have counts once, the numeric run's; ``selected_runs`` lists every
``select`` run, trained at ``alpha``). A group
without ``select`` runs writes ``"source": "no selection"``, ``"alpha":
null`` and no runs or candidates.

The report chooses nothing. It reads no selection-goal metric and no test
metric to choose: the choice is the train stage's, and the report pools
exactly the runs the file lists (Table I; Fig. 6 shows the first).
:func:`parse_selection` only checks that the file is the group's (its
``group``, ``material``, ``ratio``, ``strategy``, ``goal_split: train`` or ``val``),
that ``alpha`` is a number > 0 (or null with no runs, for a group without
``select`` runs) and that every run it lists is an ``experiments`` run of
that group, a numeric one at the chosen α, one per seed. Reading the file is
:func:`pipeline.report.inputs.read_rl_choice`: an absent, unreadable or
invalid file becomes a :class:`~pipeline.report.inputs.Missing` naming it,
shown as Table I's missing RL cell. :func:`resolved_alpha` is the α a run
trained at (a ``select`` run's from its group's file).

Imports only the report's config (the inputs module reads the file and
imports this one).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from pipeline.evaluation.config import SELECTION_SPLITS
from pipeline.report.config import ReportParams
from pipeline.train.runs import SELECT, SELECTION_FILE, RunSpec


@dataclass(frozen=True)
class RlChoice:
    """A train group's RL runs (Table I's, for a group of ``report.rl_groups``) and how their α was chosen."""

    material: str
    ratio: float
    strategy: str
    alpha: float | None  # None: the group has no select runs, nothing was chosen
    runs: tuple[str, ...]  # one per seed, by seed
    source: str  # how train@<group> chose: "val-goal evaluations", "train-goal evaluations", "no selection"
    candidates: tuple[dict[str, Any], ...]  # per alpha: its runs, their selection-goal scores, the mean
    notes: tuple[str, ...] = ()

    def as_json(self) -> dict[str, Any]:
        return {
            "alpha": self.alpha,
            "ratio": self.ratio,
            "strategy": self.strategy,
            "runs": list(self.runs),
            "source": self.source,
            "candidates": list(self.candidates),
            "notes": list(self.notes),
        }


def group_runs(params: ReportParams, group: str) -> list[RunSpec]:
    """The ``experiments`` runs of train group ``group``, in params order."""
    return [r for r in params.experiments.values() if r.group == group]


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def _names(value: Any, key: str) -> list[str] | str:
    """A list of run names, or why not."""
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        return f"{key} is not a list of run names ({value!r})"
    return value


def _check_listed(name: str, params: ReportParams, group: str, key: str) -> str | None:
    run = params.experiments.get(name)
    if run is None:
        known = ", ".join(r.run for r in group_runs(params, group)) or "none"
        return f"{key} lists run {name!r}, which is not in experiments (train group {group} has: {known})"
    if run.group != group:
        return f"{key} lists run {name!r}, which is in train group {run.group}, not {group}"
    return None


def parse_selection(data: Mapping[str, Any], params: ReportParams, group: str) -> RlChoice | str:
    """The :class:`RlChoice` a ``selection.json`` object records for ``group``, or why it is unusable."""
    runs_of_group = group_runs(params, group)
    if not runs_of_group:
        return f"no experiments run is in train group {group}"
    spec = runs_of_group[0]
    for key in ("group", "material", "alpha", "runs"):
        if key not in data:
            return f"missing key {key!r}"
    if data["group"] != group:
        return f"group is {data['group']!r}, expected {group!r}"
    if data["material"] != spec.material:
        return f"material is {data['material']!r}, expected {spec.material!r}"
    if "ratio" in data and not ((ratio := _number(data["ratio"])) is not None and math.isclose(ratio, spec.ratio)):
        return f"ratio is {data['ratio']!r}, expected {spec.ratio:g}"
    if "strategy" in data and data["strategy"] != spec.strategy:
        return f"strategy is {data['strategy']!r}, expected {spec.strategy!r}"
    runs = _names(data["runs"], "runs")
    if isinstance(runs, str):
        return runs
    selects = [r.run for r in runs_of_group if r.selects_alpha]
    alpha = _number(data["alpha"])
    if data["alpha"] is None:
        if runs:
            return f"alpha is null but runs lists {', '.join(runs)}"
        if selects:
            return f"alpha is null (nothing chosen) but experiments has select runs in {group}: {', '.join(selects)}"
    elif alpha is None or alpha <= 0:
        return f"alpha is {data['alpha']!r}, not a number > 0"
    elif data.get("goal_split") not in SELECTION_SPLITS:
        return f"goal_split is {data.get('goal_split')!r}, not 'train' or 'val': the α must be chosen on training or validation goals"
    elif not runs:
        return f"runs is empty although alpha {alpha:g} was chosen"
    candidates = data.get("candidates", [])
    if not isinstance(candidates, list) or not all(isinstance(c, dict) for c in candidates):
        return f"candidates is not a list of objects ({candidates!r})"
    selected = _names(data.get("selected_runs", []), "selected_runs")
    if isinstance(selected, str):
        return selected
    listed = [("runs", n) for n in runs] + [("selected_runs", n) for n in selected]
    for i, c in enumerate(candidates):
        names = _names(c.get("runs", []), f"candidates[{i}].runs")
        if isinstance(names, str):
            return names
        listed += [(f"candidates[{i}].runs", n) for n in names]
    for key, name in listed:
        why = _check_listed(name, params, group, key)
        if why:
            return why
    seeds: dict[int, str] = {}
    for name in runs:
        run = params.experiments[name]
        if alpha is not None and not run.selects_alpha and not math.isclose(run.fixed_alpha, alpha):
            return f"runs lists {name!r}, which trains at α={run.fixed_alpha:g}, not the chosen α={alpha:g}"
        if run.seed in seeds:
            return f"runs lists {seeds[run.seed]!r} and {name!r}, both seed {run.seed}: Table I pools one run per seed"
        seeds[run.seed] = name
    for name in selected:  # every select run; one whose seed a numeric run at α has is not in runs
        if not params.experiments[name].selects_alpha:
            return f"selected_runs lists {name!r}, which is not a {SELECT} run"
    notes_raw = data.get("notes", [])
    notes = [str(n) for n in notes_raw] if isinstance(notes_raw, list) else [str(notes_raw)]
    left_out = [n for n in selects if n not in selected and n not in runs]
    if left_out:
        notes.append(f"{SELECT} run(s) of experiments not in {SELECTION_FILE}: {', '.join(left_out)} (stale file?)")
    source = data.get("source")
    return RlChoice(
        material=spec.material,
        ratio=spec.ratio,
        strategy=spec.strategy,
        alpha=alpha,
        runs=tuple(runs),
        source=source if isinstance(source, str) else "?",
        candidates=tuple(candidates),
        notes=tuple(notes),
    )


def resolved_alpha(run: RunSpec, choice: RlChoice | Any) -> float | None:
    """The α ``run`` trains at: its own, or (a ``select`` run) the one its group's ``choice`` records; None: unknown."""
    if not run.selects_alpha:
        return run.fixed_alpha
    return choice.alpha if isinstance(choice, RlChoice) else None
