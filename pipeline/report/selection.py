"""Which RL runs Table I shows: the setting ``report.rl_runs`` names, at the α chosen on TRAINING goals.

Contract: ``report.rl_runs[material]`` names a run; its (material, ratio,
strategy) is Table I's RL setting. The *candidates* are every
``experiments`` run of that setting (any α, any seed, any study; the α
sweep's runs among them). With train-goal evaluations
(:attr:`~pipeline.report.inputs.ReportData.train_scores`, the
``evaluate_sim --goal-split train`` files of ``reports/eval/sim-train/``),
each α's score is the mean over its seeds of their ``selection_rmse_m``
(mean RMSE over ``evaluate.selection_protocols`` on training goals), and
the α with the lowest score is chosen (ties: the smaller α). Without them,
or when no candidate has one, the named run's α is used
(``source: report.rl_runs``). Either way the chosen α's runs, one per seed
(a seed trained twice, e.g. under two studies, counts once: the first run
name), are pooled for Table I and Fig. 6 shows the first.

:func:`choose_rl` reads nothing: it sees the train-goal scores and the
params only, so no test-goal metric can steer the choice.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.report.config import ReportParams
from pipeline.report.inputs import Missing
from pipeline.runs import RunSpec


@dataclass(frozen=True)
class RlChoice:
    """Table I's RL runs of one material and how they were chosen."""

    material: str
    ratio: float
    strategy: str
    alpha: float
    runs: tuple[str, ...]  # one per seed, by seed
    source: str  # "train-goal evaluations" | "report.rl_runs"
    candidates: tuple[dict[str, Any], ...]  # per alpha: its runs, their train-goal scores, the mean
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


def candidate_runs(params: ReportParams, material: str) -> list[RunSpec]:
    """Every run of the setting ``report.rl_runs[material]`` names, whatever its α and seed."""
    named = params.experiments[params.report.rl_runs[material]]
    return [
        r
        for r in params.experiments.values()
        if r.material == named.material and math.isclose(r.ratio, named.ratio) and r.strategy == named.strategy
    ]


def one_per_seed(runs: list[RunSpec]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(the first run name of each seed, by seed; the duplicates left out)."""
    kept: dict[int, str] = {}
    dropped = []
    for r in sorted(runs, key=lambda r: (r.seed, r.run)):
        if r.seed in kept:
            dropped.append(r.run)
        else:
            kept[r.seed] = r.run
    return tuple(kept.values()), tuple(dropped)


def choose_rl(params: ReportParams, material: str, train_scores: Mapping[str, float | Missing] | None) -> RlChoice:
    """The α of Table I's RL for ``material`` and the runs that pool its seeds."""
    named = params.experiments[params.report.rl_runs[material]]
    runs = candidate_runs(params, material)
    by_alpha: dict[float, list[RunSpec]] = {}
    for r in runs:
        by_alpha.setdefault(float(r.alpha), []).append(r)
    candidates: list[dict[str, Any]] = []
    for alpha in sorted(by_alpha):
        scores = {r.run: train_scores.get(r.run) for r in by_alpha[alpha]} if train_scores is not None else {}
        usable = {k: v for k, v in scores.items() if isinstance(v, float)}
        candidates.append(
            {
                "alpha": alpha,
                "runs": sorted(r.run for r in by_alpha[alpha]),
                "train_rmse": usable,
                "train_rmse_mean": float(np.mean(list(usable.values()))) if usable else None,
                "n_seeds_scored": len(usable),
            }
        )
    scored = [c for c in candidates if c["train_rmse_mean"] is not None]
    notes: list[str] = []
    if scored:
        best = min(scored, key=lambda c: (c["train_rmse_mean"], c["alpha"]))
        alpha, source = float(best["alpha"]), "train-goal evaluations"
    else:
        alpha, source = float(named.alpha), "report.rl_runs"
        if train_scores is not None:
            notes.append("no candidate run has a usable train-goal evaluation; the alpha of report.rl_runs is used")
    chosen, dropped = one_per_seed(by_alpha[alpha])
    if dropped:
        notes.append(f"same seed trained twice, left out: {', '.join(dropped)}")
    return RlChoice(material, named.ratio, named.strategy, alpha, chosen, source, tuple(candidates), tuple(notes))
