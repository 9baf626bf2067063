"""The report's matplotlib figures, as PNG bytes (paper Fig. 5, Fig. 6; tracking error, training curves).

:func:`make_figures` draws every figure of :data:`FIGURE_FILES` from a
:class:`~pipeline.report.inputs.ReportData`:

* ``fig5_aug_sweep.png`` / ``fig5_alpha_sweep.png`` (:func:`plot_sweep`,
  Fig. 5): boxes over the per-shape RMSEs of the paper protocol, seeds of a
  setting pooled, means as black dots; first the baseline and the two
  reference policies (do nothing, end-pose replay), which bound the numbers;
* ``fig6_final_shapes.png`` (:func:`plot_final_shapes`, Fig. 6): goal, RL
  (the first seed of Table I's RL runs) and baseline final shapes of every
  paper-protocol goal, both materials;
* ``tracking_error.png`` (:func:`plot_tracking`) and ``training_curves.png``
  (:func:`plot_training_curves`);
* ``rmse_vs_steps.png`` (:func:`plot_rmse_vs_steps`): each run's test RMSE
  (paper protocol) at the gradient step it finished training, against the
  baseline's and do-nothing's levels, over the run's BC loss per epoch. The
  train stage evaluates no intermediate checkpoint (and deletes them), so a
  run has one RMSE point, at its last step; the loss curve shows how training
  got there;
* ``per_goal.png`` (:func:`plot_per_goal`): per test goal of the paper
  protocol (its shape class under it), RL (mean over Table I's seeds, range
  as whiskers) vs the baseline;
* ``performance_profile.png`` (:func:`plot_profile`): the share of
  (seed, goal) pairs of the paper protocol with RMSE ≤ τ, over a τ grid, per
  method, with 95% bootstrap bands: the performance profile of Agarwal et
  al. 2021, by rliable (:func:`pipeline.report.rliable_view.performance_profile`,
  the same numbers as Table I's ``rliable.paper.profile``).

:func:`per_goal_rows`, :func:`profile_rows` and :func:`rmse_step_rows` are
the numbers these three draw, which ``plots/`` also writes for ``dvc plots``.

A missing input is drawn as a "missing" label or placeholder panel, never
an error. PNGs carry no software or date metadata, so equal inputs give
equal bytes.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.evaluation.config import PAPER
from pipeline.report.inputs import REFERENCES, Evaluation, Missing, ReportData, baseline_name, reference_name
from pipeline.report.rliable_view import performance_profile
from pipeline.report.stats import GoalMatrix
from pipeline.report.table1 import METHOD_LABELS, METHODS, method_matrices, method_runs
from pipeline.report.tables import SweepPoint, axis_label, sweep_points

REFERENCE_LABELS = {"baseline": "Baseline", "do_nothing": "Do nothing", "end_pose_replay": "End-pose replay"}


def _figure(width_in: float, height_in: float) -> Any:
    # The object API, not pyplot: no global backend or figure state.
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    return buf.getvalue()


def _placeholder(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.35", wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def plot_sweep(
    points: Sequence[SweepPoint], references: Sequence[tuple[str, Evaluation | Missing]], axis: str, title: str
) -> bytes:
    """Fig. 5 panel: the baseline and reference policies, then one box per setting over the
    per-shape RMSEs; means as black dots."""
    fig = _figure(1.1 * (len(points) + len(references)) + 1.8, 4.0)
    ax = fig.add_subplot()
    columns: list[tuple[str, tuple[float, ...]]] = [
        (label + ("\n(missing)" if isinstance(ev, Missing) else ""), () if isinstance(ev, Missing) else ev.rmse_per_shape)
        for label, ev in references
    ]
    columns += [(axis_label(axis, p.value) + p.label_suffix, p.rmse) for p in points]
    have = [(i + 1, np.asarray(v)) for i, (_, v) in enumerate(columns) if v]
    if have:
        ax.boxplot([v for _, v in have], positions=[i for i, _ in have], widths=0.6, showfliers=True)
        ax.plot([i for i, _ in have], [v.mean() for _, v in have], "ko", label="mean")
        ax.legend(loc="upper right", frameon=False)
        top = max(float(v.max()) for _, v in have)
        for i, (_, v) in enumerate(columns):
            if not v:
                ax.text(i + 1, top / 2, "missing", ha="center", va="center", rotation=90, color="tab:red")
        ax.set_ylim(bottom=0)
    else:
        _placeholder(ax, "no usable evaluations for this sweep")
    ax.set_xticks(range(1, len(columns) + 1), [c[0] for c in columns])
    ax.set_xlim(0.4, len(columns) + 0.6)
    ax.set_ylabel("RMSE (m)")
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def _draw_shape(ax: Any, shape: np.ndarray, **style: Any) -> None:
    # Top-down view from behind the robot: y across (left arm, +y, on the left), x up.
    ax.plot(shape[:, 1], shape[:, 0], **style)


def _first_rl_evaluation(data: ReportData, material: str) -> Evaluation | Missing:
    """The evaluation of the first of Table I's RL runs (its group's selection.json), or why there is none."""
    choice = data.rl_choice(material)
    if isinstance(choice, Missing):
        return choice
    if not choice.runs:
        return Missing(Path(data.cfg.rl_groups[material]), f"no RL runs selected ({choice.source})")
    return data.evaluation(choice.runs[0])


def plot_final_shapes(data: ReportData, max_cols: int = 4) -> bytes:
    """Fig. 6: for each material a block of panels, one per paper-sequence goal: goal vs RL vs baseline final shapes.

    Every panel has the same limits and a 1:1 aspect, so bows compare across
    goals and materials as they are on the table.
    """
    materials = list(data.cfg.rl_groups)
    evals = {m: (_first_rl_evaluation(data, m), data.evaluation(baseline_name(m))) for m in materials}
    usable = [e for pair in evals.values() for e in pair if isinstance(e, Evaluation)]
    n_goals = max([len(e.final_shapes) for e in usable] or [1])
    n_cols = min(max_cols, n_goals)
    rows_per = math.ceil(n_goals / n_cols)
    points = [s for e in usable for f in e.final_shapes for s in (f.goal, f.reached)]
    if points:
        allp = np.concatenate(points)
        (x_lo, y_lo), (x_hi, y_hi) = allp.min(axis=0), allp.max(axis=0)
    else:
        x_lo, x_hi, y_lo, y_hi = 0.3, 0.6, -0.3, 0.3
    pad = 0.02
    x_lim, y_lim = (x_lo - pad, x_hi + pad), (y_hi + pad, y_lo - pad)  # y decreasing: left arm (+y) on the left
    panel_w = 3.3
    panel_h = max(0.9, panel_w * (x_lim[1] - x_lim[0]) / (y_lim[0] - y_lim[1])) + 0.75
    fig = _figure(panel_w * n_cols + 0.8, panel_h * rows_per * len(materials) + 1.0)
    axes = fig.subplots(rows_per * len(materials), n_cols, squeeze=False)
    for r, material in enumerate(materials):
        rl, base = evals[material]
        shapes = {
            "RL": rl.final_shapes if isinstance(rl, Evaluation) else (),
            "baseline": base.final_shapes if isinstance(base, Evaluation) else (),
        }
        for j in range(rows_per * n_cols):
            ax = axes[r * rows_per + j // n_cols, j % n_cols]
            if j >= n_goals:
                ax.set_axis_off()
                continue
            got = {k: v[j] for k, v in shapes.items() if j < len(v)}
            if not got:
                why = ", ".join(
                    f"{k} {'has no final shapes' if isinstance(e, Evaluation) else 'missing'}"
                    for k, e in (("RL", rl), ("baseline", base))
                )
                _placeholder(ax, f"{material} shape {j + 1}: missing\n({why})")
                continue
            ref = next(iter(got.values()))
            _draw_shape(ax, ref.goal, color="black", ls="--", marker="o", ms=2.5, lw=1.2, label="goal")
            if "RL" in got:
                _draw_shape(ax, got["RL"].reached, color="tab:blue", marker=".", ms=3, lw=1.5, label="RL policy")
            if "baseline" in got:
                _draw_shape(ax, got["baseline"].reached, color="tab:orange", marker=".", ms=3, lw=1.5, label="baseline")
            errs = []
            for key, ev in (("RL", rl), ("BL", base)):
                ok = isinstance(ev, Evaluation) and j < len(ev.rmse_per_shape)
                errs.append(f"{key} {ev.rmse_per_shape[j]:.3f} m" if ok else f"{key} missing")  # type: ignore[union-attr]
            ax.set_title(f"({chr(97 + r)}) {material}, shape {j + 1} ({ref.curvature}): {', '.join(errs)}", fontsize=8)
            ax.set_xlim(*y_lim)
            ax.set_ylim(*x_lim)
            ax.set_aspect("equal", adjustable="box")
            ax.tick_params(labelsize=6)
            ax.grid(alpha=0.3)
            if j % n_cols == 0:
                ax.set_ylabel("x (m)", fontsize=7)
            if j // n_cols == rows_per - 1:
                ax.set_xlabel("y (m)", fontsize=7)
    handles, labels = [], []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), frameon=False)
    fig.suptitle(f"Final vs goal shapes of the paper test sequence ({data.cfg.mode} evaluation; top view, robot at the bottom)")
    return _png(fig)


def plot_tracking(data: ReportData) -> bytes:
    """Tracking error per material: mean, p95 and max (mm) as grouped bars; frames/s under the name."""
    from matplotlib.patches import Patch

    fig = _figure(6.0, 3.8)
    ax = fig.add_subplot()
    materials = list(data.tracking)
    width = 0.25
    keys = (("mean_mm", "mean"), ("p95_mm", "p95"), ("max_mm", "max"))
    labels = []
    for i, material in enumerate(materials):
        m = data.tracking[material]
        if isinstance(m, Missing):
            ax.text(i, 0.5, "missing", ha="center", va="center", transform=ax.get_xaxis_transform(), color="tab:red")
            labels.append(material)
            continue
        for j, (key, _) in enumerate(keys):
            x = i + (j - 1) * width
            if m.get(key) is not None:
                bars = ax.bar(x, m[key], width, color=f"C{j}")
                ax.bar_label(bars, fmt="%.1f", fontsize=7)
            else:
                ax.text(x, 0.03, "n/a", ha="center", transform=ax.get_xaxis_transform(), fontsize=7)
        labels.append(material)
    ax.set_xticks(range(len(materials)), labels)
    ax.set_xlim(-0.6, len(materials) - 0.4)
    ax.set_ylabel("tracking error (mm)")
    ax.set_title("DLO tracking error vs ground truth (per point)")
    ax.legend([Patch(color=f"C{j}") for j in range(len(keys))], [k[1] for k in keys], frameon=False, loc="upper right")
    ax.set_ylim(bottom=0, top=ax.get_ylim()[1] * 1.15)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def plot_training_curves(data: ReportData) -> bytes:
    """One panel per loss, one line per run (losses per epoch against the gradient step)."""
    curves = {k: v for k, v in data.curves.items() if not isinstance(v, Missing)}
    names = sorted({name for h in curves.values() for name in h}, key=lambda n: (n != "critic_loss", n != "actor_loss", n))
    missing = [k for k, v in data.curves.items() if isinstance(v, Missing)]
    fig = _figure(4.2 * max(len(names), 1) + 0.5, 3.8)
    if not names:
        _placeholder(fig.add_subplot(), "no training curves")
    else:
        axes = fig.subplots(1, len(names), squeeze=False)[0]
        for ax, name in zip(axes, names, strict=True):
            for i, (run, history) in enumerate(curves.items()):
                if name in history:
                    steps, values = history[name]
                    ax.plot(steps, values, color=f"C{i % 10}", marker="." if len(steps) < 30 else None, label=run)
            ax.set_title(name)
            ax.set_xlabel("gradient step")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, frameon=False)
    if missing:
        fig.suptitle(f"missing curves: {', '.join(missing)}", fontsize=8, color="tab:red")
    return _png(fig)


GOAL_PROTOCOL = PAPER  # the per-goal bars and the profile: Table I's headline protocol, goals in sequence order


def _method_matrix(data: ReportData, material: str, method: str) -> GoalMatrix | None:
    """Seeds x goals RMSEs of one Table I method on :data:`GOAL_PROTOCOL` (None when none is usable)."""
    names = method_runs(data, material, data.rl_choice(material))[method]
    return method_matrices(data, names, by_goal=True)[0][GOAL_PROTOCOL]


def _goal_order(data: ReportData, material: str) -> list[tuple[int, str]]:
    """(episode, shape class) of each goal, in the protocol's sequence order (the first usable evaluation's)."""
    for method in METHODS:
        for name in method_runs(data, material, data.rl_choice(material))[method]:
            ev = data.evaluation(name)
            if isinstance(ev, Evaluation) and GOAL_PROTOCOL in ev.protocols:
                goals = sorted(ev.protocols[GOAL_PROTOCOL], key=lambda g: g.position)
                order: dict[int, str] = {}
                for g in goals:
                    order.setdefault(g.episode, g.cls)
                return list(order.items())
    return []


def per_goal_rows(data: ReportData, material: str) -> list[dict[str, Any]]:
    """One row per goal: RL's mean, min and max over its seeds and the baseline's RMSE (None where not scored)."""
    rl, base = _method_matrix(data, material, "rl"), _method_matrix(data, material, "baseline")
    rows = []
    for j, (episode, cls) in enumerate(_goal_order(data, material)):
        col = rl.column(episode) if rl is not None and episode in rl.goals else None
        rows.append(
            {
                "material": material,
                "goal": f"{j + 1} {cls} (ep {episode})",
                "episode": episode,
                "class": cls,
                "rl_rmse_mean": None if col is None else float(col.mean()),
                "rl_rmse_min": None if col is None else float(col.min()),
                "rl_rmse_max": None if col is None else float(col.max()),
                "rl_n_seeds": 0 if col is None else len(col),
                "baseline_rmse": float(base.column(episode)[0]) if base is not None and episode in base.goals else None,
            }
        )
    return rows


def _profile(data: ReportData, material: str) -> tuple[dict[str, list[float]], dict[str, dict[str, list[float | None]]]]:
    """rliable's performance profile of every method on :data:`GOAL_PROTOCOL` and its 95% bands (``report`` reps, seed)."""
    matrices = {m: _method_matrix(data, material, m) for m in METHODS}
    return performance_profile(matrices, data.cfg.n_bootstrap, data.cfg.bootstrap_seed)


