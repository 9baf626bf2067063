"""The headline: the few numbers a run is compared on, the one metrics file of ``dvc.yaml``.

Contract: :func:`headline` takes Table I (:func:`pipeline.report.table1.table1`)
and the tracking summary (:func:`pipeline.report.tables.tracking_summary`)
and returns, per material of Table I::

    {<material>: {
        <protocol>: {"rl", "baseline", "do_nothing",
                     "rl_minus_baseline", "rl_minus_baseline_ci_lo", "rl_minus_baseline_ci_hi"},
        "rl_alpha", "tracking_mean_mm", "tracking_p95_mm"}}

for the protocols of :data:`pipeline.evaluation.config.PROTOCOLS` (``paper``,
``inversion``, ``random``, ``single``): each method's mean RMSE over seeds x
goals and the paired RL - baseline difference with its 95% bootstrap CI, in
metres, as in Table I (below zero: RL's error is lower); the α of Table I's
RL runs (``rl_selection.alpha``: the result of ``train@<group>``'s selection
on selection goals, not a params value); the tracking error of the track
stage in millimetres. A value Table I or the tracking file does not have is
``null``, never a stand-in. 27 numbers per material.

Why a file of its own: ``dvc exp show`` and ``dvc metrics show`` list every
value of every ``metrics:`` file, so the detailed files (Table I, the
evaluations, the tracking metrics) are plain outputs and this is the only
metric. It holds results only: no resolved config value (those are params,
which ``dvc exp show`` already lists from ``params.yaml``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pipeline.evaluation.config import PROTOCOLS

HEADLINE_FILE = "headline.json"

HEADLINE_METHODS = ("rl", "baseline", "do_nothing")


def _number(value: Any) -> float | None:
    return None if value is None else float(value)


def _protocol_headline(e: Mapping[str, Any], protocol: str) -> dict[str, float | None]:
    out = {m: _number((e.get(m) or {}).get(protocol, {}).get("mean")) for m in HEADLINE_METHODS}
    diff = (e.get("rl_minus_baseline") or {}).get(protocol) or {}
    ci = diff.get("ci95") or (None, None)
    out["rl_minus_baseline"] = _number(diff.get("mean"))
    out["rl_minus_baseline_ci_lo"], out["rl_minus_baseline_ci_hi"] = _number(ci[0]), _number(ci[1])
    return out


def headline(table: Mapping[str, Any], tracking: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The headline of one report (see the module docstring)."""
    out: dict[str, Any] = {}
    for material, e in table.items():
        entry: dict[str, Any] = {p: _protocol_headline(e, p) for p in PROTOCOLS}
        entry["rl_alpha"] = _number((e.get("rl_selection") or {}).get("alpha"))
        track = tracking.get(material) or {}
        entry["tracking_mean_mm"] = _number(track.get("mean_mm"))
        entry["tracking_p95_mm"] = _number(track.get("p95_mm"))
        out[material] = entry
    return out
