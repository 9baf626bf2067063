"""Recorded sim sequences for tracking tests and ``benchmarks/tracking_speed.py``.

:func:`record_sim_sequence` drives a :class:`~pipeline.rig.robot.SimRig` through
waypoints and keeps one frame per period encoded as the ingest stage stores
it (:data:`~pipeline.dataset.episodes.RAW_EPISODE_SCHEMA`: colour JPEG, raw
little-endian uint16 mm depth), with the measured gripper poses and the sim's
ground-truth shape. :meth:`SimSequence.frames` decodes them with the
production :func:`pipeline.tracking.decode_frame`, so what the tests track
is what the ``track`` stage tracks.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.rig.robot import SimRig
from pipeline.tracking import Frame, decode_frame


def encode_frame(rgb: np.ndarray, depth_m: np.ndarray, jpeg_quality: int = 90) -> tuple[bytes, bytes]:
    """(color_jpeg, depth_mm) as collection logs a frame and ingest stores it (``pipeline.collect.collection``)."""
    depth_mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
    ok, jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    assert ok, "OpenCV failed to encode a JPEG"
    return jpeg.tobytes(), depth_mm.astype("<u2").tobytes()


@dataclass(frozen=True)
class SimSequence:
    """Encoded frames as the episodes store them, with measured poses and ground truth."""

    color_jpeg: list[bytes]
    depth_mm: list[bytes]
    width: int
    height: int
    left_poses: np.ndarray  # (T, 3)
    right_poses: np.ndarray  # (T, 3)
    gt_shapes: np.ndarray  # (T, N, 2)

    def __len__(self) -> int:
        return len(self.color_jpeg)

    def frames(self) -> Iterator[Frame]:
        for k, (c, d) in enumerate(zip(self.color_jpeg, self.depth_mm, strict=True)):
            yield decode_frame(c, d, self.width, self.height, f"sim frame {k}")

    def head(self, n: int) -> SimSequence:
        """The first ``n`` frames."""
        return SimSequence(
            self.color_jpeg[:n],
            self.depth_mm[:n],
            self.width,
            self.height,
            self.left_poses[:n],
            self.right_poses[:n],
            self.gt_shapes[:n],
        )


def record_sim_sequence(
    rig: SimRig,
    waypoints: Sequence[tuple[np.ndarray, np.ndarray]],
    frame_period_s: float = 0.1,
    settle_s: float = 0.5,
    jpeg_quality: int = 90,
    depth_noise_m: float = 0.0,
    seed: int = 0,
) -> SimSequence:
    """Drive ``rig`` through (left, right) waypoints, one frame per period.

    Each waypoint runs for its travel time at the rig's motion law (``rig.control``'s
    rates) plus ``settle_s``. Gaussian depth noise is added as the
    collect stage does. The first frame is the rig's state before any motion.
    """
    n_steps = max(1, int(round(frame_period_s / rig.timestep_s)))
    jpegs, depths, lefts, rights, gts = [], [], [], [], []
    rng = np.random.default_rng(seed)
    size: tuple[int, int] = (0, 0)

    def grab() -> None:
        nonlocal size
        rgb, depth = rig.sim.render_rgbd()
        if depth_noise_m > 0:
            depth = depth + rng.normal(0.0, depth_noise_m, depth.shape).astype(np.float32)
        c, d = encode_frame(rgb, depth, jpeg_quality)
        left, right = rig.measured_poses()
        size = (depth.shape[1], depth.shape[0])
        jpegs.append(c)
        depths.append(d)
        lefts.append(left)
        rights.append(right)
        gts.append(rig.sim.shape())

    grab()
    for left, right in waypoints:
        dur = rig.send_desired(np.asarray(left), np.asarray(right))
        for _ in range(int(math.ceil((dur + settle_s) / frame_period_s))):
            rig.advance(n_steps)
            grab()
    return SimSequence(jpegs, depths, *size, np.array(lefts), np.array(rights), np.array(gts))
