"""Writing the report: every output file, atomically, and Table I as MLflow metrics.

Contract: :func:`write_report` writes under ``<out>`` (paths from
``dvc.yaml``): ``headline.json`` (:mod:`~pipeline.report.headline`, the one
file ``dvc.yaml`` declares as a metric), ``table1.md`` / ``table1.json``
(Table I), ``tracking.json``,
the PNGs of :data:`~pipeline.report.figures.FIGURE_FILES`, ``plots/`` (CSV
files for ``dvc plots``, :func:`plot_files`, swapped in as one folder: the Fig. 5 sweeps,
the training curves, and per material the per-goal bars, the performance profile and
RMSE at the last gradient step, as the PNGs draw them),
``report_manifest.json`` (:func:`manifest`: resolved config, provenance, the
status of every input, each train group's ``selection.json`` among them, and
Table I's RL selection) and ``index.html``. Each file goes through
:mod:`pipeline.core.files`, so a killed stage leaves old or new files, never a
half-written one. :func:`table1_metrics` flattens Table I for the stage's
MLflow run.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.core.config import to_dict
from pipeline.core.files import atomic_write_bytes, atomic_write_json, atomic_write_text, replace_dir
from pipeline.report.config import Provenance, SweepConfig
from pipeline.report.figures import make_figures, per_goal_rows, profile_rows, rmse_step_rows
from pipeline.report.headline import HEADLINE_FILE, headline
from pipeline.report.html import render_html
from pipeline.report.inputs import LossHistory, Missing, ReportData, baseline_name, missing_text
from pipeline.report.stats import CI_LEVEL
from pipeline.report.table1 import METHODS, render_table1_md, table1
from pipeline.report.tables import SweepAxis, sweep_points, sweep_shape_rows, sweep_summary_rows, tracking_summary


def _csv_bytes(rows: Sequence[Mapping[str, Any]], header: Sequence[str]) -> bytes:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(header), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue().encode()


def _curve_rows(history: LossHistory) -> tuple[list[str], list[dict[str, Any]]]:
    names = sorted(history)
    by_step: dict[float, dict[str, Any]] = {}
    for name in names:
        for s, v in zip(*history[name], strict=True):
            by_step.setdefault(float(s), {"step": int(s)})[name] = float(v)
    return ["step", *names], [by_step[s] for s in sorted(by_step)]


def plot_files(data: ReportData) -> dict[str, bytes]:
    """CSV files for ``dvc plots``, by path relative to ``plots/``."""
    cfg = data.cfg
    files: dict[str, bytes] = {}
    sweeps: tuple[tuple[str, SweepConfig, SweepAxis], ...] = (
        ("aug_sweep", cfg.aug_sweep, "ratio"),
        ("alpha_sweep", cfg.alpha_sweep, "alpha"),
    )
    for name, sweep, axis in sweeps:
        points = sweep_points(data, sweep, axis)
        base = data.evaluation(baseline_name(sweep.material))
        header = [axis, "rmse_mean", "rmse_std", "rmse_min", "rmse_max", "n_shapes", "n_runs", "baseline_rmse_mean"]
        files[f"{name}.csv"] = _csv_bytes(sweep_summary_rows(points, axis, base), header)
        files[f"{name}_shapes.csv"] = _csv_bytes(sweep_shape_rows(points, axis), [axis, "rmse"])
    combined: list[dict[str, Any]] = []
    all_names: set[str] = set()
    for run, history in data.curves.items():
        if isinstance(history, Missing):
            continue
        header, rows = _curve_rows(history)
        files[f"training/{run}.csv"] = _csv_bytes(rows, header)
        all_names.update(header[1:])
        combined.extend({"run": run, **r} for r in rows)
    files["training_curves.csv"] = _csv_bytes(combined, ["run", "step", *sorted(all_names)])
    for material in cfg.rl_groups:
        goals = per_goal_rows(data, material)
        files[f"per_goal/{material}.csv"] = _csv_bytes(goals, list(goals[0]) if goals else ["goal"])
        # One file per method as well: DVC's bar template draws one panel per file, side by side.
        for method, key in (("rl", "rl_rmse_mean"), ("baseline", "baseline_rmse")):
            rows = [{"goal": g["goal"], "rmse": g[key]} for g in goals if g[key] is not None]
            files[f"per_goal/{material}/{method}.csv"] = _csv_bytes(rows, ["goal", "rmse"])
        profile = profile_rows(data, material)
        files[f"profile/{material}.csv"] = _csv_bytes(profile, list(profile[0]) if profile else ["tau"])
        steps = rmse_step_rows(data, material)
        files[f"rmse_vs_steps/{material}.csv"] = _csv_bytes(steps, list(steps[0]) if steps else ["run", "step"])
    return files


BOOTSTRAP = (
    "two-way percentile bootstrap of the mean over seeds x goals: each replicate resamples the seeds and, "
    "independently, the goals with replacement (a goal scored several times within a seed is averaged first); "
    "RL - baseline pairs goals by test episode id, resampling the goals once for both and each method's seeds apart"
)


def manifest(data: ReportData, prov: Provenance, table: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Resolved config, provenance, the status of every input and how Table I was computed."""
    inputs: dict[str, Any] = {}
    groups: list[tuple[str, Mapping[str, Any]]] = [
        ("evaluations", data.evaluations),
        ("training", data.train),
        ("curves", data.curves),
        ("tracking", data.tracking),
        ("selections", data.selections),
    ]
    for kind, items in groups:
        inputs[kind] = {name: (f"{missing_text(v)} ({v.path})" if isinstance(v, Missing) else "ok") for name, v in items.items()}
    table = table if table is not None else table1(data)
    return {
        "report": to_dict(data.cfg),
        "experiments": {k: to_dict(v) for k, v in data.params.experiments.items()},
        "materials": list(data.params.materials),
        "git_commit": prov.git_commit,
        "git_dirty": prov.git_dirty,
        "inputs": inputs,
        "n_missing": len(data.missing()),
        "table1": {
            "bootstrap": {
                "scheme": BOOTSTRAP,
                "level": CI_LEVEL,
                "n_resamples": data.cfg.n_bootstrap,
                "seed": data.cfg.bootstrap_seed,
            },
            "rl_selection": {m: e["rl_selection"] for m, e in table.items()},
        },
    }


