"""The report's self-contained HTML page (``index.html``): every table and figure, the params and the commit.

:func:`render_html` lays out, in order: the provenance line (git commit,
time, evaluation mode, MLflow run), the list of missing inputs, Table I,
Fig. 5, Fig. 6, the tracking error and its table, the training curves, RMSE
against gradient steps, the per-goal bars, the performance profile, the
per-run metrics table (scrolling sideways in its own box, not the page) and
the resolved params. Images are inline (base64),
so the page opens without its folder. Cells whose text starts with
"missing" are marked (``td.missing``).
"""

from __future__ import annotations

import base64
import html
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import yaml

from pipeline.core.config import to_dict
from pipeline.report.config import Provenance
from pipeline.report.figures import FIGURE_FILES, Figures
from pipeline.report.inputs import TRACKING_KEYS, Missing, ReportData
from pipeline.report.table1 import TABLE1_HEADER, reachability_text, selection_text, table1_rows
from pipeline.report.tables import fmt, mean_std, run_rows, value_range
from pipeline.train.runs import SELECT


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]], cls: str = "") -> str:
    def cell(v: Any) -> str:
        text = html.escape(str(v))
        return f'<td class="missing">{text}</td>' if str(v).startswith("missing") else f"<td>{text}</td>"

    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "\n".join("<tr>" + "".join(cell(v) for v in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>\n{body}\n</tbody></table>'


def _alpha_text(row: Mapping[str, Any]) -> str:
    """A run's α: its own, a ``select`` run's chosen one marked so, or ``select`` while unknown."""
    if row["alpha"] is None:
        return SELECT if row["alpha_selected"] else ""
    return f"{row['alpha']:g}" + (" (selected)" if row["alpha_selected"] else "")


def _run_table_rows(rows: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    out = []
    for r in rows:
        evaluated = r["rmse"] is not None or str(r.get("evaluation", "")).startswith("ok")
        if "training" not in r:  # a baseline: nothing trained
            train_cells = [""] * 5
        elif r["training"] != "ok":
            train_cells = [r["training"], *(["missing"] * 3), ""]
        else:
            losses = r["losses"] or {}
            train_cells = [
                "ok",
                *(fmt(losses.get(k), 4) for k in ("critic_loss", "actor_loss", "bc_loss")),
                "" if r["total_steps"] is None else str(r["total_steps"]),
            ]
        out.append(
            [
                r["run"],
                r["study"],
                r["material"],
                "" if r["ratio"] is None else f"{r['ratio']:g}x",
                _alpha_text(r),
                "" if r["seed"] is None else str(r["seed"]),
                r["evaluation"],
                *(
                    ["—"] * 4  # a from_source-only reference: no paper or random numbers
                    if evaluated and r["rmse"] is None
                    else [
                        mean_std(r["rmse"], 4) if evaluated else "missing",
                        value_range(r["rmse"], 4) if evaluated else "missing",
                        mean_std(r["random"], 4) if evaluated else "missing",
                        ("n/a" if r["inversion_success"] is None else f"{r['inversion_success']:.2f}")
                        if evaluated
                        else "missing",
                    ]
                ),
                *train_cells,
            ]
        )
    return out


RUN_TABLE_HEADER = (
    "run",
    "study",
    "material",
    "ratio",
    "α",
    "seed",
    "evaluation",
    "RMSE mean ± σ (m)",
    "[min, max] (m)",
    "random mean ± σ (m)",
    "inversion success",
    "training",
    "critic loss",
    "actor loss",
    "bc loss",
    "steps",
)

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;max-width:1400px;padding:0 1em;color:#222}
h1{font-size:1.6em}h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:1em 0;font-size:.9em}th,td{border:1px solid #ccc;padding:.3em .6em;text-align:left}
th{background:#f3f3f3}td.missing{color:#b00020;font-style:italic}
.scroll{overflow-x:auto;max-width:100%}.scroll table{margin:0}
table.runs td{white-space:nowrap}table.runs td:nth-child(7),table.runs td:nth-child(12){white-space:normal;max-width:22em}
img{max-width:100%;border:1px solid #eee;margin:.5em 0}
pre{background:#f7f7f7;padding:1em;overflow:auto;font-size:.8em;max-height:40em}
.prov{background:#f7f7f7;padding:.6em 1em;border-left:4px solid #888}
.warn{background:#fff4e5;border-left:4px solid #e69500;padding:.6em 1em}
code{background:#f3f3f3;padding:0 .2em}
"""


def _table1_blocks(table: Mapping[str, Any]) -> list[str]:
    out = []
    for material, e in table.items():
        sel = e["rl_selection"]
        out += [
            f"<h3>{html.escape(material)}</h3>",
            f"<p>RL runs: <code>{html.escape(', '.join(sel['runs']) or 'none')}</code> "
            f"({html.escape(selection_text(sel))}); {html.escape(reachability_text(e))}</p>",
            _table(TABLE1_HEADER, table1_rows(e)),
        ]
    return out


def render_html(data: ReportData, table: Mapping[str, Any], figures: Figures, prov: Provenance) -> str:
    """The self-contained report page (images inline as base64)."""
    cfg = data.cfg
    missing = data.missing()
    esc = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>Offline GCRL shape control of DLOs: results report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>Offline goal-conditioned RL for DLO shape control: results</h1>",
        '<div class="prov">',
        f"<div>git commit: <code>{esc(prov.commit_text())}</code></div>",
        f"<div>evaluation mode: <code>{esc(cfg.mode)}</code> · params: <code>{esc(prov.params_file)}</code>"
        f" · MLflow: experiment <code>{esc(cfg.experiment)}</code>, run <code>report-{esc(cfg.mode)}</code> (its time and id)"
        "</div></div>",
    ]
    if missing:
        items = "".join(f"<li>{esc(what)}: <code>{esc(str(m.path))}</code>: {esc(m.reason)}</li>" for what, m in missing)
        parts.append(
            f'<div class="warn"><b>{len(missing)} input(s) missing or unusable</b> (shown as "missing" below):<ul>{items}</ul></div>'
        )
    parts += [
        "<h2>Table I: RL vs baseline, with the reference policies</h2>",
        "<p>RMSE (m) per protocol: mean [95% bootstrap CI over seeds × goals] (seeds × goals, share of the "
        "do-nothing error removed). RL − baseline: the mean paired difference per goal and its 95% CI "
        "(below 0: RL is better). Every policy faces the same goals and sequences.</p>",
        *_table1_blocks(table),
        "<h2>Fig. 5: augmentation and BC regularisation</h2>",
        "<p>Boxes over the per-shape RMSEs of the paper sequence (seeds of a setting pooled); black dots: means.</p>",
        _img(figures.png["fig5_aug_sweep.png"], FIGURE_FILES["fig5_aug_sweep.png"]),
        _img(figures.png["fig5_alpha_sweep.png"], FIGURE_FILES["fig5_alpha_sweep.png"]),
        "<h2>Fig. 6: final shapes</h2>",
        _img(figures.png["fig6_final_shapes.png"], FIGURE_FILES["fig6_final_shapes.png"]),
        "<h2>Tracking error</h2>",
        _img(figures.png["tracking_error.png"], FIGURE_FILES["tracking_error.png"]),
        _table(
            ("material", "mean (mm)", "p95 (mm)", "max (mm)"),
            (
                [m, "missing", "missing", "missing", "missing"]
                if isinstance(v, Missing)
                else [m, *(fmt(v.get(k), 2) for k in TRACKING_KEYS)]
                for m, v in data.tracking.items()
            ),
        ),
        "<h2>Training curves</h2>",
        _img(figures.png["training_curves.png"], FIGURE_FILES["training_curves.png"]),
        "<h2>RMSE against gradient steps</h2>",
        "<p>Each run's test RMSE (paper protocol: mean, range over goals) at the gradient step its training ended, "
        "against the baseline's and do-nothing's levels; below, its BC loss per epoch. The train stage evaluates "
        "no intermediate checkpoint, so each run has one RMSE point.</p>",
        _img(figures.png["rmse_vs_steps.png"], FIGURE_FILES["rmse_vs_steps.png"]),
        "<h2>Per-goal RMSE</h2>",
        "<p>Every test goal of the paper protocol, with its shape class: Table I's RL runs (mean over seeds, "
        "whiskers their range) against the baseline.</p>",
        _img(figures.png["per_goal.png"], FIGURE_FILES["per_goal.png"]),
        "<h2>Performance profile</h2>",
        "<p>Share of (seed, goal) RMSEs of the paper protocol at or below τ, per method: a curve further up and "
        "left is better at every threshold.</p>",
        _img(figures.png["performance_profile.png"], FIGURE_FILES["performance_profile.png"]),
        "<h2>Per-run metrics</h2>",
        '<div class="scroll">',
        _table(RUN_TABLE_HEADER, _run_table_rows(run_rows(data)), "runs"),
        "</div>",
        "<h2>Parameters</h2>",
        "<p>Resolved <code>report</code> config:</p>",
        f"<pre>{esc(yaml.safe_dump(to_dict(cfg), sort_keys=False))}</pre>",
        f"<p>The params file (<code>{esc(prov.params_file)}</code>) as parsed:</p>",
        f'<pre id="params">{esc(yaml.safe_dump(data.params.raw, sort_keys=False))}</pre>',
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"