def profile_rows(data: ReportData, material: str) -> list[dict[str, Any]]:
    """The performance profile of each method: ``{tau, <method>: share of (seed, goal) RMSEs <= tau}`` per τ (rliable)."""
    profile, _ = _profile(data, material)
    methods = [m for m in profile if m != "tau"]
    if not methods:
        return []
    return [{"tau": t, **{m: profile[m][i] for m in methods}} for i, t in enumerate(profile["tau"])]


def rmse_step_rows(data: ReportData, material: str) -> list[dict[str, Any]]:
    """Each trained run of ``material``: its last gradient step and its test RMSE there (paper protocol)."""
    base, nothing = (data.evaluation(n) for n in (baseline_name(material), reference_name("do_nothing", material)))
    levels = {
        "baseline_rmse_mean": base.stats()["mean"] if isinstance(base, Evaluation) else None,
        "do_nothing_rmse_mean": nothing.stats()["mean"] if isinstance(nothing, Evaluation) else None,
    }
    rows = []
    for spec in data.params.experiments.values():
        metrics, ev = data.train.get(spec.run), data.evaluation(spec.run)
        if spec.material != material or isinstance(ev, Missing):
            continue
        step = metrics.get("total_steps") if isinstance(metrics, dict) else None
        curve = data.curves.get(spec.run)
        if not isinstance(step, int) and isinstance(curve, dict) and curve:
            step = int(next(iter(curve.values()))[0][-1])
        if isinstance(step, int):
            st = ev.stats()
            rows.append(
                {"run": spec.run, "step": step, "rmse_mean": st["mean"], "rmse_min": st["min"], "rmse_max": st["max"], **levels}
            )
    return rows


