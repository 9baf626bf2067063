"""Scoring evaluations from their logs: decode, score each goal, summarise.

The score is computed **from the log** (:func:`read_sequence_log`,
:func:`score_sequence`), so logs recorded elsewhere (a real rig, the
``--score-logs`` path) are scored the same way as this pipeline's.

Goal j's window ends at the next goal event (the ``end`` event for the last
one); its score uses the last shape sample at or before that time. The
scored shape is the tracked one when the log has it (what a real rig can
measure, as in the paper), else the ground truth; robot-mode metrics also
carry the ground-truth score under ``ground_truth`` when the log has it.

Outputs (:func:`build_metrics`): ``rmse_per_shape`` (paper sequence),
``rmse_mean/std/min/max`` over it (metres, population std as Table I),
``inversion_success`` (share of curved goals whose curvature class was
reached), ``inversion_success_required`` (the same over goals whose window
started with the opposite curvature), ``final_shapes`` (goal vs reached,
18x2 each), and ``random`` with the same statistics over all random
sequences plus ``order_sensitivity`` (mean over sets and goals of the std of
a goal's RMSE across the orders of its set) and
``order_sensitivity_sequence`` (mean over sets of the std of the sequence
mean across orders). :func:`mlflow_metrics` flattens the scalars for MLflow
under ``eval_<mode>/``; :func:`write_outputs` writes the metrics file
(atomically, after :func:`check_finite`) and calls the Rerun writer it is
given.

Light enough for :mod:`pipeline.viz` and the report: MCAP and numpy, no
MuJoCo, OpenCV or torch.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.evaluation.config import CLASSES, PAPER, RANDOM, EvaluateConfig, EvaluationError
from pipeline.evaluation.protocol import check_shape, sequence_name
from pipeline.files import atomic_write_json
from pipeline.logs import LogConfig, LogReader, pose_from_msg
from pipeline.shape import N_POINTS, curvature_class, resample_polyline, rmse, signed_bow
from pipeline.stage import DataError


@dataclass
class GoalWindow:
    index: int
    episode: int
    curvature: str | None
    shape: np.ndarray  # (18, 2)
    start_ns: int
    end_ns: int = -1


@dataclass
class SequenceLog:
    """One evaluation log, decoded (times in ns, shapes (T, 18, 2), poses (T, 3))."""

    path: Path
    kind: str
    index: int
    set_index: int | None
    order_index: int | None
    policy: str | None
    material: str | None
    eval_mode: str | None
    start_ns: int
    end_ns: int
    goals: list[GoalWindow]
    pose_times_ns: np.ndarray
    left: np.ndarray
    right: np.ndarray
    gt_times_ns: np.ndarray | None = None
    gt_shapes: np.ndarray | None = None
    tracked_times_ns: np.ndarray | None = None
    tracked_shapes: np.ndarray | None = None
    camera_times_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    camera_jpegs: list[bytes] = field(default_factory=list)

    @property
    def name(self) -> str:
        return sequence_name(self.kind, self.index)

    def shapes(self, source: str) -> tuple[np.ndarray, np.ndarray] | None:
        if source == "tracked" and self.tracked_shapes is not None:
            return self.tracked_times_ns, self.tracked_shapes  # type: ignore[return-value]
        if source == "ground_truth" and self.gt_shapes is not None:
            return self.gt_times_ns, self.gt_shapes  # type: ignore[return-value]
        return None

    @property
    def default_source(self) -> str:
        return "tracked" if self.tracked_shapes is not None else "ground_truth"


def _centreline_xy(msg: Any) -> np.ndarray:
    """(K, 2) of a decoded PoseArray; ingest's fast CDR path yields ``positions`` (K, 3)."""
    if hasattr(msg, "positions"):
        return np.asarray(msg.positions, dtype=np.float64)[:, :2]
    return np.array([[p.position.x, p.position.y] for p in msg.poses], dtype=np.float64)


