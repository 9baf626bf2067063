"""An evaluation's metrics, built from its scored logs (paper Table I, §IV-E).

Input: the :class:`~pipeline.evaluation.scoring.SequenceScore` of every log
of one evaluation (:func:`score_logs` reads and scores them). Output, the
metrics JSON (:func:`build_metrics`, written by :func:`write_outputs`,
atomically, after :func:`check_finite`), in metres:

* the ``paper`` protocol's headline numbers, as before the protocols had
  names: ``rmse_per_shape``, ``rmse_mean/std/min/max`` (population std, as
  Table I), ``inversion_success`` (share of convex/concave goals whose class
  was reached), ``inversion_success_required`` (the same over goals whose
  window started with the opposite class), ``paper_sequence`` (per goal) and
  ``final_shapes`` (goal vs reached, 18x2 each);
* ``random``: the same statistics over every goal of the random sequences,
  plus ``order_sensitivity`` (mean over sets and goals of the std of a goal's
  RMSE across the orders of its set) and ``order_sensitivity_sequence``
  (mean over sets of the std of the sequence mean across orders);
* ``protocols`` (:func:`protocol_metrics`): per protocol run (``paper``,
  ``inversion``, ``random``, ``single``), its ``goals``, one entry per scored
  goal (``episode``: the test episode the goal came from, ``class``,
  ``sequence``, ``position``, ``rmse_m``, ``reached_class``, and
  ``stands_for`` when an S-shape stands in for a class the pool lacks), and ``mean``,
  ``std``, ``min``, ``max``, ``n_goals`` (scored goals), ``n_episodes``
  (distinct goals), ``n_sequences``, ``inversion_success``;
* ``selection_rmse_m``: the mean over the protocols run of their ``mean``,
  what the baseline's tuning and the α selection minimise on the selection
  goals (:mod:`~pipeline.evaluation.tuning`, :mod:`pipeline.train.selection`);
* robot mode with a ground truth in the logs: ``ground_truth``, the same
  scored on the simulator's state, and the tracking error at the scored
  instants.

The end-pose replay's metrics also carry ``reachability`` (:func:`reachability`):
its RMSE per goal and whether it is within ``evaluate.reachable_tol_m``.
:func:`mlflow_metrics` flattens the scalars for MLflow under ``eval_<mode>/``.

Light enough for the report: MCAP and numpy, no MuJoCo, OpenCV or torch.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.files import atomic_write_json
from pipeline.core.shape import rmse
from pipeline.evaluation.config import INVERSION, PAPER, PROTOCOLS, RANDOM, SINGLE, EvaluateConfig, EvaluationError
from pipeline.evaluation.protocol import sequence_name
from pipeline.evaluation.scoring import GoalScore, RrdWriter, SequenceLog, SequenceScore, read_sequence_log, score_sequence
from pipeline.rawlog.contract import LogConfig


def rmse_stats(values: Iterable[float]) -> dict[str, float | None]:
    """mean / population std / min / max (Table I), ``None`` when empty."""
    arr = np.asarray(list(values), dtype=np.float64)
    if arr.size == 0:
        return {"rmse_mean": None, "rmse_std": None, "rmse_min": None, "rmse_max": None}
    return {
        "rmse_mean": float(arr.mean()),
        "rmse_std": float(arr.std()),
        "rmse_min": float(arr.min()),
        "rmse_max": float(arr.max()),
    }


def _share(flags: Iterable[bool | None]) -> float | None:
    vals = [bool(f) for f in flags if f is not None]
    return float(np.mean(vals)) if vals else None


def inversion_metrics(goals: Sequence[GoalScore], straight_tol_m: float) -> dict[str, float | None]:
    required = [g.sign_reached for g in goals if g.inversion_required(straight_tol_m)]
    return {
        "inversion_success": _share(g.sign_reached for g in goals),
        "inversion_success_required": _share(required),
        "n_inversions_required": float(len(required)),
    }


def order_sensitivity(scores: Sequence[SequenceScore]) -> dict[str, float | None]:
    """Std across the orders of one goal set, of each goal's RMSE and of the sequence mean."""
    by_set: dict[int, list[SequenceScore]] = {}
    for s in scores:
        if s.set_index is not None:
            by_set.setdefault(int(s.set_index), []).append(s)
    per_goal, per_seq = [], []
    for seqs in by_set.values():
        if len(seqs) < 2:
            continue
        by_goal: dict[int, list[float]] = {}
        for s in seqs:
            for g in s.goals:
                by_goal.setdefault(g.episode, []).append(g.rmse_m)
        per_goal.append(float(np.mean([np.std(v) for v in by_goal.values() if len(v) >= 2])))
        per_seq.append(float(np.std([s.rmse.mean() for s in seqs])))
    return {
        "order_sensitivity": float(np.mean(per_goal)) if per_goal else None,
        "order_sensitivity_sequence": float(np.mean(per_seq)) if per_seq else None,
    }


