"""pipeline.report.rliable_view: rliable's IQM, probability of improvement and performance profile on
Table I's seeds x goals matrices (lower RMSE is better), deterministic; no subprocess."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.report.rliable_view import (
    TAU_POINTS,
    clear_cache,
    iqm,
    performance_profile,
    probability_of_improvement,
    rliable_view,
    tau_grid,
)
from pipeline.report.stats import GoalMatrix

REPS = 200


def matrix(values: list[list[float]] | np.ndarray, goals: list[int] | None = None) -> GoalMatrix:
    v = np.asarray(values, dtype=np.float64)
    return GoalMatrix(v, tuple(goals or range(100, 100 + v.shape[1])), tuple(f"s{i}" for i in range(v.shape[0])))


def global_rng_state() -> bytes:
    state = np.random.get_state(legacy=True)
    assert isinstance(state, tuple)
    return bytes(state[1].tobytes())


def rng_matrix(seed: int, rows: int, cols: int, scale: float = 0.05) -> GoalMatrix:
    return matrix(np.random.default_rng(seed).uniform(0.0, scale, size=(rows, cols)))


def test_iqm_is_the_interquartile_mean_of_all_runs_x_goals_in_metres() -> None:
    # 12 values: the IQM drops the lowest 3 and the highest 3 and averages the middle 6.
    x = matrix([[0.01, 0.50, 0.03, 0.04], [0.05, 0.06, 0.07, 0.08], [0.09, 0.10, 0.11, 0.90]])
    by_hand = float(np.mean(np.sort(x.values.ravel())[3:9]))
    out = iqm({"rl": x}, REPS, 0)["rl"]
    assert out["value"] == pytest.approx(by_hand)  # RMSE, not the negative score rliable was fed
    assert (out["n_runs"], out["n_goals"]) == (3, 4)
    lo, hi = out["ci95"]
    assert 0 < lo <= out["value"] <= hi  # in metres: the ends of the negated interval are swapped back


def test_one_run_has_a_point_interval_as_rliables_own_bootstrap_gives() -> None:
    from rliable import library, metrics

    x = matrix([[0.02, 0.04, 0.01, 0.03, 0.05]])
    out = iqm({"baseline": x}, REPS, 0)["baseline"]
    assert out["ci95"] == [out["value"], out["value"]] and out["value"] == pytest.approx(0.03)
    _, ci = library.get_interval_estimates({"b": -x.values}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=50)
    assert -ci["b"][:, 0] == pytest.approx(out["ci95"])
    profile, bands = performance_profile({"baseline": x}, REPS, 0)
    assert bands["baseline"]["lo"] == profile["baseline"] == bands["baseline"]["hi"]


def test_probability_of_improvement_is_1_when_rl_is_better_on_every_goal_and_half_for_equal_matrices() -> None:
    base = rng_matrix(1, 1, 6, scale=0.05)
    rl = matrix(base.values.repeat(3, axis=0) - np.array([[0.001], [0.002], [0.003]]))  # 3 runs, each below, every goal
    better = probability_of_improvement(rl, base, REPS, 0)
    assert better["value"] == 1.0 and better["ci95"] == [1.0, 1.0]
    assert better["n_goals"] == 6 and better["n_runs"] == [3, 1]
    assert probability_of_improvement(base, rl, REPS, 0)["value"] == 0.0  # lower RMSE wins, not higher
    same = rng_matrix(2, 3, 5)
    tie = probability_of_improvement(same, same, REPS, 0)
    assert tie["value"] == 0.5 and tie["ci95"][0] <= 0.5 <= tie["ci95"][1]


def test_probability_of_improvement_is_rliables_on_the_common_goals() -> None:
    from rliable import metrics

    rl = matrix(np.random.default_rng(3).uniform(0, 0.05, (3, 5)), goals=[1, 2, 3, 4, 5])
    base = matrix(np.random.default_rng(4).uniform(0, 0.05, (2, 4)), goals=[2, 3, 5, 9])
    out = probability_of_improvement(rl, base, REPS, 0)
    common = [2, 3, 5]
    expected = metrics.probability_of_improvement(-rl.restrict(common).values, -base.restrict(common).values)
    assert out["value"] == pytest.approx(float(expected)) and out["n_goals"] == 3 and out["n_runs"] == [3, 2]
    lo, hi = out["ci95"]
    assert 0.0 <= lo <= out["value"] <= hi <= 1.0
    assert probability_of_improvement(rl, matrix([[0.1]], goals=[42]), REPS, 0) == {
        "value": None,
        "ci95": None,
        "n_goals": 0,
        "n_runs": None,
    }
    assert probability_of_improvement(rl, None, REPS, 0)["value"] is None


def test_profile_is_the_share_at_or_below_tau_and_monotone() -> None:
    mats = {"rl": rng_matrix(5, 3, 8), "baseline": rng_matrix(6, 1, 8, scale=0.08)}
    profile, bands = performance_profile(mats, REPS, 0)
    taus = np.array(profile["tau"])
    assert len(taus) == TAU_POINTS and taus[0] == 0.0
    assert taus[-1] == pytest.approx(1.02 * max(float(x.values.max()) for x in mats.values()), abs=1e-6)
    for method, x in mats.items():
        share = np.array(profile[method])
        assert share == pytest.approx([np.mean(x.values <= t) for t in taus], abs=1e-6)  # rounded to 6 digits
        assert np.all(np.diff(share) >= 0) and share[0] == 0.0 and share[-1] == 1.0
        lo, hi = np.array(bands[method]["lo"]), np.array(bands[method]["hi"])
        assert np.all(lo <= share + 1e-12) and np.all(share <= hi + 1e-12)
    # RMSE exactly at a threshold counts (<=, not <)
    at = matrix([[0.01, 0.02, 0.03, 0.04]])
    profile, _ = performance_profile({"rl": at}, REPS, 0, taus=[0.0, 0.02, 0.04])
    assert profile == {"tau": [0.0, 0.02, 0.04], "rl": [0.0, 0.5, 1.0]}


def test_two_calls_give_the_same_numbers_and_leave_numpys_global_rng_alone() -> None:
    mats = {"rl": rng_matrix(7, 3, 8), "baseline": rng_matrix(8, 1, 8), "do_nothing": rng_matrix(9, 1, 8, scale=0.1)}
    np.random.seed(123)
    before = global_rng_state()
    clear_cache()
    first = rliable_view(mats, REPS, 0)
    assert global_rng_state() == before
    clear_cache()  # computed again, not remembered
    assert rliable_view(mats, REPS, 0) == first
    assert rliable_view(mats, REPS, 0) == first  # remembered
    assert json.loads(json.dumps(first)) == first  # JSON-able, no NaN
    other_seed = rliable_view(mats, REPS, 1)
    assert other_seed["iqm"]["rl"]["value"] == first["iqm"]["rl"]["value"]
    assert other_seed["iqm"]["rl"]["ci95"] != first["iqm"]["rl"]["ci95"]
    # a method's interval does not depend on which other methods are there (on the same tau grid)
    alone = rliable_view({"rl": mats["rl"]}, REPS, 0, taus=first["profile"]["tau"])
    assert alone["iqm"]["rl"] == first["iqm"]["rl"]
    assert alone["profile_ci95"]["rl"] == first["profile_ci95"]["rl"]


def test_a_method_without_a_matrix_is_skipped() -> None:
    mats = {"rl": rng_matrix(10, 2, 4), "baseline": None, "do_nothing": rng_matrix(11, 1, 4)}
    out = rliable_view(mats, REPS, 0)
    assert set(out) == {"iqm", "probability_of_improvement", "profile", "profile_ci95"}
    assert set(out["iqm"]) == {"rl", "do_nothing"}
    assert set(out["profile"]) == {"tau", "rl", "do_nothing"} and set(out["profile_ci95"]) == {"rl", "do_nothing"}
    assert out["probability_of_improvement"]["rl_vs_baseline"]["value"] is None
    assert tau_grid({"rl": None}) == []
    empty = rliable_view({"rl": None, "baseline": None}, REPS, 0)
    assert empty["iqm"] == {} and empty["profile"] == {"tau": []} and empty["profile_ci95"] == {}
