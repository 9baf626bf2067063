"""Table I's statistics over seeds x goals: means, 95% bootstrap intervals, paired differences.

The paper reports one trial per setting (its §IV-E names that as a
limitation); here every cell of Table I is a matrix ``X`` of RMSEs, one row
per (training run, rollout seed) pair (a deterministic policy has one row per
rollout seed: ``evaluate.rollout_seeds`` perturbed starts) and one column per
goal (test episode id) or, for a chained protocol (``paper``, ``inversion``,
``random``: a goal starts where the one before ended), per whole sequence,
whose value is the mean over its goals (:func:`pipeline.report.table1.sequence_unit`).
``paper`` and ``inversion`` are one sequence each, so their intervals are over
runs and rollout seeds, given their fixed goals. A goal (or sequence) scored
several times in a row is first averaged. Every seed must
have scored the same goals; :func:`goal_matrix` keeps the goals all seeds
have.

Bootstrap (:func:`bootstrap_mean`): the two-way percentile bootstrap of the
grand mean. Each of ``n_resamples`` replicates draws ``S`` seeds and,
independently, ``G`` goals with replacement and takes the mean of the
``S x G`` resampled cells; the interval is the 2.5th and 97.5th percentile
of the replicates. Resampling both ways covers both sources of spread (a
new training seed, a new goal); with one seed it is the ordinary bootstrap
over goals.

Paired difference (:func:`paired_difference`, RL - baseline): goals pair by
test episode id. The statistic is the mean over goals of (the goal's mean
over RL seeds - its mean over baseline seeds); each replicate resamples the
goals once for both methods (the pairing) and each method's seeds
separately (a hierarchical bootstrap). A 95% interval below zero means RL's
error is lower on these goals beyond seed and goal noise.

Determinism: every call draws from ``numpy.random.default_rng(seed)``, so
equal inputs give an equal report. Pure numpy, no I/O.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CI_LEVEL = 0.95


@dataclass(frozen=True)
class GoalMatrix:
    """RMSEs (m) of one method on one protocol: rows seeds, columns goals."""

    values: np.ndarray  # (n_seeds, n_goals)
    goals: tuple[int, ...]  # test episode id of each column
    seeds: tuple[str, ...]  # the run (or policy) of each row
    dropped_goals: tuple[int, ...] = ()  # goals some seed did not score

    @property
    def n_seeds(self) -> int:
        return int(self.values.shape[0])

    @property
    def n_goals(self) -> int:
        return int(self.values.shape[1])

    def column(self, goal: int) -> np.ndarray:
        return self.values[:, self.goals.index(goal)]

    def restrict(self, goals: Sequence[int]) -> GoalMatrix:
        """The same matrix on ``goals`` (a subset of its own), in that order."""
        idx = [self.goals.index(g) for g in goals]
        return GoalMatrix(self.values[:, idx], tuple(goals), self.seeds, self.dropped_goals)


def goal_matrix(per_seed: Mapping[str, Sequence[tuple[int, float]]]) -> GoalMatrix | None:
    """``{seed: [(goal id, rmse), ...]}`` -> the matrix over the goals every seed has (``None`` if none)."""
    means: dict[str, dict[int, float]] = {}
    for seed, pairs in per_seed.items():
        by_goal: dict[int, list[float]] = {}
        for goal, value in pairs:
            by_goal.setdefault(int(goal), []).append(float(value))
        means[seed] = {g: float(np.mean(v)) for g, v in by_goal.items()}
    if not means:
        return None
    common = sorted(set.intersection(*(set(m) for m in means.values())))
    every = sorted(set.union(*(set(m) for m in means.values())))
    if not common:
        return None
    seeds = tuple(means)
    values = np.array([[means[s][g] for g in common] for s in seeds], dtype=np.float64)
    return GoalMatrix(values, tuple(common), seeds, tuple(g for g in every if g not in common))


def _weights(rng: np.random.Generator, n: int, n_resamples: int) -> np.ndarray:
    """(n_resamples, n) resampling weights: counts of n draws with replacement, over n."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=n_resamples) / n


def _interval(replicates: np.ndarray) -> list[float]:
    lo, hi = np.percentile(replicates, [50 * (1 - CI_LEVEL), 50 * (1 + CI_LEVEL)])
    return [float(lo), float(hi)]


def bootstrap_mean(x: GoalMatrix, n_resamples: int, seed: int) -> list[float]:
    """95% two-way percentile interval (seeds x goals) of the grand mean of ``x``."""
    rng = np.random.default_rng(seed)
    ws = _weights(rng, x.n_seeds, n_resamples)
    wg = _weights(rng, x.n_goals, n_resamples)
    return _interval(np.einsum("bs,sg,bg->b", ws, x.values, wg))


def cell_stats(x: GoalMatrix | None, n_resamples: int, seed: int) -> dict[str, Any]:
    """A Table I cell: mean, population std over all seed x goal values, min, max, ci95, n_seeds, n_goals."""
    if x is None or x.values.size == 0:
        return {"mean": None, "std": None, "min": None, "max": None, "ci95": None, "n_seeds": 0, "n_goals": 0}
    v = x.values
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "min": float(v.min()),
        "max": float(v.max()),
        "ci95": bootstrap_mean(x, n_resamples, seed),
        "n_seeds": x.n_seeds,
        "n_goals": x.n_goals,
    }


def paired_difference(a: GoalMatrix, b: GoalMatrix, n_resamples: int, seed: int) -> dict[str, Any]:
    """Mean and 95% interval of a - b over the goals both have (paired by goal id, seeds resampled per method)."""
    goals = [g for g in a.goals if g in b.goals]
    if not goals:
        return {"mean": None, "ci95": None, "n_goals": 0, "n_seeds": [a.n_seeds, b.n_seeds]}
    xa, xb = a.restrict(goals), b.restrict(goals)
    rng = np.random.default_rng(seed)
    wa = _weights(rng, xa.n_seeds, n_resamples)
    wb = _weights(rng, xb.n_seeds, n_resamples)
    wg = _weights(rng, len(goals), n_resamples)
    per_goal = xa.values.mean(axis=0) - xb.values.mean(axis=0)
    replicates = np.einsum("bs,sg,bg->b", wa, xa.values, wg) - np.einsum("bs,sg,bg->b", wb, xb.values, wg)
    return {
        "mean": float(per_goal.mean()),
        "ci95": _interval(replicates),
        "n_goals": len(goals),
        "n_seeds": [xa.n_seeds, xb.n_seeds],
        "share_of_goals_better": float(np.mean(per_goal < 0)),
    }


def versus_line(a: GoalMatrix, b: GoalMatrix, n_resamples: int, seed: int, names: tuple[str, str] = ("RL", "baseline")) -> str:
    """One printed line: ``a``'s mean [CI], ``b``'s mean, and the paired ``a - b`` [CI] (the curves' benchmarks)."""
    ci = bootstrap_mean(a, n_resamples, seed)
    diff = paired_difference(a, b, n_resamples, seed)
    lo, hi = diff["ci95"]
    return (
        f"{names[0]} {a.values.mean():.4f} [{ci[0]:.4f}, {ci[1]:.4f}]  {names[1]} {b.values.mean():.4f}  "
        f"{names[0]} - {names[1]} {diff['mean']:+.4f} [{lo:+.4f}, {hi:+.4f}]"
    )