def _levels(ax: Any, rows: Sequence[Mapping[str, Any]]) -> None:
    for key, label, style in (("baseline_rmse_mean", "baseline", "--"), ("do_nothing_rmse_mean", "do nothing", ":")):
        level = rows[0][key] if rows else None
        if level is not None:
            ax.axhline(level, color="0.3", ls=style, lw=1.2, label=f"{label} {level:.3f} m")


def plot_rmse_vs_steps(data: ReportData) -> bytes:
    """Per material: each run's test RMSE at its last gradient step vs the baseline's level; below, its BC loss."""
    materials = list(data.cfg.rl_groups)
    fig = _figure(5.2 * len(materials) + 0.5, 6.4)
    axes = fig.subplots(2, len(materials), squeeze=False, sharex="col", height_ratios=(3, 2))
    for c, material in enumerate(materials):
        top, bottom = axes[0, c], axes[1, c]
        rows = rmse_step_rows(data, material)
        if not rows:
            _placeholder(top, f"{material}: no evaluated run with a known step count")
        for i, r in enumerate(rows):
            err = [[r["rmse_mean"] - r["rmse_min"]], [r["rmse_max"] - r["rmse_mean"]]]
            top.errorbar([r["step"]], [r["rmse_mean"]], yerr=err, fmt="o", color=f"C{i % 10}", capsize=3, label=r["run"])
            curve = data.curves.get(r["run"])
            if isinstance(curve, dict) and curve:
                name = "bc_loss" if "bc_loss" in curve else sorted(curve)[0]
                steps, values = curve[name]
                bottom.plot(steps, values, color=f"C{i % 10}", lw=1.2)
                bottom.set_ylabel(f"{name} (per epoch)")
        _levels(top, rows)
        top.set_ylim(bottom=0)
        top.set_ylabel("test RMSE, paper protocol (m)")
        top.set_title(f"{material}: RMSE at the end of training (mean, range over goals)", fontsize=9)
        top.grid(alpha=0.3)
        if rows:
            top.legend(fontsize=6, frameon=False, loc="best")
        bottom.set_xlabel("gradient step")
        bottom.grid(alpha=0.3)
    fig.suptitle("RMSE against gradient steps (checkpoints are not evaluated: one RMSE per run, at its last step)", fontsize=9)
    return _png(fig)


