"""rliable (Agarwal et al. 2021) as a second view of Table I: IQM, probability of improvement, profiles.

The primary statistics stay :mod:`pipeline.report.stats` (mean, two-way
bootstrap over seeds x goals, paired difference). This module computes, with
the ``rliable`` library itself, for one material and one protocol from
``{method: GoalMatrix | None}`` (rows runs, columns goals; rliable's
``(num_runs, num_tasks)`` with tasks = goals; a ``None`` method is skipped):

* ``iqm``: the interquartile mean (``rliable.metrics.aggregate_iqm``, the 25%
  trimmed mean over all runs x goals) with its 95% stratified bootstrap
  interval (``rliable.library.get_interval_estimates``: runs resampled with
  replacement within each goal, goals kept; rliable's default,
  ``task_bootstrap=False``). A method with one row (a deterministic policy)
  has nothing to resample: its interval is a point;
* ``probability_of_improvement``: ``rl_vs_baseline`` is
  ``rliable.metrics.probability_of_improvement`` of RL over the baseline on
  the goals both scored (rliable requires the same tasks, so both matrices
  are restricted to their common columns; their run counts may differ: the
  Mann-Whitney U per goal compares every RL run with every baseline run and
  rliable's ``StratifiedIndependentBootstrap`` resamples each method's runs
  on its own). 1 means every RL run beats every baseline run on every goal,
  0.5 no difference; ties count a half;
* ``profile``: the performance profile, the share of runs x goals with
  RMSE <= tau over a tau grid (``tau_grid``: :data:`TAU_POINTS` thresholds
  from 0 to just above the largest RMSE of any method), with 95% bootstrap
  bands (``profile_ci95``), by ``rliable.library.create_performance_profile``.

Lower RMSE is better, rliable assumes higher scores are: every matrix is
fed to rliable as negative RMSE. The IQM is reported back in metres of RMSE
(IQM(-x) = -IQM(x); the interval's ends swap), P(improvement) of -RMSE is the
probability that RL's RMSE is lower, and the profile's custom function
(rliable's ``custom_profile_func`` hook) counts ``-score <= tau``, the
non-strict "RMSE <= tau" (rliable's default counts ``score > tau``).

Replicates and seed: ``reps`` is ``report.n_bootstrap``, the seed
``report.bootstrap_seed``. rliable draws its resampling indices from numpy's
global RNG (``np.random.choice``; its ``random_state`` argument does not
reach them), so each interval is computed with the global RNG seeded with
``seed`` and its previous state restored afterwards: equal inputs give equal
numbers, and one method's interval does not depend on which other methods
are present. Percentile intervals, level :data:`pipeline.report.stats.CI_LEVEL`.

Cost: scipy's Mann-Whitney U takes about a millisecond a call, so the
probability of improvement memoises the per-goal value of each resampled
(multiset of) runs; the numbers are rliable's, exactly. A method with one
row (a deterministic policy) has nothing to resample: its IQM interval and
profile band are the point, taken as such without running the bootstrap.
Each result is memoised by its inputs (:func:`clear_cache`), so the report's
repeated requests cost one computation.

Pure: no I/O; ``rliable`` (and ``arch``) are imported on first use.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from functools import lru_cache
from typing import Any

import numpy as np

from pipeline.report.stats import CI_LEVEL, GoalMatrix

TAU_POINTS = 101  # the profile's tau grid: 0 to just above the largest RMSE of any method
TAU_DIGITS = 6  # taus are rounded (m) before use, so the JSON's tau is the threshold applied
SHARE_DIGITS = 6  # the profile's shares and bands, rounded for the JSON (Table I holds a profile per protocol)
IMPROVEMENT_PAIRS = (("rl", "baseline"),)  # probability_of_improvement entries: "<x>_vs_<y>", x over y


def _rliable() -> tuple[Any, Any]:
    """``rliable.library`` and ``rliable.metrics`` (imported late: arch and statsmodels take about 2 s)."""
    from rliable import library, metrics

    return library, metrics


@contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """numpy's global RNG seeded with ``seed`` for the block, its previous state restored after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _usable(matrices: Mapping[str, GoalMatrix | None]) -> dict[str, GoalMatrix]:
    return {m: x for m, x in matrices.items() if x is not None and x.values.size > 0}