def write_report(data: ReportData, out_dir: Path, prov: Provenance, table: Mapping[str, Any] | None = None) -> list[Path]:
    """Write every report output into ``out_dir``; returns their paths (plots/ as one folder).

    ``table``: :func:`table1` of ``data`` where the caller has it already (its bootstraps are most of
    a report's time); computed here otherwise."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = table if table is not None else table1(data)
    figures = make_figures(data)
    written: list[Path] = []

    def put(name: str, write: Callable[[Path, Any], None], content: Any) -> None:
        write(out_dir / name, content)
        written.append(out_dir / name)

    put("table1.md", atomic_write_text, render_table1_md(table, data.cfg.mode))
    put("table1.json", atomic_write_json, table)
    put("tracking.json", atomic_write_json, tracking_summary(data))
    put(HEADLINE_FILE, atomic_write_json, headline(table, tracking_summary(data)))
    for name, png in figures.png.items():
        put(name, atomic_write_bytes, png)
    put("plots", replace_dir, plot_files(data))
    put("report_manifest.json", atomic_write_json, manifest(data, prov, table))
    # Last: an index.html on disk means every file it describes is written.
    put("index.html", atomic_write_text, render_html(data, table, figures, prov))
    return written


def table1_metrics(table: Mapping[str, Any]) -> dict[str, float]:
    """Table I as flat MLflow metrics (``table1/soft/rl_paper_mean``, ``..._ci_lo``...), usable values only.

    ``table1/<material>/<method>_mean`` repeats the paper protocol's mean."""
    out = {}
    for material, e in table.items():
        prefix = f"table1/{material}"
        for method in METHODS:
            for protocol, cell in e[method].items():
                if cell.get("mean") is None:
                    continue
                out[f"{prefix}/{method}_{protocol}_mean"] = float(cell["mean"])
                out[f"{prefix}/{method}_{protocol}_ci_lo"], out[f"{prefix}/{method}_{protocol}_ci_hi"] = map(float, cell["ci95"])
                if protocol == "paper":
                    out[f"{prefix}/{method}_mean"] = float(cell["mean"])
        for protocol, diff in e["rl_minus_baseline"].items():
            if diff.get("mean") is not None:
                out[f"{prefix}/rl_minus_baseline_{protocol}_mean"] = float(diff["mean"])
                out[f"{prefix}/rl_minus_baseline_{protocol}_ci_hi"] = float(diff["ci95"][1])
        if e["rl_selection"]["alpha"] is not None:
            out[f"{prefix}/rl_alpha"] = float(e["rl_selection"]["alpha"])
    return out