def plot_per_goal(data: ReportData) -> bytes:
    """Per material: bars per goal of the paper protocol, RL (seed mean, seed range) vs the baseline."""
    materials = list(data.cfg.rl_groups)
    per = {m: per_goal_rows(data, m) for m in materials}
    n_max = max([len(r) for r in per.values()] or [1])
    fig = _figure(max(6.0, 0.75 * n_max + 1.5), 3.4 * len(materials))
    axes = fig.subplots(len(materials), 1, squeeze=False)[:, 0]
    width = 0.38
    for ax, material in zip(axes, materials, strict=True):
        rows = per[material]
        if not rows:
            _placeholder(ax, f"{material}: no usable {GOAL_PROTOCOL}-protocol evaluation")
            continue
        x = np.arange(len(rows))
        rl = np.array([np.nan if r["rl_rmse_mean"] is None else r["rl_rmse_mean"] for r in rows])
        lo = np.array([0.0 if r["rl_rmse_min"] is None else r["rl_rmse_mean"] - r["rl_rmse_min"] for r in rows])
        hi = np.array([0.0 if r["rl_rmse_max"] is None else r["rl_rmse_max"] - r["rl_rmse_mean"] for r in rows])
        base = np.array([np.nan if r["baseline_rmse"] is None else r["baseline_rmse"] for r in rows])
        n_seeds = max(r["rl_n_seeds"] for r in rows)
        ax.bar(x - width / 2, rl, width, yerr=[lo, hi], capsize=2, color="tab:blue", label=f"RL ({n_seeds} seeds: mean, range)")
        ax.bar(x + width / 2, base, width, color="tab:orange", label="baseline")
        for j in np.flatnonzero(np.isnan(rl) | np.isnan(base)):
            ax.text(j, 0.5, "missing", rotation=90, ha="center", va="center", transform=ax.get_xaxis_transform(), color="tab:red")
        ax.set_xticks(x, [f"{j + 1}\n{r['class']}\nep {r['episode']}" for j, r in enumerate(rows)], fontsize=7)
        ax.set_ylabel("RMSE (m)")
        ax.set_title(f"{material}: per test goal, {GOAL_PROTOCOL} protocol (goal, shape class, test episode)", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7, frameon=False, loc="upper right")
    return _png(fig)


