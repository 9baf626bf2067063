"""The report's other tables, derived from :class:`~pipeline.report.inputs.ReportData` (Fig. 5 data).

Table I is :mod:`pipeline.report.table1`.

* :func:`sweep_points`: the settings of one Fig. 5 sweep, seeds pooled, with
  :func:`sweep_summary_rows` / :func:`sweep_shape_rows` for ``dvc plots``.
* :func:`tracking_summary` and :func:`run_rows` (the per-run metrics table:
  baseline, reference policies, then every training run; a ``select``
  run's α is the one its group's ``selection.json`` records, ``select``
  while that is missing). A ``select`` run is never a sweep point
  (:meth:`~pipeline.report.config.SweepConfig.selects`).

Pure functions of their arguments; formatting helpers (:func:`fmt`,
:func:`mean_std`, :func:`value_range`) write "missing" for absent values.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from pipeline.report.config import SweepConfig
from pipeline.report.inputs import (
    REFERENCES,
    Evaluation,
    Missing,
    ReportData,
    baseline_name,
    missing_text,
    number,
    reference_name,
)
from pipeline.train.runs import RunSpec


def fmt(value: float | None, digits: int = 3) -> str:
    return "missing" if value is None else f"{value:.{digits}f}"


def mean_std(stats: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not stats or stats.get("mean") is None:
        return "missing"
    std = stats.get("std")
    return f"{stats['mean']:.{digits}f} ± {std:.{digits}f}" if std is not None else f"{stats['mean']:.{digits}f}"


def value_range(stats: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not stats or stats.get("min") is None or stats.get("max") is None:
        return "missing"
    return f"[{stats['min']:.{digits}f}, {stats['max']:.{digits}f}]"


@dataclass(frozen=True)
class SweepPoint:
    """One setting of a sweep: its runs' per-shape RMSEs pooled over seeds."""

    value: float  # the swept ratio or alpha
    runs: tuple[str, ...]
    rmse: tuple[float, ...]  # pooled per-shape RMSEs of the usable runs
    missing: tuple[str, ...]  # runs of this setting that are unusable

    @property
    def label_suffix(self) -> str:
        if not self.rmse:
            return "\n(missing)"
        if self.missing:
            return f"\n({len(self.runs) - len(self.missing)}/{len(self.runs)} runs)"
        return ""


SweepAxis = Literal["ratio", "alpha"]


def sweep_points(data: ReportData, sweep: SweepConfig, axis: SweepAxis) -> list[SweepPoint]:
    """The settings of one sweep in increasing ``axis`` order; seeds of a setting pooled."""
    by_value: dict[float, list[RunSpec]] = {}
    for run in data.params.experiments.values():
        if sweep.selects(run):
            by_value.setdefault(float(getattr(run, axis)), []).append(run)
    points = []
    for value in sorted(by_value):
        runs = sorted(by_value[value], key=lambda r: (r.seed, r.run))
        rmse: list[float] = []
        missing = []
        for run in runs:
            ev = data.evaluation(run.run)
            if isinstance(ev, Missing):
                missing.append(run.run)
            else:
                rmse.extend(ev.rmse_per_shape)
        points.append(SweepPoint(value, tuple(r.run for r in runs), tuple(rmse), tuple(missing)))
    return points


def axis_label(axis: str, value: float) -> str:
    text = f"{value:g}"
    return f"{text}x" if axis == "ratio" else f"α={text}"


def sweep_summary_rows(points: Sequence[SweepPoint], axis: str, baseline: Evaluation | Missing) -> list[dict[str, Any]]:
    """Per-setting rows for ``dvc plots`` (usable settings only; missing ones are in the HTML/PNG)."""
    base_mean = None if isinstance(baseline, Missing) else baseline.stats()["mean"]
    rows = []
    for p in points:
        if not p.rmse:
            continue
        arr = np.asarray(p.rmse)
        rows.append(
            {
                axis: f"{p.value:g}",
                "rmse_mean": float(arr.mean()),
                "rmse_std": float(arr.std()),
                "rmse_min": float(arr.min()),
                "rmse_max": float(arr.max()),
                "n_shapes": int(arr.size),
                "n_runs": len(p.runs) - len(p.missing),
                "baseline_rmse_mean": "" if base_mean is None else base_mean,
            }
        )
    return rows


def sweep_shape_rows(points: Sequence[SweepPoint], axis: str) -> list[dict[str, Any]]:
    """One row per pooled per-shape RMSE (a scatter of the Fig. 5 box contents)."""
    return [{axis: f"{p.value:g}", "rmse": v} for p in points for v in p.rmse]


def tracking_summary(data: ReportData) -> dict[str, Any]:
    """``{material: {mean_mm, p95_mm, max_mm}}`` of the usable tracking files."""
    return {m: dict(v) for m, v in data.tracking.items() if not isinstance(v, Missing)}


def run_rows(data: ReportData) -> list[dict[str, Any]]:
    """The per-run metrics table: baselines and reference policies, then every training run."""
    rows = []
    for material in data.params.materials:
        rows.append(_run_row(data, baseline_name(material), None))
        rows.extend(_run_row(data, reference_name(r, material), None) for r in REFERENCES)
    for run in data.params.experiments.values():
        rows.append(_run_row(data, run.run, run))
    return rows


def _run_row(data: ReportData, name: str, run: RunSpec | None) -> dict[str, Any]:
    ev = data.evaluation(name)
    policy, _, material = name.rpartition("-")
    row: dict[str, Any] = {
        "run": name,
        "study": run.study if run else ("baseline" if policy == "baseline" else "reference"),
        "material": run.material if run else material,
        "ratio": run.ratio if run else None,
        "alpha": data.run_alpha(run) if run else None,  # None for a select run: not chosen (yet)
        "alpha_selected": run.selects_alpha if run else False,  # chosen by train@<group>, not set in params
        "seed": run.seed if run else None,
    }
    if isinstance(ev, Missing):
        row["evaluation"] = missing_text(ev)
        row.update(dict.fromkeys(("rmse", "random", "inversion_success")))
    else:
        row["evaluation"] = "ok" + (f" ({'; '.join(ev.notes)})" if ev.notes else "")
        row["rmse"] = ev.stats() if ev.rmse_per_shape else None  # a from_source-only reference has no paper numbers
        row["random"] = ev.random
        row["inversion_success"] = ev.inversion_success
    if run is not None:
        tm = data.train.get(name)
        if isinstance(tm, Missing) or tm is None:
            row["training"] = missing_text(tm) if tm else "missing"
            row["losses"] = None
            row["total_steps"] = None
        else:
            row["training"] = "ok"
            row["losses"] = {k: number(v) for k, v in tm["losses"].items()}
            row["total_steps"] = tm.get("total_steps")
    return row
