"""Ingest's alignment: one episode's raw 20 Hz samples -> its 10 Hz table.

Input: an :class:`EpisodeBuffer` (the time-stamped samples of each contract
topic between an episode's start and end events). Output: a table in
:data:`pipeline.dataset.episodes.RAW_EPISODE_SCHEMA`, or ``None`` with the reason
recorded in the :class:`~pipeline.ingest.quality.Quality` report.

Alignment on the ``fps`` grid (10 Hz, the paper down-samples 20 Hz to 10 Hz),
``t_k = t_start + k / fps`` for ``t_k <= t_end``, using header stamps:

* measured poses: linear interpolation between the bracketing samples (yaw
  unwrapped). At 20 Hz with the grid on the start stamp this picks every other
  sample exactly; ``state_interpolated`` flags frames with no raw sample within
  ``interp_tol_s``;
* commanded poses: zero-order hold (the latest command at or before ``t_k``),
  because commands are piecewise constant;
* camera frames: the latest colour/depth pair at or before ``t_k``, its age in
  ``camera_age_s``; older than ``max_camera_age_s`` is stored as null;
* ground-truth centreline (sim only): the nearest sample, resampled to 18 points.

Damage within an episode: NaN/inf samples are dropped and interpolated over,
non-monotonic or duplicated stamps sorted and de-duplicated (each counted); a
required topic missing, a robot-state gap longer than ``max_state_gap_s``, too
few frames, a missing end event or damage reported by the reader skip the
episode with its reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from pipeline.core.mdp import SHAPE_DIM
from pipeline.core.shape import resample_polyline
from pipeline.dataset.episodes import RAW_EPISODE_SCHEMA, SHAPE, fixed_list
from pipeline.ingest.quality import Quality
from pipeline.rawlog.contract import Topics

if TYPE_CHECKING:
    from pipeline.ingest.config import IngestConfig


@dataclass
class EpisodeBuffer:
    """One episode's samples, as read between its start and end events."""

    episode: int  # as recorded (unique within its recording only)
    start_ns: int
    file: str  # the file holding its start event
    recording: str
    mode: str | None = None
    session: int = 0  # the chain it belongs to (its start event's "session", 0 when absent)
    end_ns: int | None = None
    damaged: list[str] = field(default_factory=list)
    series: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)

    def add(self, topic: str, stamp: int, value: Any) -> None:
        self.series.setdefault(topic, []).append((stamp, value))


def _clean_series(samples: list[tuple[int, Any]], quality: Quality, finite_check: bool) -> tuple[np.ndarray, list[Any]]:
    """Sort by stamp, drop duplicates and non-finite values; counts what was dropped."""
    if not samples:
        return np.zeros(0, dtype=np.int64), []
    stamps = np.array([s for s, _ in samples], dtype=np.int64)
    if np.any(np.diff(stamps) < 0):
        quality.samples_dropped["out_of_order"] += int(np.sum(np.diff(stamps) < 0))
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    values = [samples[i][1] for i in order]
    keep = np.ones(len(stamps), dtype=bool)
    keep[1:] = np.diff(stamps) > 0
    quality.samples_dropped["duplicate_stamp"] += int((~keep).sum())
    if finite_check:
        finite = np.array([bool(np.all(np.isfinite(v))) for v in values])
        quality.samples_dropped["nonfinite"] += int((keep & ~finite).sum())
        keep &= finite
    return stamps[keep], [v for v, k in zip(values, keep, strict=False) if k]