def plot_profile(data: ReportData) -> bytes:
    """Per material: the share of (seed, goal) RMSEs ≤ τ for each method with rliable's 95% bootstrap band
    (higher and further left is better)."""
    materials = list(data.cfg.rl_groups)
    fig = _figure(4.6 * len(materials) + 0.5, 3.8)
    axes = fig.subplots(1, len(materials), squeeze=False)[0]
    for ax, material in zip(axes, materials, strict=True):
        profile, bands = _profile(data, material)
        methods = [m for m in METHODS if m in profile]
        if not methods:
            _placeholder(ax, f"{material}: no usable {GOAL_PROTOCOL}-protocol evaluation")
            continue
        taus = profile["tau"]
        for i, method in enumerate(methods):
            ax.step(taus, profile[method], where="post", color=f"C{i}", label=METHOD_LABELS[method])
            lo, hi = (np.array([np.nan if v is None else v for v in bands[method][k]]) for k in ("lo", "hi"))
            ax.fill_between(taus, lo, hi, step="post", color=f"C{i}", alpha=0.18, lw=0)
        ax.set_xlabel("τ: RMSE threshold (m)")
        ax.set_ylabel("share of goals with RMSE ≤ τ")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{material}: performance profile ({GOAL_PROTOCOL} protocol, seeds × goals)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, frameon=False, loc="lower right")
    fig.suptitle("rliable performance profiles; shaded: 95% stratified bootstrap band over seeds", fontsize=9)
    return _png(fig)


