"""Scoring evaluations from their logs: decode each log, score each goal.

The score is computed **from the log** (:func:`read_sequence_log`,
:func:`score_sequence`), so logs recorded elsewhere (a real rig, the
``--score-logs`` path) are scored the same way as this pipeline's. Classes
(the goal's when its event lacks one, the reached shape's, the start's) are
:func:`pipeline.core.shape.shape_class` with ``straight_tol_m``, as the goals'.

Goal j's window ends at the next goal event (the ``end`` event for the last
one); its score uses the last shape sample at or before that time. The
scored shape is the tracked one when the log has it (what a real rig can
measure, as in the paper), else the ground truth; robot-mode metrics also
carry the ground-truth score under ``ground_truth`` when the log has it.

The metrics built from these scores are in :mod:`~pipeline.evaluation.metrics`.

Light enough for :mod:`pipeline.edges.rerun_viz` and the report: MCAP and numpy, no
MuJoCo, OpenCV or torch.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.errors import DataError
from pipeline.core.shape import N_POINTS, S_SHAPE_RATIO, resample_polyline, rmse, shape_class, signed_bow
from pipeline.evaluation.config import GOAL_CLASSES, PAPER, RANDOM, EvaluationError
from pipeline.evaluation.protocol import check_shape, sequence_name
from pipeline.rawlog.contract import LogConfig, LogReader, pose_from_msg


@dataclass
class GoalWindow:
    index: int
    episode: int
    curvature: str | None
    shape: np.ndarray  # (18, 2)
    start_ns: int
    end_ns: int = -1
    stands_for: str | None = None  # the balanced class this goal stands in for (EvaluateConfig.class_shortfall)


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
    rollout_seed: int = 0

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
                    episode, curvature, stands_for = (
                        int(event.get("source_episode", -1)),
                        event.get("curvature"),
                        event.get("stands_for"),
                    )
                    goals.append(GoalWindow(j, episode, curvature, shape, m.stamp_ns, stands_for=stands_for))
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
        rollout_seed=int(start.get("rollout_seed", 0)),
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
    start_curvature: str | None = None  # the class of start_shape (None: classify with the tolerance given)
    stands_for: str | None = None  # the balanced class this goal stands in for, when it is not its own

    @property
    def sign_reached(self) -> bool | None:
        """For a convex or concave goal: was its class reached? ``None`` for straight and S goals."""
        return self.reached_curvature == self.curvature if self.curvature in ("convex", "concave") else None

    def inversion_required(self, straight_tol_m: float) -> bool:
        opposite = {"convex": "concave", "concave": "convex"}.get(self.curvature)
        start = self.start_curvature or shape_class(self.start_shape, straight_tol_m)
        return opposite is not None and start == opposite


@dataclass(frozen=True)
class SequenceScore:
    kind: str
    index: int
    set_index: int | None
    order_index: int | None
    source: str
    path: Path
    goals: tuple[GoalScore, ...]
    rollout_seed: int = 0

    @property
    def rmse(self) -> np.ndarray:
        return np.array([g.rmse_m for g in self.goals])


def _sample_at(times_ns: np.ndarray, shapes: np.ndarray, t_ns: int, what: str) -> np.ndarray:
    i = int(np.searchsorted(times_ns, t_ns, side="right")) - 1
    if i < 0:
        raise EvaluationError(f"{what}: no shape sample at or before t={t_ns * 1e-9:.3f} s")
    return np.asarray(shapes[i])


def score_sequence(
    log: SequenceLog,
    straight_tol_m: float,
    source: str | None = None,
    s_shape_ratio: float = S_SHAPE_RATIO,
    sag_m: float = 0.0,
) -> SequenceScore:
    """Eq. (2) RMSE of each goal against the last shape at or before its window's end."""

    def classify(shape: np.ndarray) -> str:
        return shape_class(shape, straight_tol_m, s_shape_ratio, sag_m)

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
        curvature = w.curvature if w.curvature in GOAL_CLASSES else classify(w.shape)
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
                reached_curvature=classify(reached),
                start_curvature=classify(start),
                stands_for=w.stands_for,
            )
        )
    return SequenceScore(log.kind, log.index, log.set_index, log.order_index, source, log.path, tuple(scores), log.rollout_seed)


# What the stage passes in to draw an evaluation (pipeline.edges.rerun_viz.write_evaluation_rrd).
RrdWriter = Callable[[Sequence[SequenceLog], Sequence[SequenceScore], Path], Path]
