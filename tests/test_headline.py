"""pipeline.report.headline: the few numbers of Table I and tracking that `dvc exp show` lists
(the pipeline run's check of the file: tests/test_pipeline_e2e.py)."""

from __future__ import annotations

from typing import Any

from pipeline.evaluation.config import PROTOCOLS
from pipeline.report.headline import headline


def _cell(mean: float | None) -> dict[str, Any]:
    ci = None if mean is None else [mean - 0.001, mean + 0.001]
    return {"mean": mean, "std": 0.0, "ci95": ci, "n_seeds": 1, "n_goals": 3, "share_of_do_nothing_removed": None}


def _material(rl: float | None, base: float, nothing: float) -> dict[str, Any]:
    """One material of Table I as pipeline.report.table1.table1 returns it (protocol i adds i/100)."""
    entry: dict[str, Any] = {"runs": {}, "rl_selection": {"alpha": 2.5, "ratio": 8}, "missing": {}}
    for method, value in (("rl", rl), ("baseline", base), ("do_nothing", nothing), ("end_pose_replay", 0.001)):
        entry[method] = {p: _cell(None if value is None else value + i / 100) for i, p in enumerate(PROTOCOLS)}
    entry["rl_minus_baseline"] = {
        p: (
            {"mean": None, "ci95": None, "n_goals": 0, "n_seeds": None}
            if rl is None
            else {"mean": rl - base, "ci95": [rl - base - 0.002, rl - base + 0.002], "n_goals": 3, "n_seeds": 1}
        )
        for p in PROTOCOLS
    }
    return entry


def _leaves(obj: Any) -> list[Any]:
    return [x for v in obj.values() for x in _leaves(v)] if isinstance(obj, dict) else [obj]


def test_headline_holds_each_protocols_methods_the_paired_difference_and_tracking() -> None:
    table = {"soft": _material(0.03, 0.05, 0.09), "elastic": _material(None, 0.04, 0.08)}
    tracking = {"soft": {"mean_mm": 1.5, "p95_mm": 4.0, "max_mm": 9.0}}  # elastic: its file was missing
    out = headline(table, tracking)
    assert list(out) == ["soft", "elastic"]
    soft = out["soft"]
    assert set(soft) == {*PROTOCOLS, "rl_alpha", "tracking_mean_mm", "tracking_p95_mm"}
    assert soft["paper"] == {
        "rl": 0.03,
        "baseline": 0.05,
        "do_nothing": 0.09,
        "rl_minus_baseline": 0.03 - 0.05,
        "rl_minus_baseline_ci_lo": 0.03 - 0.05 - 0.002,
        "rl_minus_baseline_ci_hi": 0.03 - 0.05 + 0.002,
    }
    assert soft["single"]["baseline"] == 0.05 + PROTOCOLS.index("single") / 100
    assert (soft["rl_alpha"], soft["tracking_mean_mm"], soft["tracking_p95_mm"]) == (2.5, 1.5, 4.0)
    # What Table I or tracking lacks is null, not a stand-in; the reference oracle and config values are left out.
    table["elastic"]["rl_selection"]["alpha"] = None  # no selection: no RL runs
    out = headline(table, tracking)
    elastic = out["elastic"]
    assert elastic["paper"]["rl"] is None and elastic["paper"]["rl_minus_baseline_ci_lo"] is None
    assert elastic["paper"]["baseline"] == 0.04 and elastic["tracking_mean_mm"] is None and elastic["rl_alpha"] is None
    leaves = _leaves(out)
    assert len(leaves) == 2 * (6 * len(PROTOCOLS) + 3) <= 80
    assert all(v is None or isinstance(v, float) for v in leaves)