def _interp_pose(grid: np.ndarray, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    yaw = np.unwrap(poses[:, 2])
    out = np.stack(
        [np.interp(grid, stamps, poses[:, 0]), np.interp(grid, stamps, poses[:, 1]), np.interp(grid, stamps, yaw)], axis=1
    )
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out


def _hold_index(grid: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each grid time (-1 if none)."""
    return np.searchsorted(stamps, grid, side="right") - 1


def build_episode(buf: EpisodeBuffer, topics: Topics, cfg: IngestConfig, quality: Quality) -> pa.Table | None:
    """Aligned 10 Hz table of one episode, or ``None`` (skip recorded in ``quality``)."""
    ep, file = buf.episode, buf.file
    if buf.damaged:
        quality.skip(ep, file, "; ".join(buf.damaged))
        return None
    if buf.end_ns is None:
        quality.skip(ep, file, "no end event (recording cut short)")
        return None
    required = [topics.left_pose, topics.right_pose, topics.left_cmd, topics.right_cmd]
    if cfg.require_camera:
        required += [topics.color, topics.depth]
    for topic in required:
        if not buf.series.get(topic):
            quality.skip(ep, file, f"missing required topic {topic}")
            return None

    step_ns = int(round(1e9 / cfg.fps))
    grid = np.arange(buf.start_ns, buf.end_ns + 1, step_ns, dtype=np.int64)
    if len(grid) < cfg.min_episode_frames:
        quality.skip(ep, file, f"too few frames ({len(grid)} < ingest.min_episode_frames={cfg.min_episode_frames})")
        return None

    poses = {}
    interpolated = np.zeros(len(grid), dtype=bool)
    for key, topic in (("pose_left", topics.left_pose), ("pose_right", topics.right_pose)):
        stamps, values = _clean_series(buf.series[topic], quality, finite_check=True)
        if len(stamps) < 2:
            quality.skip(ep, file, f"{topic}: fewer than 2 valid samples")
            return None
        arr = np.array(values)
        bounds = np.concatenate([[buf.start_ns], stamps, [buf.end_ns]])
        gaps = np.diff(bounds) / 1e9
        worst = int(np.argmax(gaps))
        if gaps[worst] > cfg.max_state_gap_s:
            at = (bounds[worst] - buf.start_ns) / 1e9
            quality.skip(
                ep,
                file,
                f"{topic}: robot-state gap of {gaps[worst]:.2f} s at t={at:.2f} s (> ingest.max_state_gap_s={cfg.max_state_gap_s})",
            )
            return None
        poses[key] = _interp_pose(grid, stamps, arr)
        nearest = np.min(np.abs(grid[:, None] - stamps[None, :]), axis=1) if len(stamps) < 20000 else None
        if nearest is not None:
            interpolated |= nearest > cfg.interp_tol_s * 1e9
    for key, topic in (("cmd_left", topics.left_cmd), ("cmd_right", topics.right_cmd)):
        stamps, values = _clean_series(buf.series[topic], quality, finite_check=True)
        if len(stamps) == 0:
            quality.skip(ep, file, f"{topic}: no valid samples")
            return None
        idx = np.clip(_hold_index(grid, stamps), 0, None)
        poses[key] = np.array(values)[idx]
    quality.frames_interpolated += int(interpolated.sum())

    n = len(grid)
    color: list[bytes | None] = [None] * n
    depth: list[bytes | None] = [None] * n
    age: list[float | None] = [None] * n
    c_stamps, c_values = _clean_series(buf.series.get(topics.color, []), quality, finite_check=False)
    d_stamps, d_values = _clean_series(buf.series.get(topics.depth, []), quality, finite_check=False)
    if len(c_stamps) and len(d_stamps):
        d_lookup = {int(s): v for s, v in zip(d_stamps, d_values, strict=False)}
        idx = _hold_index(grid, c_stamps)
        for k in range(n):
            i = idx[k]
            if i < 0:
                continue
            a = (grid[k] - c_stamps[i]) / 1e9
            dv = d_lookup.get(int(c_stamps[i]))
            if a > cfg.max_camera_age_s or dv is None:
                continue
            color[k], depth[k], age[k] = c_values[i], dv, float(a)

    gt: list[np.ndarray | None] = [None] * n
    g_stamps, g_values = _clean_series(buf.series.get(topics.ground_truth, []), quality, finite_check=True)
    if len(g_stamps):
        idx = np.clip(np.searchsorted(g_stamps, grid), 0, len(g_stamps) - 1)
        prev = np.clip(idx - 1, 0, len(g_stamps) - 1)
        use_prev = np.abs(g_stamps[prev] - grid) < np.abs(g_stamps[idx] - grid)
        idx = np.where(use_prev, prev, idx)
        for k in range(n):
            if abs(g_stamps[idx[k]] - grid[k]) <= step_ns:
                gt[k] = resample_polyline(g_values[idx[k]][:, :2]).ravel()

    gt_arr = pa.array([None if g is None else g.tolist() for g in gt], type=SHAPE)
    table = pa.table(
        {
            "episode_index": pa.array(np.full(n, ep, dtype=np.int64)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "timestamp": pa.array((grid - buf.start_ns) / 1e9),
            "pose_left": fixed_list(poses["pose_left"], 3),
            "pose_right": fixed_list(poses["pose_right"], 3),
            "cmd_left": fixed_list(poses["cmd_left"], 3),
            "cmd_right": fixed_list(poses["cmd_right"], 3),
            "log_time_ns": pa.array(grid),
            "state_interpolated": pa.array(interpolated),
            "color_jpeg": pa.array(color, type=pa.binary()),
            "depth_mm": pa.array(depth, type=pa.binary()),
            "camera_age_s": pa.array(age, type=pa.float64()),
            "gt_shape": gt_arr,
        },
        schema=RAW_EPISODE_SCHEMA,
    )
    return table


FEATURES: dict[str, dict[str, Any]] = {
    "episode_index": {"dtype": "int64", "shape": [1], "unit": None},
    "frame_index": {"dtype": "int64", "shape": [1], "unit": None},
    "timestamp": {"dtype": "float64", "shape": [1], "unit": "s since episode start"},
    "pose_left": {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"], "unit": ["m", "m", "rad"]},
    "pose_right": {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"], "unit": ["m", "m", "rad"]},
    "cmd_left": {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"], "unit": ["m", "m", "rad"]},
    "cmd_right": {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"], "unit": ["m", "m", "rad"]},
    "log_time_ns": {"dtype": "int64", "shape": [1], "unit": "ns"},
    "state_interpolated": {"dtype": "bool", "shape": [1], "unit": None},
    "color_jpeg": {"dtype": "binary", "shape": ["H", "W", 3], "unit": "JPEG RGB"},
    "depth_mm": {"dtype": "binary", "shape": ["H", "W"], "unit": "raw little-endian uint16, mm (aligned to colour)"},
    "camera_age_s": {"dtype": "float64", "shape": [1], "unit": "s"},
    "gt_shape": {"dtype": "float64", "shape": [SHAPE_DIM], "names": "x0,y0,...,x17,y17", "unit": "m", "nullable": True},
}