def read_sequence_log(path: Path, log_cfg: LogConfig, with_images: bool = False) -> SequenceLog:
    """Decode one evaluation log; errors name the file (and the goal)."""
    path = Path(path)
    topics = log_cfg.topics
    reader = LogReader(path, topics)
    start: dict[str, Any] | None = None
    end_ns: int | None = None
    goals: list[GoalWindow] = []
    pose: dict[str, list[tuple[int, np.ndarray]]] = {topics.left_pose: [], topics.right_pose: []}
    gt: list[tuple[int, np.ndarray]] = []
    tracked: list[tuple[int, np.ndarray]] = []
    cam_t: list[int] = []
    cam: list[bytes] = []
    try:
        for m in reader:
            if m.topic == topics.events:
                try:
                    event = json.loads(m.msg.data)
                    etype = event["type"]
                except (ValueError, KeyError, TypeError) as exc:
                    raise EvaluationError(f"{path}: malformed event at log_time {m.log_time_ns} ({exc})") from exc
                if etype == "start":
                    start, goals, end_ns = event | {"_t": m.stamp_ns}, [], None
                elif etype == "goal":
                    j = int(event.get("index", len(goals)))
                    what = f"{path}: goal {j} (test episode {event.get('source_episode')})"
                    shape = check_shape(event.get("shape", []), what)
                    if goals:
                        goals[-1].end_ns = m.stamp_ns
                    goals.append(GoalWindow(j, int(event.get("source_episode", -1)), event.get("curvature"), shape, m.stamp_ns))
                elif etype == "shape":
                    tracked.append((m.stamp_ns, check_shape(event.get("shape", []), f"{path}: tracked shape at {m.stamp_ns} ns")))
                elif etype == "end":
                    end_ns = m.stamp_ns
            elif m.topic in pose:
                pose[m.topic].append((m.stamp_ns, pose_from_msg(m.msg)))
            elif m.topic == topics.ground_truth:
                gt.append((m.stamp_ns, resample_polyline(_centreline_xy(m.msg), N_POINTS)))
            elif m.topic == topics.color and with_images:
                cam_t.append(m.stamp_ns)
                cam.append(bytes(m.msg.data))
    except DataError:
        raise
    except Exception as exc:  # a file that is not MCAP at all, bad framing before any message
        raise EvaluationError(f"{path}: unreadable evaluation log ({type(exc).__name__}: {exc})") from exc
    if reader.damage:
        raise EvaluationError(f"{path}: damaged log ({reader.damage[0].reason}); cannot score it")
    if start is None:
        raise EvaluationError(f"{path}: no start event on {topics.events}; not an evaluation log")
    if not goals:
        raise EvaluationError(f"{path}: no goal events on {topics.events}")
    if end_ns is None:
        raise EvaluationError(f"{path}: no end event (the evaluation was cut short)")
    goals[-1].end_ns = end_ns
    if not gt and not tracked:
        raise EvaluationError(f"{path}: neither ground-truth centreline ({topics.ground_truth}) nor tracked shape events")

    def stack(samples: list[tuple[int, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        samples = sorted(samples, key=lambda s: s[0])
        return np.array([s[0] for s in samples], np.int64), np.stack([s[1] for s in samples])

    lt, left = stack(pose[topics.left_pose]) if pose[topics.left_pose] else (np.zeros(0, np.int64), np.zeros((0, 3)))
    rt, right = stack(pose[topics.right_pose]) if pose[topics.right_pose] else (lt, left)
    n = min(len(lt), len(rt))
    gt_t, gt_s = stack(gt) if gt else (None, None)
    tr_t, tr_s = stack(tracked) if tracked else (None, None)
    kind = start.get("sequence", PAPER if path.stem == PAPER else RANDOM)
    return SequenceLog(
        path=path,
        kind=str(kind),
        index=int(start.get("episode", 0)),
        set_index=start.get("set"),
        order_index=start.get("order"),
        policy=start.get("policy"),
        material=start.get("material"),
        eval_mode=start.get("eval_mode"),
        start_ns=int(start["_t"]),
        end_ns=end_ns,
        goals=goals,
        pose_times_ns=lt[:n],
        left=left[:n],
        right=right[:n],
        gt_times_ns=gt_t,
        gt_shapes=gt_s,
        tracked_times_ns=tr_t,
        tracked_shapes=tr_s,
        camera_times_ns=np.array(cam_t, np.int64),
        camera_jpegs=cam,
    )


def find_sequence_logs(folder: Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise EvaluationError(f"{folder}: evaluation log folder not found")
    files = sorted(folder.glob("*.mcap"))
    if not files:
        raise EvaluationError(f"{folder}: no *.mcap evaluation logs")
    return files


@dataclass(frozen=True)
class GoalScore:
    index: int
    episode: int
    curvature: str
    goal: np.ndarray  # (18, 2)
    start_shape: np.ndarray  # shape when the goal became active
    reached: np.ndarray  # shape at the end of the window
    rmse_m: float
    goal_bow_m: float
    reached_bow_m: float
    reached_curvature: str

    @property
    def sign_reached(self) -> bool | None:
        """For a curved goal: was its curvature class reached? ``None`` for straight goals."""
        return None if self.curvature == "straight" else self.reached_curvature == self.curvature

    def inversion_required(self, straight_tol_m: float) -> bool:
        opposite = {"convex": "concave", "concave": "convex"}.get(self.curvature)
        return opposite is not None and curvature_class(self.start_shape, straight_tol_m) == opposite


@dataclass(frozen=True)
class SequenceScore:
    kind: str
    index: int
    set_index: int | None
    order_index: int | None
    source: str
    path: Path
    goals: tuple[GoalScore, ...]

    @property
    def rmse(self) -> np.ndarray:
        return np.array([g.rmse_m for g in self.goals])


def _sample_at(times_ns: np.ndarray, shapes: np.ndarray, t_ns: int, what: str) -> np.ndarray:
    i = int(np.searchsorted(times_ns, t_ns, side="right")) - 1
    if i < 0:
        raise EvaluationError(f"{what}: no shape sample at or before t={t_ns * 1e-9:.3f} s")
    return np.asarray(shapes[i])


def score_sequence(log: SequenceLog, straight_tol_m: float, source: str | None = None) -> SequenceScore:
    """Eq. (2) RMSE of each goal against the last shape at or before its window's end."""
    source = source or log.default_source
    series = log.shapes(source)
    if series is None:
        raise EvaluationError(f"{log.path}: no {source} shapes to score")
    times, shapes = series
    scores = []
    for w in log.goals:
        what = f"{log.path}: goal {w.index} (test episode {w.episode})"
        reached = _sample_at(times, shapes, w.end_ns, what)
        start = _sample_at(times, shapes, w.start_ns, what)
        curvature = w.curvature if w.curvature in CLASSES else curvature_class(w.shape, straight_tol_m)
        scores.append(
            GoalScore(
                index=w.index,
                episode=w.episode,
                curvature=str(curvature),
                goal=w.shape,
                start_shape=start,
                reached=reached,
                rmse_m=float(rmse(w.shape, reached)),
                goal_bow_m=signed_bow(w.shape),
                reached_bow_m=signed_bow(reached),
                reached_curvature=curvature_class(reached, straight_tol_m),
            )
        )
    return SequenceScore(log.kind, log.index, log.set_index, log.order_index, source, log.path, tuple(scores))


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


def summarise(scores: Sequence[SequenceScore], straight_tol_m: float) -> dict[str, Any]:
    """Paper-sequence and random-sequence statistics of one shape source."""
    paper = [s for s in scores if s.kind == PAPER]
    if len(paper) != 1:
        raise EvaluationError(f"expected exactly one paper-sequence log, got {len(paper)}")
    p = paper[0]
    rand = sorted((s for s in scores if s.kind == RANDOM), key=lambda s: s.index)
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
    return out


def build_metrics(
    logs: Sequence[SequenceLog], cfg: EvaluateConfig, mode: str, policy: str, material: str
) -> tuple[dict[str, Any], list[SequenceScore]]:
    """Metrics JSON content of one evaluation, computed from its logs."""
    scores = [score_sequence(log, cfg.straight_tol_m) for log in logs]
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
        gt_scores = [score_sequence(log, cfg.straight_tol_m, "ground_truth") for log in logs]
        gt = summarise(gt_scores, cfg.straight_tol_m)
        gt.pop("final_shapes")
        paper_tr = next(s for s in scores if s.kind == PAPER)
        paper_gt = next(s for s in gt_scores if s.kind == PAPER)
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


# What the stage passes in to draw an evaluation (pipeline.viz.write_evaluation_rrd).
RrdWriter = Callable[[Sequence[SequenceLog], Sequence[SequenceScore], Path], Path]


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
    """The headline statistics must be numbers before a metric file is written."""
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
) -> dict[str, Any]:
    """The metric file (atomically) and the Rerun recording; returns the metrics written."""
    metrics = {**result.metrics, **extra, "logs": [str(log.path) for log in result.logs]}
    if rrd is not None and write_rrd is not None:
        metrics["rrd"] = str(write_rrd(result.logs, result.scores, Path(rrd)))
    check_finite(metrics)
    atomic_write_json(Path(out_json), metrics)
    return metrics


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
    gt = metrics.get("ground_truth")
    if isinstance(gt, Mapping):
        for key in ("rmse_mean", "rmse_std"):
            if gt.get(key) is not None:
                out[f"{prefix}/gt_{key}"] = float(gt[key])
    if metrics.get("wall_s") is not None:
        out[f"{prefix}/wall_s"] = float(metrics["wall_s"])
    return out