@dataclass(frozen=True)
class Figures:
    """The report's PNGs, by output file name."""

    png: dict[str, bytes] = field(default_factory=dict)


FIGURE_FILES = {
    "fig5_aug_sweep.png": "Fig. 5 (left): augmentation sweep",
    "fig5_alpha_sweep.png": "Fig. 5 (right): alpha sweep",
    "fig6_final_shapes.png": "Fig. 6: final shapes",
    "tracking_error.png": "Tracking error",
    "training_curves.png": "Training curves",
    "rmse_vs_steps.png": "RMSE against gradient steps",
    "per_goal.png": "Per-goal RMSE, RL vs baseline",
    "performance_profile.png": "Performance profile",
}


def sweep_references(data: ReportData, material: str) -> list[tuple[str, Evaluation | Missing]]:
    """The baseline and reference-policy columns of a Fig. 5 panel (those with paper numbers: not the from_source-only ones)."""
    names = {"baseline": baseline_name(material), **{r: reference_name(r, material) for r in REFERENCES if r in REFERENCE_LABELS}}
    return [(REFERENCE_LABELS[k], data.evaluation(name)) for k, name in names.items()]


def make_figures(data: ReportData) -> Figures:
    cfg = data.cfg
    sweep_base = sweep_references(data, cfg.aug_sweep.material)
    alpha_base = sweep_references(data, cfg.alpha_sweep.material)
    aug = sweep_points(data, cfg.aug_sweep, "ratio")
    alpha = sweep_points(data, cfg.alpha_sweep, "alpha")
    return Figures(
        {
            "fig5_aug_sweep.png": plot_sweep(
                aug, sweep_base, "ratio", f"Augmentation ratio ({cfg.aug_sweep.material}, {cfg.mode})"
            ),
            "fig5_alpha_sweep.png": plot_sweep(
                alpha, alpha_base, "alpha", f"BC regularisation α ({cfg.alpha_sweep.material}, {cfg.mode})"
            ),
            "fig6_final_shapes.png": plot_final_shapes(data),
            "tracking_error.png": plot_tracking(data),
            "training_curves.png": plot_training_curves(data),
            "rmse_vs_steps.png": plot_rmse_vs_steps(data),
            "per_goal.png": plot_per_goal(data),
            "performance_profile.png": plot_profile(data),
        }
    )