def _protocol_entry(seqs: Sequence[SequenceScore], straight_tol_m: float) -> dict[str, Any]:
    goals: list[dict[str, Any]] = [
        {
            "episode": g.episode,
            "class": g.curvature,
            "sequence": sequence_name(s.kind, s.index, s.rollout_seed),
            "rollout_seed": s.rollout_seed,
            "position": g.index,
            "rmse_m": g.rmse_m,
            "reached_class": g.reached_curvature,
            **({"stands_for": g.stands_for} if g.stands_for else {}),
        }
        for s in seqs
        for g in s.goals
    ]
    stats = rmse_stats(g["rmse_m"] for g in goals)
    inv = inversion_metrics([g for s in seqs for g in s.goals], straight_tol_m)
    return {
        "mean": stats["rmse_mean"],
        "std": stats["rmse_std"],
        "min": stats["rmse_min"],
        "max": stats["rmse_max"],
        "n_goals": len(goals),
        "n_episodes": len({g["episode"] for g in goals}),
        "n_sequences": len(seqs),
        "inversion_success": inv["inversion_success"],
        "goals": goals,
    }


def protocol_metrics(scores: Sequence[SequenceScore], straight_tol_m: float) -> dict[str, dict[str, Any]]:
    """The ``protocols`` section: every protocol that has logs, in :data:`PROTOCOLS` order."""
    out = {}
    for name in PROTOCOLS:
        seqs = sorted((s for s in scores if s.kind == name), key=lambda s: (s.rollout_seed, s.index))
        if seqs:
            out[name] = _protocol_entry(seqs, straight_tol_m)
    unknown = sorted({s.kind for s in scores} - set(PROTOCOLS))
    if unknown:
        raise EvaluationError(f"evaluation logs of unknown protocol(s) {unknown} (known: {', '.join(PROTOCOLS)})")
    return out


def selection_rmse(protocols: Mapping[str, Mapping[str, Any]]) -> float | None:
    """Mean over the protocols run of their mean RMSE: what tuning and α selection minimise on the selection goals."""
    means = [p["mean"] for p in protocols.values() if p.get("mean") is not None]
    return float(np.mean(means)) if means else None


def summarise(scores: Sequence[SequenceScore], straight_tol_m: float) -> dict[str, Any]:
    """Paper-protocol, random-sequence and per-protocol statistics of one shape source.

    The paper and random headline sections are rollout seed 0's (as Table I before rollout seeds);
    ``protocols`` has every rollout seed. An evaluation without a paper log (a reference that runs
    only ``from_source``) has no paper headline."""
    paper = [s for s in scores if s.kind == PAPER and s.rollout_seed == 0]
    if len(paper) > 1:
        raise EvaluationError(f"expected one paper-sequence log of rollout seed 0, got {len(paper)}")
    rand = sorted((s for s in scores if s.kind == RANDOM and s.rollout_seed == 0), key=lambda s: s.index)
    if not paper:
        protocols = protocol_metrics(scores, straight_tol_m)
        return {"protocols": protocols, "selection_rmse_m": selection_rmse(protocols)}
    p = paper[0]
    out: dict[str, Any] = {
        "rmse_per_shape": p.rmse.tolist(),
        **rmse_stats(p.rmse),
        **inversion_metrics(p.goals, straight_tol_m),
        "paper_sequence": [
            {
                "index": g.index,
                "episode": g.episode,
                "curvature": g.curvature,
                "rmse_m": g.rmse_m,
                "goal_bow_m": g.goal_bow_m,
                "reached_bow_m": g.reached_bow_m,
                "reached_curvature": g.reached_curvature,
                "sign_reached": g.sign_reached,
                "inversion_required": g.inversion_required(straight_tol_m),
            }
            for g in p.goals
        ],
        "final_shapes": [
            {
                "index": g.index,
                "episode": g.episode,
                "curvature": g.curvature,
                "goal": g.goal.tolist(),
                "reached": g.reached.tolist(),
            }
            for g in p.goals
        ],
    }
    all_goals = [g for s in rand for g in s.goals]
    out["random"] = {
        "n_sequences": len(rand),
        "n_sets": len({s.set_index for s in rand}),
        **rmse_stats(g.rmse_m for g in all_goals),
        "sequence_rmse_mean": [float(s.rmse.mean()) for s in rand],
        **inversion_metrics(all_goals, straight_tol_m),
        **order_sensitivity(rand),
    }
    out["protocols"] = protocol_metrics(scores, straight_tol_m)
    out["selection_rmse_m"] = selection_rmse(out["protocols"])
    return out


