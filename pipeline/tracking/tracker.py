"""The temporal DLO tracker (paper §III-A): one frame's cloud + gripper poses -> the 18x2 shape.

:class:`LatticeTracker` carries the lattice of :mod:`pipeline.tracking.lattice`
from frame to frame. It starts straight between the grippers (the paper's
rest-shape initialisation); before each fit the carried centreline is moved
with the grippers and re-seated at even spacing. The mean of each
cross-section gives M centreline points, and ``n_points`` points evenly
spaced by arc length with z dropped give the shape (``pipeline.core.shape``).

Loss handling: a frame with fewer than ``min_points`` segmented points is
LOST. When a fit's residual (a high quantile of the observed points'
distances to the fitted reference) exceeds ``reinit_residual_m``, the
tracker also re-initialises from the observed cloud (a geodesic path
between the grippers) and keeps the better fit, flagged REINIT if it was the
re-initialisation; a residual still above ``residual_max_m`` makes the frame
LOST. LOST frames hold the last good shape and force a re-initialisation on
the next frame.

:class:`OnlineTracker` adds perception (:mod:`pipeline.tracking.perception`):
decoded (rgb, depth) frames in, shapes out. It is the one per-frame chain,
run by the ``track`` stage over recorded episodes (:func:`track_frames`) and
by ``evaluate_robot`` in the loop (paper Fig. 2: camera -> DLO tracking ->
policy).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from pipeline.core.shape import resample_polyline
from pipeline.dataset.episodes import TRACK_LOST, TRACK_OK, TRACK_REINIT
from pipeline.tracking.config import CameraModel, TrackerConfig
from pipeline.tracking.lattice import fit_lattice, gripper_targets, lay_along, make_lattice
from pipeline.tracking.perception import Frame, observe_dlo

if TYPE_CHECKING:
    from pipeline.rig.sim import CameraConfig


@dataclass(frozen=True)
class FrameResult:
    """One tracked frame. ``status`` is TRACK_OK, TRACK_REINIT or TRACK_LOST."""

    shape: np.ndarray  # (n_points, 2) table xy, first point at the left gripper
    centreline: np.ndarray  # (M, 3) cross-section means
    residual_m: float  # ``residual_quantile`` of the observed points' xy distances to the fitted reference
    n_points: int  # observed points used
    status: int


class LatticeTracker:
    """Temporal lattice-ARAP tracker of one DLO.

    ``reset`` lays the lattice straight between the grippers (``update`` does
    so itself on its first call; the first frame after it is also fitted from the
    cloud's geodesic guess, the better of the two kept); ``update`` fits it to one frame's
    table-frame cloud and returns a :class:`FrameResult`. The tracker's own
    state is the only thing that changes; inputs are never modified.
    """

    def __init__(self, cfg: TrackerConfig) -> None:
        cfg.validate("tracking")
        self.cfg = cfg
        self.lattice = make_lattice(cfg)
        self._nodes: np.ndarray | None = None  # (n, 3) deformed node positions
        self._last_shape: np.ndarray | None = None
        self._last_poses: tuple[np.ndarray, np.ndarray] | None = None
        self._need_reinit = False

    # -- state ------------------------------------------------------------
    @property
    def nodes(self) -> np.ndarray | None:
        return None if self._nodes is None else self._nodes.copy()

    def reset(self, left_pose: np.ndarray, right_pose: np.ndarray) -> None:
        """Straight rest-shape initialisation between the grippers."""
        self._nodes = lay_along(self.lattice, self._straight_guess(left_pose, right_pose))
        self._last_shape = None
        self._last_poses = (
            np.asarray(left_pose, np.float64).copy(),
            np.asarray(right_pose, np.float64).copy(),
        )
        self._need_reinit = False

    def request_reinit(self) -> None:
        """Re-initialise from the observed cloud on the next frame (the shape is unknown)."""
        self._need_reinit = True

    # -- per frame -----------------------------------------------------------
    def update(self, points: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray) -> FrameResult:
        """Fit the lattice to one frame's (P, 3) table-frame cloud."""
        cfg = self.cfg
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        left_pose = np.asarray(left_pose, dtype=np.float64)
        right_pose = np.asarray(right_pose, dtype=np.float64)
        if self._nodes is None:
            self.reset(left_pose, right_pose)
        if len(points) < cfg.min_points:
            self._need_reinit = True
            return self._lost(left_pose, right_pose, len(points), math.inf)
        tree = cKDTree(points)
        targets = gripper_targets(self.lattice, left_pose, right_pose, cfg.radius_m)
        status = TRACK_OK
        if self._need_reinit:
            nodes, residual = self._reinit_fit(points, tree, targets, left_pose, right_pose)
            status = TRACK_REINIT
        elif self._last_shape is None:
            # The first frame after reset: the straight lattice and a fit from the cloud, the better one.
            # The rig's start rests at the stretch limit, bowed about 3 cm, not straight (docs/rig.md).
            nodes, residual = fit_lattice(
                self.lattice, cfg, self._predict(left_pose, right_pose), points, tree, targets, 3 * cfg.iterations
            )
            alt, alt_res = self._reinit_fit(points, tree, targets, left_pose, right_pose)
            if alt_res < residual:
                nodes, residual = alt, alt_res
        else:
            nodes, residual = fit_lattice(
                self.lattice, cfg, self._predict(left_pose, right_pose), points, tree, targets, cfg.iterations
            )
            if residual > cfg.reinit_residual_m:
                alt, alt_res = self._reinit_fit(points, tree, targets, left_pose, right_pose)
                if alt_res < residual:
                    nodes, residual, status = alt, alt_res, TRACK_REINIT
        if residual > cfg.residual_max_m:
            self._need_reinit = True
            return self._lost(left_pose, right_pose, len(points), residual)
        self._nodes = nodes
        self._last_poses = (left_pose.copy(), right_pose.copy())
        self._need_reinit = False
        centreline = self.lattice.centreline(nodes)
        shape = resample_polyline(centreline[:, :2], cfg.n_points)
        self._last_shape = shape
        return FrameResult(shape, centreline, residual, len(points), status)

    def _predict(self, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray:
        """The carried lattice moved to this frame's gripper poses.

        The previous centreline is shifted by the grippers' displacements,
        blended linearly along the DLO, and the lattice is re-seated along it
        at even arc-length spacing. Point-to-point correspondences hold
        reference points tangentially where they are, so without re-seating
        the cross-sections bunch up (and fold out of the plane) next to a
        gripper that pushes into the DLO and spread apart in the middle: on
        the bent benchmark sequences the soft rope's p95 error grew from 2 mm
        to 30 mm.
        """
        assert self._nodes is not None
        centre = self.lattice.centreline(self._nodes)
        if self._last_poses is not None:
            w = np.linspace(0.0, 1.0, len(centre))[:, None]
            d_left = np.array([*(left_pose[:2] - self._last_poses[0][:2]), 0.0])
            d_right = np.array([*(right_pose[:2] - self._last_poses[1][:2]), 0.0])
            centre = centre + (1 - w) * d_left + w * d_right
        return lay_along(self.lattice, centre)

    def _lost(self, left_pose: np.ndarray, right_pose: np.ndarray, n_points: int, residual: float) -> FrameResult:
        """No usable measurement: hold the last good shape (or the straight guess)."""
        cfg = self.cfg
        if self._last_shape is not None:
            shape = self._last_shape.copy()
        else:
            shape = resample_polyline(self._straight_guess(left_pose, right_pose)[:, :2], cfg.n_points)
        assert self._nodes is not None
        return FrameResult(shape, self.lattice.centreline(self._nodes), residual, n_points, TRACK_LOST)

    # -- initial guesses --------------------------------------------------------
    def _straight_guess(self, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray:
        r = self.cfg.radius_m
        return np.array([[left_pose[0], left_pose[1], r], [right_pose[0], right_pose[1], r]], dtype=np.float64)

    def _reinit_fit(
        self, points: np.ndarray, tree: cKDTree, targets: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray
    ) -> tuple[np.ndarray, float]:
        guess = self._geodesic_guess(points, left_pose, right_pose)
        if guess is None:
            guess = self._straight_guess(left_pose, right_pose)
        # A fresh lattice needs more iterations than a carried one.
        nodes = lay_along(self.lattice, guess)
        return fit_lattice(self.lattice, self.cfg, nodes, points, tree, targets, 3 * self.cfg.iterations)

    def _geodesic_guess(self, points: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray | None:
        """Centreline guess: shortest path through the cloud from the left to the right gripper.

        Hops are at most ``reinit_link_m`` (then 2.5x that, to bridge an
        occlusion) and cost their squared length, so the path follows the DLO
        instead of cutting across the table between two arms of a bend.
        """
        xy = points[:, :2]
        tree = cKDTree(xy)
        start = int(tree.query(left_pose[:2])[1])
        goal = int(tree.query(right_pose[:2])[1])
        n = len(xy)
        for link in (self.cfg.reinit_link_m, 2.5 * self.cfg.reinit_link_m):
            pairs = tree.query_pairs(link, output_type="ndarray")
            if len(pairs) == 0:
                continue
            d = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
            graph = sp.csr_matrix((d**2 + 1e-12, (pairs[:, 0], pairs[:, 1])), shape=(n, n))
            dist, pred = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
            if np.isfinite(dist[goal]):
                break
        else:
            return None
        path = [goal]
        while path[-1] != start:
            path.append(int(pred[path[-1]]))
        chain = np.vstack([left_pose[:2], xy[path[::-1]], right_pose[:2]])
        # Smooth the zig-zag across the DLO's width: resample at ~1 cm, average.
        n_s = max(4, int(np.linalg.norm(np.diff(chain, axis=0), axis=1).sum() / 0.01))
        chain = resample_polyline(chain, n_s)
        if n_s >= 5:
            inner = (chain[:-2] + chain[1:-1] + chain[2:]) / 3.0
            chain = np.vstack([chain[:1], inner, chain[-1:]])
        return np.column_stack([chain, np.full(len(chain), self.cfg.radius_m)])


def make_tracker(cfg: TrackerConfig) -> LatticeTracker:
    return LatticeTracker(cfg)


class OnlineTracker:
    """The per-frame chain: decoded (rgb, depth) frame + gripper poses -> shape.

    :meth:`observe` returns the whole :class:`FrameResult` (a frame of None,
    missing from the recording, counts as an empty cloud); :meth:`update` is
    the shape-only form the evaluation loop calls.
    """

    def __init__(self, cfg: TrackerConfig, material: str, camera: CameraModel) -> None:
        self.cfg = cfg
        self.hsv = cfg.hsv_for(material)
        self.camera = camera
        self.tracker = LatticeTracker(cfg)
        self.last: FrameResult | None = None

    def reset(self, left_pose: np.ndarray, right_pose: np.ndarray) -> None:
        self.tracker.reset(left_pose, right_pose)

    def request_reinit(self) -> None:
        self.tracker.request_reinit()

    def observe(self, frame: Frame | None, left_pose: np.ndarray, right_pose: np.ndarray) -> FrameResult:
        points = np.zeros((0, 3)) if frame is None else observe_dlo(*frame, self.hsv, self.camera, self.cfg)
        self.last = self.tracker.update(points, left_pose, right_pose)
        return self.last

    def update(self, rgb: np.ndarray, depth_m: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray:
        return self.observe((rgb, depth_m), left_pose, right_pose).shape


def make_online_tracker(cfg: TrackerConfig, material: str, camera: CameraConfig) -> OnlineTracker:
    return OnlineTracker(cfg, material, CameraModel.from_config(camera))


def track_frames(
    tracker: OnlineTracker,
    frames: Iterable[Frame | None],
    left_poses: Iterable[np.ndarray],
    right_poses: Iterable[np.ndarray],
) -> list[FrameResult]:
    """Raw per-frame results of a sequence (before :func:`~pipeline.tracking.postprocess.postprocess`).

    The tracker carries on from its state: a fresh one starts straight
    between the first frame's grippers, a used one continues (e.g. across
    back-to-back episodes).
    """
    return [tracker.observe(f, left, right) for f, left, right in zip(frames, left_poses, right_poses, strict=True)]