def _scores(x: GoalMatrix) -> np.ndarray:
    """rliable's score matrix of ``x``: negative RMSE (higher is better), (runs, goals)."""
    return -np.asarray(x.values, dtype=np.float64)


def _number(v: Any) -> float | None:
    f = float(v)
    return f if math.isfinite(f) else None


def _rounded(v: Any) -> float | None:
    f = _number(v)
    return None if f is None else round(f, SHARE_DIGITS)


def _interval(lo: Any, hi: Any) -> list[float | None]:
    return [_number(lo), _number(hi)]


# The rliable calls proper, on negative-RMSE score matrices as hashable (bytes, shape) keys: memoised, since
# the report stage asks for the same numbers more than once (Table I twice, the paper profile for the figure
# and its CSV). Pure functions of their arguments, so a cached answer is the answer; :func:`clear_cache`.
ArrayKey = tuple[bytes, tuple[int, ...]]
CACHE_SIZE = 1024


def _key(scores: np.ndarray) -> ArrayKey:
    a = np.ascontiguousarray(scores, dtype=np.float64)
    return a.tobytes(), a.shape


def _array(key: ArrayKey) -> np.ndarray:
    return np.frombuffer(key[0], dtype=np.float64).reshape(key[1])


@lru_cache(maxsize=CACHE_SIZE)
def _iqm_scores(scores: ArrayKey, reps: int, seed: int) -> tuple[float, float, float]:
    """IQM of a score matrix and its interval (lo, hi), by rliable."""
    library, metrics = _rliable()
    x = _array(scores)
    if x.shape[0] == 1:
        # One run: every stratified resample is the matrix itself, so rliable's interval is the point
        # (skipping its reps calls of scipy's trim_mean, about 0.4 ms each).
        value = float(metrics.aggregate_iqm(x))
        return value, value, value
    with _seeded(seed):
        point, ci = library.get_interval_estimates(
            {"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps, confidence_interval_size=CI_LEVEL
        )
    lo, hi = ci["x"][:, 0]
    return float(point["x"][0]), float(lo), float(hi)


def iqm(matrices: Mapping[str, GoalMatrix | None], reps: int, seed: int) -> dict[str, dict[str, Any]]:
    """Per method: ``{"value", "ci95", "n_runs", "n_goals"}``, the IQM of its RMSEs (m) with rliable's interval."""
    out: dict[str, dict[str, Any]] = {}
    for method, x in _usable(matrices).items():
        value, lo, hi = _iqm_scores(_key(_scores(x)), reps, seed)
        out[method] = {  # of -RMSE: negated, the interval's ends swap
            "value": _number(-value),
            "ci95": _interval(-hi, -lo),
            "n_runs": x.n_seeds,
            "n_goals": x.n_goals,
        }
    return out


def _memoised_improvement(metrics: Any) -> Callable[[np.ndarray, np.ndarray], float]:
    """rliable's probability_of_improvement as the mean of its per-goal values, each computed once per
    (multiset of x's runs, multiset of y's runs) of that goal: the same number, without a Mann-Whitney U
    per goal and replicate (a goal's value depends only on its two columns, in any order)."""
    cache: dict[tuple[bytes, bytes], float] = {}

    def per_goal(xc: np.ndarray, yc: np.ndarray) -> float:
        xs, ys = np.sort(xc), np.sort(yc)
        key = (xs.tobytes(), ys.tobytes())
        if key not in cache:
            cache[key] = float(metrics.probability_of_improvement(xs[:, None], ys[:, None]))
        return cache[key]

    def probability(x: np.ndarray, y: np.ndarray) -> float:
        return float(np.mean([per_goal(x[:, g], y[:, g]) for g in range(x.shape[1])]))

    return probability


@lru_cache(maxsize=CACHE_SIZE)
def _improvement_scores(x: ArrayKey, y: ArrayKey, reps: int, seed: int) -> tuple[float, float, float]:
    """P(x > y) of two score matrices on the same goals and its interval (lo, hi), by rliable."""
    library, metrics = _rliable()
    with _seeded(seed):
        point, ci = library.get_interval_estimates(
            {"pair": (_array(x), _array(y))}, _memoised_improvement(metrics), reps=reps, confidence_interval_size=CI_LEVEL
        )
    lo, hi = np.ravel(ci["pair"])
    return float(point["pair"]), float(lo), float(hi)


def probability_of_improvement(x: GoalMatrix | None, y: GoalMatrix | None, reps: int, seed: int) -> dict[str, Any]:
    """P(x's RMSE < y's) on their common goals with rliable's interval: ``{"value", "ci95", "n_goals", "n_runs"}``."""
    goals = [g for g in x.goals if g in y.goals] if x is not None and y is not None else []
    if x is None or y is None or not goals:
        return {"value": None, "ci95": None, "n_goals": 0, "n_runs": None}
    sx, sy = (_key(_scores(m.restrict(goals))) for m in (x, y))
    value, lo, hi = _improvement_scores(sx, sy, reps, seed)
    return {"value": _number(value), "ci95": _interval(lo, hi), "n_goals": len(goals), "n_runs": [x.n_seeds, y.n_seeds]}


def tau_grid(matrices: Mapping[str, GoalMatrix | None], points: int = TAU_POINTS) -> list[float]:
    """``points`` thresholds (m) from 0 to 1.02 x the largest RMSE of any method, rounded; empty without data."""
    usable = _usable(matrices)
    if not usable:
        return []
    top = max(float(x.values.max()) for x in usable.values())
    return [round(float(t), TAU_DIGITS) for t in np.linspace(0.0, top * 1.02, points)]


def _share_at_most(scores: np.ndarray, taus: Any) -> np.ndarray:
    """rliable profile function on negative RMSE: per tau, the share of runs x goals with RMSE <= tau."""
    rmse = -np.asarray(scores).reshape(-1)
    return np.mean(rmse[None, :] <= np.asarray(taus, dtype=np.float64)[:, None], axis=1)


@lru_cache(maxsize=CACHE_SIZE)
def _profile_scores(scores: ArrayKey, taus: tuple[float, ...], reps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The profile of a score matrix on ``taus`` and its (2, len(taus)) band, by rliable."""
    library, _ = _rliable()
    x, grid = _array(scores), np.asarray(taus, dtype=np.float64)
    if x.shape[0] == 1:  # one run: the band is the profile (as for the IQM)
        share = _share_at_most(x, grid)
        share.setflags(write=False)  # memoised: read-only
        return share, np.stack([share, share])
    with _seeded(seed):
        point, ci = library.create_performance_profile(
            {"x": x}, grid, custom_profile_func=_share_at_most, reps=reps, confidence_interval_size=CI_LEVEL
        )
    share, band = np.array(point["x"], dtype=np.float64), np.array(ci["x"], dtype=np.float64)
    share.setflags(write=False)  # memoised: read-only
    band.setflags(write=False)
    return share, band


def performance_profile(
    matrices: Mapping[str, GoalMatrix | None], reps: int, seed: int, taus: Sequence[float] | None = None
) -> tuple[dict[str, list[float]], dict[str, dict[str, list[float | None]]]]:
    """``({"tau": [...], method: [share <= tau, ...]}, {method: {"lo": [...], "hi": [...]}})`` by rliable."""
    grid = [float(t) for t in taus] if taus is not None else tau_grid(matrices)
    profile: dict[str, list[float]] = {"tau": grid}
    bands: dict[str, dict[str, list[float | None]]] = {}
    if not grid:
        return profile, bands
    for method, x in _usable(matrices).items():
        share, band = _profile_scores(_key(_scores(x)), tuple(grid), reps, seed)
        profile[method] = [round(float(v), SHARE_DIGITS) for v in share]
        bands[method] = {k: [_rounded(v) for v in band[i]] for i, k in enumerate(("lo", "hi"))}
    return profile, bands


def clear_cache() -> None:
    """Forget the memoised rliable results (tests: to compute the same numbers again)."""
    for f in (_iqm_scores, _improvement_scores, _profile_scores):
        f.cache_clear()


def rliable_view(
    matrices: Mapping[str, GoalMatrix | None], reps: int, seed: int, taus: Sequence[float] | None = None
) -> dict[str, Any]:
    """One material and protocol: ``{"iqm", "probability_of_improvement", "profile", "profile_ci95"}`` (JSON-able)."""
    profile, bands = performance_profile(matrices, reps, seed, taus)
    return {
        "iqm": iqm(matrices, reps, seed),
        "probability_of_improvement": {
            f"{a}_vs_{b}": probability_of_improvement(matrices.get(a), matrices.get(b), reps, seed) for a, b in IMPROVEMENT_PAIRS
        },
        "profile": profile,
        "profile_ci95": bands,
    }