# Where a goal's reachability is read: from the straight start with the long hold first.
REACHABILITY_PROTOCOLS = (SINGLE, PAPER, INVERSION, RANDOM)


def reachability(protocols: Mapping[str, Mapping[str, Any]], tol_m: float) -> dict[str, Any]:
    """The end-pose replay's RMSE per goal (its reachability) and the goals it cannot reach within ``tol_m``.

    Read from the first of :data:`REACHABILITY_PROTOCOLS` that was run (a
    goal scored more than once gets its mean)."""
    name = next((n for n in REACHABILITY_PROTOCOLS if protocols.get(n, {}).get("goals")), None)
    by_goal: dict[int, list[float]] = {}
    classes: dict[int, str] = {}
    for g in protocols[name]["goals"] if name else []:
        by_goal.setdefault(int(g["episode"]), []).append(float(g["rmse_m"]))
        classes[int(g["episode"])] = str(g["class"])
    goals = [
        {"episode": k, "class": classes[k], "rmse_m": float(np.mean(v)), "reachable": bool(np.mean(v) <= tol_m)}
        for k, v in sorted(by_goal.items())
    ]
    return {
        "protocol": name,
        "tol_m": tol_m,
        "n_goals": len(goals),
        "n_reachable": sum(g["reachable"] for g in goals),
        "unreachable": [g["episode"] for g in goals if not g["reachable"]],
        "goals": goals,
    }


def build_metrics(
    logs: Sequence[SequenceLog], cfg: EvaluateConfig, mode: str, policy: str, material: str
) -> tuple[dict[str, Any], list[SequenceScore]]:
    """Metrics JSON content of one evaluation, computed from its logs."""
    scores = [score_sequence(log, cfg.straight_tol_m, s_shape_ratio=cfg.s_shape_ratio, sag_m=cfg.straight_sag_m) for log in logs]
    sources = {s.source for s in scores}
    if len(sources) != 1:
        raise EvaluationError(f"evaluation logs mix shape sources {sorted(sources)}")
    metrics: dict[str, Any] = {
        "material": material,
        "policy": policy,
        "mode": mode,
        "shape_source": scores[0].source,
        **summarise(scores, cfg.straight_tol_m),
    }
    if scores[0].source == "tracked" and all(log.gt_shapes is not None for log in logs):
        gt_scores = [
            score_sequence(log, cfg.straight_tol_m, "ground_truth", cfg.s_shape_ratio, cfg.straight_sag_m) for log in logs
        ]
        gt = summarise(gt_scores, cfg.straight_tol_m)
        gt.pop("final_shapes", None)
        paper_tr = next(s for s in scores if s.kind == PAPER and s.rollout_seed == 0)
        paper_gt = next(s for s in gt_scores if s.kind == PAPER and s.rollout_seed == 0)
        gt["tracking_rmse_at_window_end_m"] = [
            float(rmse(a.reached, b.reached)) for a, b in zip(paper_tr.goals, paper_gt.goals, strict=True)
        ]
        gt["reached_ground_truth"] = [g.reached.tolist() for g in paper_gt.goals]
        metrics["ground_truth"] = gt
    return metrics, scores


@dataclass(frozen=True)
class EvaluationResult:
    """One evaluation's metrics and the logs and scores they came from."""

    metrics: dict[str, Any]
    logs: list[SequenceLog]
    scores: list[SequenceScore]


