"""pipeline.report.stats: the seeds x goals matrices, the two-way bootstrap and the paired
difference, on synthetic RMSEs whose truth is known."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.report.stats import GoalMatrix, bootstrap_mean, cell_stats, goal_matrix, paired_difference


def test_goal_matrix_averages_repeats_and_keeps_the_goals_every_seed_has() -> None:
    x = goal_matrix({"s0": [(3, 0.1), (1, 0.2), (3, 0.3), (2, 0.4)], "s1": [(1, 0.5), (3, 0.6)]})
    assert x is not None and x.goals == (1, 3) and x.seeds == ("s0", "s1") and x.dropped_goals == (2,)
    np.testing.assert_allclose(x.values, [[0.2, 0.2], [0.5, 0.6]])  # goal 3 of s0: mean of its two scores
    assert (x.n_seeds, x.n_goals) == (2, 2)
    assert goal_matrix({}) is None and goal_matrix({"a": [(1, 0.1)], "b": [(2, 0.1)]}) is None


def test_cell_is_deterministic_and_counts_seeds_and_goals() -> None:
    rng = np.random.default_rng(1)
    x = GoalMatrix(rng.uniform(0.02, 0.08, (3, 10)), tuple(range(10)), ("a", "b", "c"))
    cell = cell_stats(x, 2000, 0)
    assert cell == cell_stats(x, 2000, 0)  # same seed, same interval
    assert cell["ci95"] != cell_stats(x, 2000, 1)["ci95"]
    assert (cell["n_seeds"], cell["n_goals"]) == (3, 10)
    assert cell["mean"] == pytest.approx(x.values.mean()) and cell["std"] == pytest.approx(x.values.std())
    lo, hi = cell["ci95"]
    assert cell["min"] < lo < cell["mean"] < hi < cell["max"]
    empty = cell_stats(None, 2000, 0)
    assert empty == {"mean": None, "std": None, "min": None, "max": None, "ci95": None, "n_seeds": 0, "n_goals": 0}


def test_one_seed_is_the_ordinary_bootstrap_over_goals() -> None:
    rng = np.random.default_rng(2)
    values = rng.normal(0.05, 0.01, 400)
    lo, hi = bootstrap_mean(GoalMatrix(values[None], tuple(range(400)), ("only",)), 4000, 0)
    half = 1.96 * values.std() / np.sqrt(values.size)  # the normal-theory interval, which it must match at n = 400
    assert lo == pytest.approx(values.mean() - half, abs=0.15 * half)
    assert hi == pytest.approx(values.mean() + half, abs=0.15 * half)


def test_interval_widens_with_the_seed_spread() -> None:
    rng = np.random.default_rng(3)
    goals = rng.normal(0.05, 0.01, 20)
    tight = GoalMatrix(np.stack([goals + 0.0005 * k for k in range(4)]), tuple(range(20)), tuple("abcd"))
    loose = GoalMatrix(np.stack([goals + 0.02 * k for k in range(4)]), tuple(range(20)), tuple("abcd"))
    width = [np.diff(bootstrap_mean(x, 2000, 0))[0] for x in (tight, loose)]
    assert width[1] > 2 * width[0]


def test_coverage_of_the_true_mean_is_about_95_percent() -> None:
    """Goal effects + seed effects + noise with a known mean: the interval covers it in ~95% of datasets."""
    rng = np.random.default_rng(4)
    mu, hits, n_datasets = 0.05, 0, 300
    for _ in range(n_datasets):
        x = mu + rng.normal(0, 0.01, (1, 30)) + rng.normal(0, 0.003, (5, 1)) + rng.normal(0, 0.004, (5, 30))
        lo, hi = bootstrap_mean(GoalMatrix(x, tuple(range(30)), tuple("abcde")), 500, int(rng.integers(1 << 30)))
        hits += lo <= mu <= hi
    # Measured 0.93 (percentile intervals over 5 seeds run a little narrow); resampling the goals
    # alone, which ignores the seed effect, covers 0.87 of these datasets.
    assert 0.90 <= hits / n_datasets <= 0.99


def test_paired_difference_pairs_goals_and_detects_a_consistent_gain() -> None:
    rng = np.random.default_rng(5)
    hard = rng.uniform(0.02, 0.12, 12)  # goals differ a lot; the methods differ by 5 mm on each
    rl = GoalMatrix(np.stack([hard - 0.005 + rng.normal(0, 0.001, 12) for _ in range(3)]), tuple(range(12)), tuple("abc"))
    base = GoalMatrix(hard[None], tuple(range(12)), ("baseline",))
    diff = paired_difference(rl, base, 2000, 0)
    assert diff["mean"] == pytest.approx(-0.005, abs=0.001) and diff["n_goals"] == 12 and diff["n_seeds"] == [3, 1]
    assert diff["ci95"][1] < 0  # the pairing removes the goal spread; unpaired intervals would overlap
    assert diff["share_of_goals_better"] == 1.0
    unpaired = [bootstrap_mean(x, 2000, 0) for x in (rl, base)]
    assert unpaired[0][1] > unpaired[1][0]
    assert diff == paired_difference(rl, base, 2000, 0)
    # goals only one side has are left out of the pairing
    other = GoalMatrix(hard[None, :6], tuple(range(6, 12)), ("b",))
    assert paired_difference(rl, other, 500, 0)["n_goals"] == 6
    assert paired_difference(rl, GoalMatrix(hard[None, :2], (100, 101), ("b",)), 500, 0)["mean"] is None
