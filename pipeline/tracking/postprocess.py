"""Episode post-processing of tracked shapes, and their error against ground truth (paper §III-A).

:func:`postprocess` works on a whole episode's raw per-frame results (the
shapes and statuses of :class:`~pipeline.tracking.tracker.FrameResult`):
jump/outlier rejection against a running median, linear gap filling of short
gaps, optional smoothing, and the per-frame quality codes of
:mod:`pipeline.dataset.episodes` (``TRACK_OK``, ``TRACK_FILLED``, ``TRACK_REINIT``,
``TRACK_LOST``).

:func:`tracking_errors` is the one accuracy measure of tracking: per-point
Euclidean error statistics in millimetres (``mean_mm``, ``p95_mm``,
``max_mm``), the keys of the ``track`` stage's metrics.
"""

from __future__ import annotations

import numpy as np

from pipeline.dataset.episodes import TRACK_FILLED, TRACK_LOST
from pipeline.tracking.config import TrackerConfig


def postprocess(shapes: np.ndarray, status: np.ndarray, cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Jump rejection, gap filling and smoothing over an episode; returns new arrays.

    * Frames whose shape is farther than ``jump_max_m`` (worst point) from the
      running median of the usable frames around them are rejected.
    * LOST and rejected frames form gaps. A gap of at most ``max_gap_frames``
      with usable frames on both sides is linearly interpolated (FILLED);
      longer gaps hold the nearest usable shape and stay LOST.
    * With ``smoothing_frames`` > 1, a centred moving average runs over each
      stretch of non-LOST frames.
    """
    shapes = np.array(shapes, dtype=np.float64, copy=True)
    quality = np.array(status, dtype=np.int8, copy=True)
    T = len(shapes)
    if shapes.ndim != 3 or shapes.shape[2] != 2 or quality.shape != (T,):
        raise ValueError(f"postprocess: expected shapes (T, N, 2) and status (T,), got {shapes.shape} and {quality.shape}")
    usable = (quality != TRACK_LOST) & np.isfinite(shapes).all(axis=(1, 2))
    idx = np.flatnonzero(usable)
    if len(idx) >= 3:
        half = cfg.jump_window // 2
        good = shapes[idx]
        med = np.empty_like(good)
        for n in range(len(idx)):
            med[n] = np.median(good[max(0, n - half) : n + half + 1], axis=0)
        dev = np.linalg.norm(good - med, axis=2).max(axis=1)
        rejected = idx[dev > cfg.jump_max_m]
        usable[rejected] = False
        quality[rejected] = TRACK_LOST
    idx = np.flatnonzero(usable)
    if len(idx) == 0:
        return shapes, np.full(T, TRACK_LOST, np.int8)
    for t, end in _runs(~usable):
        if t > 0 and end < T and end - t <= cfg.max_gap_frames:
            w = (np.arange(t, end) - (t - 1)) / (end - (t - 1))
            shapes[t:end] = (1 - w)[:, None, None] * shapes[t - 1] + w[:, None, None] * shapes[end]
            quality[t:end] = TRACK_FILLED
        else:
            shapes[t:end] = shapes[t - 1] if t > 0 else shapes[end]
            quality[t:end] = TRACK_LOST
    if cfg.smoothing_frames > 1:
        shapes = _smooth_runs(shapes, quality != TRACK_LOST, cfg.smoothing_frames)
    return shapes, quality


def _smooth_runs(shapes: np.ndarray, keep: np.ndarray, window: int) -> np.ndarray:
    out = shapes.copy()
    half = window // 2
    for t, end in _runs(keep):
        run = shapes[t:end]
        for n in range(len(run)):
            out[t + n] = run[max(0, n - half) : n + half + 1].mean(axis=0)
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` of each stretch of True in a 1-D boolean mask, in order."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(mask, np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def tracking_errors(shapes: np.ndarray, gt_shapes: np.ndarray) -> dict[str, float]:
    """Per-point Euclidean error statistics in millimetres.

    Any layout with x/y last, e.g. (T, N, 2) or flattened (T, 2 N) rows, as
    long as both arrays hold the same points in the same order.
    """
    pred, gt = np.asarray(shapes), np.asarray(gt_shapes)
    if pred.size != gt.size or pred.size == 0 or pred.size % 2:
        raise ValueError(f"tracking_errors: shapes {pred.shape} and ground truth {gt.shape} hold different or no xy points")
    err = np.linalg.norm(pred.reshape(-1, 2) - gt.reshape(-1, 2), axis=1) * 1000.0
    return {"mean_mm": float(err.mean()), "p95_mm": float(np.percentile(err, 95)), "max_mm": float(err.max())}