def score_logs(
    paths: Sequence[Path],
    cfg: EvaluateConfig,
    log_cfg: LogConfig,
    mode: str | None,
    policy: str | None,
    material: str | None,
    with_images: bool,
) -> EvaluationResult:
    """Read and score evaluation logs (this evaluation's or recorded elsewhere).

    ``mode``, ``policy`` and ``material`` default to what the first log's
    start event says."""
    logs = [read_sequence_log(p, log_cfg, with_images=with_images) for p in paths]
    first = logs[0]
    metrics, scores = build_metrics(
        logs,
        cfg,
        mode or first.eval_mode or "unknown",
        policy or first.policy or "unknown",
        material or first.material or "unknown",
    )
    return EvaluationResult(metrics, logs, scores)


def check_finite(metrics: Mapping[str, Any]) -> None:
    """The headline statistics must be numbers before a metric file is written (every protocol's
    mean for an evaluation without a paper headline: a from_source-only reference)."""
    if "rmse_mean" not in metrics and metrics.get("protocols"):
        for name, entry in metrics["protocols"].items():
            v = entry.get("mean")
            if v is None or not math.isfinite(v):
                raise EvaluationError(f"metric protocols.{name}.mean is {v!r}; not writing the metric file")
        return
    for key in ("rmse_mean", "rmse_std", "rmse_min", "rmse_max"):
        v = metrics.get(key)
        if v is None or not math.isfinite(v):
            raise EvaluationError(f"metric {key} is {v!r}; not writing the metric file")


def write_outputs(
    result: EvaluationResult,
    out_json: Path,
    rrd: Path | None,
    write_rrd: RrdWriter | None,
    extra: Mapping[str, Any],
    timings: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """The metric file (atomically) and the Rerun recording; returns the metrics written plus ``timings``.

    Wall times (``timings``) go to MLflow only, not into the file: the file is a
    DVC output and a function of its inputs, so a rerun that computes the same
    scores writes the same bytes."""
    metrics = {**result.metrics, **extra, "logs": [str(log.path) for log in result.logs]}
    if rrd is not None and write_rrd is not None:
        metrics["rrd"] = str(write_rrd(result.logs, result.scores, Path(rrd)))
    check_finite(metrics)
    atomic_write_json(Path(out_json), metrics)
    return {**metrics, **(timings or {})}


def mlflow_metrics(metrics: Mapping[str, Any], prefix: str) -> dict[str, float]:
    """Scalar metrics for MLflow, grouped under ``prefix/`` (e.g. ``eval_sim/rmse_mean``)."""
    out: dict[str, float] = {}
    for key in ("rmse_mean", "rmse_std", "rmse_min", "rmse_max", "inversion_success", "inversion_success_required"):
        if metrics.get(key) is not None:
            out[f"{prefix}/{key}"] = float(metrics[key])
    for i, v in enumerate(metrics.get("rmse_per_shape", [])):
        out[f"{prefix}/rmse_shape_{i}"] = float(v)
    rand = metrics.get("random", {})
    for key in (
        "rmse_mean",
        "rmse_std",
        "rmse_min",
        "rmse_max",
        "inversion_success",
        "order_sensitivity",
        "order_sensitivity_sequence",
    ):
        if rand.get(key) is not None:
            out[f"{prefix}/random_{key}"] = float(rand[key])
    for name, entry in (metrics.get("protocols") or {}).items():
        for key in ("mean", "std"):
            if entry.get(key) is not None:
                out[f"{prefix}/{name}_rmse_{key}"] = float(entry[key])
    if metrics.get("selection_rmse_m") is not None:
        out[f"{prefix}/selection_rmse_m"] = float(metrics["selection_rmse_m"])
    reach = metrics.get("reachability")
    if isinstance(reach, Mapping) and reach.get("n_goals"):
        out[f"{prefix}/reachable_share"] = float(reach["n_reachable"]) / float(reach["n_goals"])
    gt = metrics.get("ground_truth")
    if isinstance(gt, Mapping):
        for key in ("rmse_mean", "rmse_std"):
            if gt.get(key) is not None:
                out[f"{prefix}/gt_{key}"] = float(gt[key])
    if metrics.get("wall_s") is not None:
        out[f"{prefix}/wall_s"] = float(metrics["wall_s"])
    return out
