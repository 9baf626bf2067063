"""DLO tracking (paper §III-A, "DLO Tracking"; Shetab-Bushehri et al. 2022).

Per frame, RGB-D in, the paper's state out:

1. :func:`segment_dlo` - HSV thresholding of the DLO colour (OpenCV); a hue
   range whose low end exceeds its high end wraps through 0 (red).
2. :func:`point_cloud` - the segmented pixels' aligned depth deprojected with
   K and moved to the table frame with the camera pose, voxel-downsampled with
   Open3D.
3. :class:`LatticeTracker` - a 3x3xM lattice around a reference semi-cylinder
   (the DLO's top half at rest: straight, its length and radius). Reference
   points are bound to the lattice by trilinear weights. Each frame alternates
   nearest-neighbour correspondences (both ways, pairs farther than
   ``match_max_m`` rejected, unmatched reference points left to ARAP) with
   as-rigid-as-possible local/global steps on the lattice. The global system
   is banded (see :class:`Lattice`) and refactorised per iteration in
   microseconds. The two end cross-sections are pulled to the measured
   gripper poses (position and yaw), which anchors the ends the gripper boxes
   hide; a weak prior keeps the lattice lying on the table.
4. The mean of each cross-section gives M centreline points, and
5. ``n_points`` points evenly spaced by arc length with z dropped give the
   shape (``pipeline.shape``).

Tracking is temporal: the lattice starts straight between the grippers (the
paper's rest-shape initialisation) and its centreline is carried from frame
to frame, moved with the grippers and re-seated at even spacing before each
fit. A frame with fewer than ``min_points`` segmented points is LOST. When a
fit's residual (a high quantile of the observed points' distances to the
fitted reference) exceeds ``reinit_residual_m``, the tracker also
re-initialises from the observed cloud (a geodesic path between the grippers)
and keeps the better fit, flagged REINIT if it was the re-initialisation; a
residual still above ``residual_max_m`` makes the frame LOST. LOST frames
hold the last good shape and force a re-initialisation on the next frame.

:func:`postprocess` then works on a whole episode: jump/outlier rejection
against a running median, linear gap filling of short gaps, optional
smoothing, and the per-frame quality codes of :mod:`pipeline.episodes`.

Inputs from ingest arrive encoded (:func:`decode_frame`: colour JPEG, depth
16-bit PNG in millimetres). :func:`record_sim_sequence` drives a
:class:`~pipeline.rig.SimRig` and records encoded frames with ground truth,
for tests and benchmarks. ``benchmarks/tracking_speed.py`` reports speed and
error against the sim's ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np
import open3d as o3d
import scipy.sparse as sp
from scipy.linalg import cho_solve_banded, cholesky_banded
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from pipeline.config import ConfigError, check, check_interval, check_range
from pipeline.episodes import TRACK_FILLED, TRACK_LOST, TRACK_OK, TRACK_REINIT
from pipeline.shape import N_POINTS, resample_polyline

if TYPE_CHECKING:
    from pipeline.rig import SimRig
    from pipeline.sim import CameraConfig


# -- configuration ---------------------------------------------------------------


@dataclass(frozen=True)
class HsvRange:
    """OpenCV HSV bounds (H in 0..179, S and V in 0..255), inclusive.

    ``hue[0] > hue[1]`` wraps through 0, e.g. ``(170, 10)`` for red.
    """

    hue: tuple[int, int]
    sat: tuple[int, int] = (100, 255)
    val: tuple[int, int] = (50, 255)

    def validate(self, prefix: str) -> None:
        for i, h in enumerate(self.hue):
            check_range(h, f"{prefix}.hue[{i}]", lo=0, hi=179)
        for name in ("sat", "val"):
            pair = getattr(self, name)
            for i, v in enumerate(pair):
                check_range(v, f"{prefix}.{name}[{i}]", lo=0, hi=255)
            check_interval(pair, f"{prefix}.{name}")


def _default_hsv() -> dict[str, HsvRange]:
    # Rendered soft rope: H 0, S ~225; elastic cord: H ~27, S ~230. The table
    # (H 108, S ~49) and the grippers (S < 30) are far from both.
    return {
        "soft": HsvRange(hue=(170, 10), sat=(120, 255), val=(50, 255)),
        "elastic": HsvRange(hue=(15, 40), sat=(120, 255), val=(80, 255)),
    }


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of the tracking chain; one field per knob."""

    hsv: dict[str, HsvRange] = field(default_factory=_default_hsv)  # DLO colour per material
    length_m: float = 0.55  # DLO length (reference semi-cylinder)
    radius_m: float = 0.005  # DLO radius
    n_sections: int = 30  # M lattice cross-sections
    n_points: int = N_POINTS  # N output points, evenly spaced by arc length
    lattice_half_width_m: float = 0.006  # lattice node offset from the axis
    ref_spacing_m: float = 0.005  # reference points' spacing along the DLO
    ref_arc_samples: int = 5  # reference points around the top half-circle
    voxel_m: float = 0.003  # Open3D voxel size of the observed cloud
    depth_range_m: tuple[float, float] = (0.1, 3.0)  # valid camera depths
    z_range_m: tuple[float, float] = (-0.01, 0.03)  # table-frame heights kept
    iterations: int = 6  # max ARAP local/global iterations per frame
    converge_m: float = 2e-4  # stop when no lattice node moves more than this
    data_weight: float = 0.5  # correspondence pull vs ARAP rigidity (normalised)
    gripper_weight: float = 50.0  # end cross-section pull to the gripper pose (normalised)
    plane_weight: float = 0.05  # pull of node heights to the DLO lying flat on the table (normalised)
    match_max_m: float = 0.006  # correspondences farther than this are rejected
    min_points: int = 40  # fewer observed points: the frame is LOST
    residual_quantile: float = 0.95  # residual = this quantile of observed points' xy distances to the fit
    reinit_residual_m: float = 0.005  # residual above this: also try a re-initialisation, keep the better fit
    residual_max_m: float = 0.008  # residual above this even so: the frame is LOST
    reinit_link_m: float = 0.01  # longest hop of the geodesic re-initialisation path
    jump_max_m: float = 0.02  # a frame farther than this from the running median is rejected
    jump_window: int = 5  # running-median window (frames, odd)
    max_gap_frames: int = 5  # gaps up to this long are linearly interpolated
    smoothing_frames: int = 1  # centred moving average over frames (1 = off)

    def validate(self, prefix: str) -> None:
        check(len(self.hsv) > 0, f"{prefix}.hsv", "needs at least one material")
        for name, rng in self.hsv.items():
            rng.validate(f"{prefix}.hsv.{name}")
        check_range(self.length_m, f"{prefix}.length_m", lo=0.05, hi=5.0)
        check_range(self.radius_m, f"{prefix}.radius_m", lo=5e-4, hi=0.05)
        check_range(self.n_sections, f"{prefix}.n_sections", lo=4, hi=500)
        check_range(self.n_points, f"{prefix}.n_points", lo=2, hi=self.n_sections)
        check_range(self.lattice_half_width_m, f"{prefix}.lattice_half_width_m", lo=self.radius_m, hi=0.1)
        check_range(self.ref_spacing_m, f"{prefix}.ref_spacing_m", lo=5e-4, hi=self.length_m / 4)
        check_range(self.ref_arc_samples, f"{prefix}.ref_arc_samples", lo=1, hi=64)
        check_range(self.voxel_m, f"{prefix}.voxel_m", lo=0.0, hi=0.05)
        check_interval(self.depth_range_m, f"{prefix}.depth_range_m")
        check_interval(self.z_range_m, f"{prefix}.z_range_m")
        check_range(self.iterations, f"{prefix}.iterations", lo=1, hi=1000)
        check_range(self.converge_m, f"{prefix}.converge_m", lo=0.0)
        check_range(self.data_weight, f"{prefix}.data_weight", lo=1e-6)
        check_range(self.gripper_weight, f"{prefix}.gripper_weight", lo=0.0)
        check_range(self.plane_weight, f"{prefix}.plane_weight", lo=0.0)
        check_range(self.match_max_m, f"{prefix}.match_max_m", lo=1e-4)
        check_range(self.min_points, f"{prefix}.min_points", lo=1)
        check_range(self.residual_quantile, f"{prefix}.residual_quantile", lo=0.5, hi=1.0)
        check_range(self.reinit_residual_m, f"{prefix}.reinit_residual_m", lo=1e-4)
        check_range(self.residual_max_m, f"{prefix}.residual_max_m", lo=self.reinit_residual_m)
        check_range(self.reinit_link_m, f"{prefix}.reinit_link_m", lo=1e-3)
        check_range(self.jump_max_m, f"{prefix}.jump_max_m", lo=1e-4)
        check_range(self.jump_window, f"{prefix}.jump_window", lo=3)
        check(self.jump_window % 2 == 1, f"{prefix}.jump_window", f"must be odd, got {self.jump_window}")
        check_range(self.max_gap_frames, f"{prefix}.max_gap_frames", lo=0)
        check_range(self.smoothing_frames, f"{prefix}.smoothing_frames", lo=1)
        check(self.smoothing_frames % 2 == 1, f"{prefix}.smoothing_frames", f"must be odd, got {self.smoothing_frames}")

    def hsv_for(self, material: str) -> HsvRange:
        if material not in self.hsv:
            raise ConfigError(f"tracking.hsv: no colour range for material {material!r} (known: {', '.join(self.hsv)})")
        return self.hsv[material]


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics and the camera pose: p_table = rotation @ p_optical + translation."""

    K: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray

    @staticmethod
    def from_config(camera: CameraConfig) -> CameraModel:
        rot, trans = camera.optical_pose()
        return CameraModel(camera.intrinsics(), rot, trans)


# -- frame decoding ----------------------------------------------------------------


class FrameDecodeError(ValueError):
    """An encoded camera frame cannot be decoded or is inconsistent."""


def decode_frame(color_jpeg: bytes, depth_png: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Colour JPEG and 16-bit millimetre depth PNG -> (rgb uint8 HxWx3, depth float32 metres)."""
    color = bytes(color_jpeg) if color_jpeg is not None else b""
    depth = bytes(depth_png) if depth_png is not None else b""
    if len(color) < 4 or color[:2] != b"\xff\xd8":
        raise FrameDecodeError(f"color_jpeg: not a JPEG ({len(color)} bytes, no start-of-image marker)")
    if b"\xff\xd9" not in color[-16:]:
        raise FrameDecodeError(f"color_jpeg: truncated or corrupt JPEG ({len(color)} bytes, no end-of-image marker)")
    bgr = cv2.imdecode(np.frombuffer(color, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FrameDecodeError(f"color_jpeg: corrupt JPEG ({len(color)} bytes could not be decoded)")
    if len(depth) < 8 or depth[:8] != b"\x89PNG\r\n\x1a\n":
        raise FrameDecodeError(f"depth_png: not a PNG ({len(depth)} bytes, bad signature)")
    depth_mm = cv2.imdecode(np.frombuffer(depth, np.uint8), cv2.IMREAD_UNCHANGED)
    if depth_mm is None:
        raise FrameDecodeError(f"depth_png: corrupt PNG ({len(depth)} bytes could not be decoded)")
    if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise FrameDecodeError(
            f"depth_png: expected a single-channel 16-bit PNG (mm), got {depth_mm.dtype} with shape {depth_mm.shape}"
        )
    if depth_mm.shape != bgr.shape[:2]:
        raise FrameDecodeError(
            f"depth_png: size {depth_mm.shape[1]}x{depth_mm.shape[0]} does not match the colour image "
            f"{bgr.shape[1]}x{bgr.shape[0]} (depth must be aligned to colour)"
        )
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return rgb, depth_mm.astype(np.float32) * np.float32(1e-3)


def encode_frame(rgb: np.ndarray, depth_m: np.ndarray, jpeg_quality: int = 90) -> tuple[bytes, bytes]:
    """The inverse of :func:`decode_frame`, as the rig's logs store a frame."""
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    depth_mm = np.clip(np.round(np.asarray(depth_m, np.float64) * 1000.0), 0, 65535).astype(np.uint16)
    ok2, png = cv2.imencode(".png", depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not (ok and ok2):
        raise FrameDecodeError("encode_frame: OpenCV failed to encode the frame")
    return jpeg.tobytes(), png.tobytes()


# -- steps 1 and 2: segmentation and point cloud -------------------------------------


def segment_dlo(rgb: np.ndarray, hsv_range: HsvRange) -> np.ndarray:
    """Boolean (H, W) mask of the pixels within the DLO's HSV range."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    (h0, h1), (s0, s1), (v0, v1) = hsv_range.hue, hsv_range.sat, hsv_range.val
    if h0 <= h1:
        mask = cv2.inRange(hsv, (h0, s0, v0), (h1, s1, v1))
    else:  # red: the hue range wraps through 0
        mask = cv2.bitwise_or(cv2.inRange(hsv, (h0, s0, v0), (179, s1, v1)), cv2.inRange(hsv, (0, s0, v0), (h1, s1, v1)))
    return mask.astype(bool)


def point_cloud(
    mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, cfg: TrackerConfig
) -> np.ndarray:
    """(P, 3) table-frame points of the masked pixels, voxel-downsampled.

    Depth is the distance along the optical axis (RealSense/ROS convention),
    so a pixel (u, v) deprojects to z * K^-1 [u, v, 1].
    """
    if mask.shape != depth_m.shape:
        raise ValueError(f"point_cloud: mask shape {mask.shape} does not match depth shape {depth_m.shape}")
    idx = np.flatnonzero(mask)
    z = depth_m.ravel()[idx].astype(np.float64)
    keep = (z > cfg.depth_range_m[0]) & (z < cfg.depth_range_m[1])
    idx, z = idx[keep], z[keep]
    v, u = np.divmod(idx, mask.shape[1])
    opt = np.empty((len(z), 3))
    opt[:, 0] = (u - K[0, 2]) / K[0, 0] * z
    opt[:, 1] = (v - K[1, 2]) / K[1, 1] * z
    opt[:, 2] = z
    pts = opt @ np.asarray(R).T + np.asarray(t)
    pts = pts[(pts[:, 2] > cfg.z_range_m[0]) & (pts[:, 2] < cfg.z_range_m[1])]
    if cfg.voxel_m > 0 and len(pts) > 0:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pts = np.asarray(cloud.voxel_down_sample(cfg.voxel_m).points)
    return pts


# -- step 3: the lattice ---------------------------------------------------------------


@dataclass(frozen=True)
class FrameResult:
    """One tracked frame. ``status`` is TRACK_OK, TRACK_REINIT or TRACK_LOST."""

    shape: np.ndarray  # (n_points, 2) table xy, first point at the left gripper
    centreline: np.ndarray  # (M, 3) cross-section means
    residual_m: float  # ``residual_quantile`` of the observed points' xy distances to the fitted reference
    n_points: int  # observed points used
    status: int


@dataclass(frozen=True)
class Lattice:
    """The constant part of the tracker: rest lattice, bindings, banded system.

    Rest coordinates are (a, b, c): a along the DLO from the left end, b
    lateral, c up, the axis at b = c = 0. Node (k, i, j) sits at
    (a_k, (i-1) h, (j-1) h) and has index 9 k + 3 i + j. The ARAP energy
    sum_e ||(x_src - x_dst) - R_k(src) (X_src - X_dst)||^2 runs over the
    directed edges of the 26-neighbourhood, with one rotation per cross-section
    (a rotation cluster, as in ARAP with shared rotations): the local step is
    then 30 3x3 SVDs and both ARAP products are single small matrix products.

    Every lattice cell spans at most 13 consecutive node indices, so the
    normal equations are a band matrix (half-bandwidth 13) and a banded
    Cholesky factorises them in well under 0.1 ms. That is cheap enough to
    refactorise whenever the correspondence weights change (unmatched
    reference points get weight 0), instead of prefactorising one sparse
    matrix and pulling unmatched points towards where they already are, which
    glues occluded parts in place.
    """

    rest: np.ndarray  # (n, 3) node rest coordinates
    moments: np.ndarray  # (3M, n): rows (k, c) give sum_e e0_c (x_src - x_dst) over section k's edges
    moments_t: np.ndarray  # (n, 3M) its transpose, for the ARAP right-hand side
    binding: sp.csr_matrix  # (n_ref, n) trilinear weights of reference points
    binding_t: sp.csr_matrix
    band_u: int  # half-bandwidth
    base_band: np.ndarray  # (u+1, n) upper band of ARAP Laplacian + gripper terms
    pair_index: np.ndarray  # (n_ref*36,) flat band index of each binding product
    pair_ref: np.ndarray  # (n_ref*36,) reference point of each product
    pair_value: np.ndarray  # (n_ref*36,) product of the two trilinear weights
    end_nodes: np.ndarray  # (2, 9) node indices of the first and last cross-sections
    end_offsets: np.ndarray  # (9, 3) rest (0, b, c) offsets of one cross-section
    rest_height: np.ndarray  # (n,) node heights above the table for a flat, untwisted DLO
    data_w: float
    grip_w: float
    plane_w: float

    @property
    def n_nodes(self) -> int:
        return len(self.rest)

    def factor(self, ref_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Banded Cholesky factors (xy system, z system) for per-reference-point weights."""
        n, u = self.n_nodes, self.band_u
        data = np.bincount(self.pair_index, weights=self.pair_value * ref_weights[self.pair_ref], minlength=(u + 1) * n)
        band = self.base_band + self.data_w * data.reshape(u + 1, n)
        band_z = band.copy()
        band_z[u] += self.plane_w
        return cholesky_banded(band, check_finite=False), cholesky_banded(band_z, check_finite=False)


def make_lattice(cfg: TrackerConfig) -> Lattice:
    M, h, r, L = cfg.n_sections, cfg.lattice_half_width_m, cfg.radius_m, cfg.length_m
    da = L / (M - 1)
    k, i, j = np.meshgrid(np.arange(M), np.arange(3), np.arange(3), indexing="ij")
    rest = np.stack([k.ravel() * da, (i.ravel() - 1) * h, (j.ravel() - 1) * h], axis=1)
    n = len(rest)

    def node(kk: np.ndarray, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
        return 9 * kk + 3 * ii + jj

    # Every pair of nodes sharing a lattice cell (26-neighbourhood), both ways.
    src_l, dst_l = [], []
    ks, is_, js = k.ravel(), i.ravel(), j.ravel()
    for dk in (-1, 0, 1):
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if dk == di == dj == 0:
                    continue
                k2, i2, j2 = ks + dk, is_ + di, js + dj
                ok = (k2 >= 0) & (k2 < M) & (i2 >= 0) & (i2 < 3) & (j2 >= 0) & (j2 < 3)
                src_l.append(node(ks[ok], is_[ok], js[ok]))
                dst_l.append(node(k2[ok], i2[ok], j2[ok]))
    src = np.concatenate(src_l)
    dst = np.concatenate(dst_l)
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    n_e = len(src)
    rows = np.arange(n_e)
    incidence = sp.csr_matrix(
        (np.concatenate([np.ones(n_e), -np.ones(n_e)]), (np.concatenate([rows, rows]), np.concatenate([src, dst]))),
        shape=(n_e, n),
    )
    rest_edges = rest[src] - rest[dst]
    # Per-section moments P_k = sum_{e in k} (1_src - 1_dst) e0_e^T: the
    # covariance of section k is P_k^T x and the ARAP right-hand side
    # G^T (R e0) is sum_k P_k R_k^T.
    moments = np.zeros((M, n, 3))
    np.add.at(moments, (src // 9, src), rest_edges)
    np.add.at(moments, (src // 9, dst), -rest_edges)
    moments_cov = np.ascontiguousarray(moments.transpose(0, 2, 1).reshape(3 * M, n))

    # Reference semi-cylinder: the DLO's top half (the side the camera sees).
    a = np.linspace(0.0, L, max(2, int(round(L / cfg.ref_spacing_m)) + 1))
    phi = np.pi * (np.arange(cfg.ref_arc_samples) + 0.5) / cfg.ref_arc_samples
    aa, pp = np.meshgrid(a, phi, indexing="ij")
    ref = np.stack([aa.ravel(), r * np.cos(pp.ravel()), r * np.sin(pp.ravel())], axis=1)
    cols, vals = _trilinear_binding(ref, M, da, h, node)
    n_ref = len(ref)
    binding = sp.csr_matrix((vals.ravel(), (np.repeat(np.arange(n_ref), 8), cols.ravel())), shape=(n_ref, n))

    laplacian = (incidence.T @ incidence).tocoo()
    u = int(np.abs(laplacian.row - laplacian.col).max())
    assert int((cols.max(axis=1) - cols.min(axis=1)).max()) <= u, "lattice is not banded as assumed"
    # Upper band of B^T W B: each reference point adds w * b_a * b_b at its 8
    # nodes' 36 (a <= b) pairs; the scatter indices are fixed.
    ia, ib = np.triu_indices(8)
    ca, cb = cols[:, ia], cols[:, ib]
    lo, hi = np.minimum(ca, cb), np.maximum(ca, cb)
    pair_index = ((u + lo - hi) * n + hi).ravel()
    pair_value = (vals[:, ia] * vals[:, ib]).ravel()
    pair_ref = np.repeat(np.arange(n_ref), len(ia))
    btb_diag = np.bincount(cols.ravel(), weights=(vals**2).ravel(), minlength=n)

    end_nodes = np.stack([node(np.full(9, kk), is_[:9], js[:9]) for kk in (0, M - 1)])
    # Weights are relative to the mean ARAP diagonal, so they do not depend on
    # the lattice resolution or the number of reference points.
    scale = float(laplacian.diagonal().mean())
    data_w = cfg.data_weight * scale / float(btb_diag.mean())
    grip_w = cfg.gripper_weight * scale
    base_band = np.zeros((u + 1, n))
    upper = laplacian.row <= laplacian.col
    np.add.at(base_band, (u + laplacian.row[upper] - laplacian.col[upper], laplacian.col[upper]), laplacian.data[upper])
    base_band[u, end_nodes.ravel()] += grip_w
    return Lattice(
        rest=rest,
        moments=moments_cov,
        moments_t=np.ascontiguousarray(moments_cov.T),
        binding=binding,
        binding_t=binding.T.tocsr(),
        band_u=u,
        base_band=base_band,
        pair_index=pair_index,
        pair_ref=pair_ref,
        pair_value=pair_value,
        end_nodes=end_nodes,
        end_offsets=rest[end_nodes[0]],
        rest_height=r + rest[:, 2],
        data_w=data_w,
        grip_w=grip_w,
        plane_w=cfg.plane_weight * scale,
    )


def _trilinear_binding(
    ref: np.ndarray, M: int, da: float, h: float, node: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """(n_ref, 8) node indices and trilinear weights of each reference point."""
    fa = ref[:, 0] / da
    k0 = np.clip(np.floor(fa).astype(int), 0, M - 2)
    ta = fa - k0
    i0 = (ref[:, 1] >= 0).astype(int)  # lateral cell 0: b in [-h, 0), cell 1: [0, h]
    tb = (ref[:, 1] - (i0 - 1) * h) / h
    j0 = (ref[:, 2] >= 0).astype(int)
    tc = (ref[:, 2] - (j0 - 1) * h) / h
    cols, vals = [], []
    for dk in (0, 1):
        for di in (0, 1):
            for dj in (0, 1):
                vals.append((ta if dk else 1 - ta) * (tb if di else 1 - tb) * (tc if dj else 1 - tc))
                cols.append(node(k0 + dk, i0 + di, j0 + dj))
    return np.stack(cols, axis=1), np.stack(vals, axis=1)


def _frames_along(tangents_xy: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations with columns (tangent, lateral = z x tangent, z) for planar tangents."""
    t = np.zeros((len(tangents_xy), 3))
    t[:, :2] = tangents_xy / np.maximum(np.linalg.norm(tangents_xy, axis=1, keepdims=True), 1e-12)
    lat = np.stack([-t[:, 1], t[:, 0], np.zeros(len(t))], axis=1)
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), t.shape)
    return np.stack([t, lat, up], axis=2)


def _gripper_frame(pose: np.ndarray) -> np.ndarray:
    """At yaw 0 the grippers hold the DLO along -y (left at +y, right at -y)."""
    yaw = float(pose[2])
    return _frames_along(np.array([[math.sin(yaw), -math.cos(yaw)]]))[0]


def _polar_rotations(S: np.ndarray) -> np.ndarray:
    """Closest rotations R = V U^T of the (n, 3, 3) covariances S = U s V^T."""
    U, _, Vt = np.linalg.svd(S)
    R = np.matmul(Vt.transpose(0, 2, 1), U.transpose(0, 2, 1))
    bad = np.linalg.det(R) < 0
    if bad.any():
        U = U.copy()
        U[bad, :, 2] *= -1
        R[bad] = np.matmul(Vt[bad].transpose(0, 2, 1), U[bad].transpose(0, 2, 1))
    return R


class LatticeTracker:
    """Temporal lattice-ARAP tracker of one DLO.

    ``reset`` lays the lattice straight between the grippers (``update`` does
    so itself on its first call); ``update`` fits it to one frame's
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
        self._nodes = self._lay_along(self._straight_guess(left_pose, right_pose))
        self._last_shape = None
        self._last_poses = (
            np.asarray(left_pose, np.float64).copy(),
            np.asarray(right_pose, np.float64).copy(),
        )
        self._need_reinit = False

    def _straight_guess(self, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray:
        r = self.cfg.radius_m
        return np.array([[left_pose[0], left_pose[1], r], [right_pose[0], right_pose[1], r]], dtype=np.float64)

    def _lay_along(self, curve: np.ndarray) -> np.ndarray:
        """Nodes on a (K, 3) guess curve, rest arc length scaled to the curve's length."""
        lat = self.lattice
        M = self.cfg.n_sections
        centres = resample_polyline(curve, M)
        tangents = np.gradient(centres[:, :2], axis=0)
        frames = _frames_along(tangents)  # (M, 3, 3)
        k = np.repeat(np.arange(M), 9)
        offs = lat.rest.copy()
        offs[:, 0] = 0.0
        return centres[k] + np.einsum("nij,nj->ni", frames[k], offs)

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
        targets = self._gripper_targets(left_pose, right_pose)
        status = TRACK_OK
        if self._need_reinit:
            nodes, residual = self._reinit_fit(points, tree, targets, left_pose, right_pose)
            status = TRACK_REINIT
        else:
            nodes, residual = self._fit(self._predict(left_pose, right_pose), points, tree, targets)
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
        centreline = nodes.reshape(cfg.n_sections, 9, 3).mean(axis=1)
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
        centre = self._nodes.reshape(self.cfg.n_sections, 9, 3).mean(axis=1)
        if self._last_poses is not None:
            w = np.linspace(0.0, 1.0, len(centre))[:, None]
            d_left = np.array([*(left_pose[:2] - self._last_poses[0][:2]), 0.0])
            d_right = np.array([*(right_pose[:2] - self._last_poses[1][:2]), 0.0])
            centre = centre + (1 - w) * d_left + w * d_right
        return self._lay_along(centre)

    def _lost(self, left_pose: np.ndarray, right_pose: np.ndarray, n_points: int, residual: float) -> FrameResult:
        """No usable measurement: hold the last good shape (or the straight guess)."""
        cfg = self.cfg
        if self._last_shape is not None:
            shape = self._last_shape.copy()
        else:
            shape = resample_polyline(self._straight_guess(left_pose, right_pose)[:, :2], cfg.n_points)
        assert self._nodes is not None
        centre = self._nodes.reshape(cfg.n_sections, 9, 3).mean(axis=1)
        return FrameResult(shape, centre, residual, n_points, TRACK_LOST)

    def _reinit_fit(
        self, points: np.ndarray, tree: cKDTree, targets: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray
    ) -> tuple[np.ndarray, float]:
        guess = self._geodesic_guess(points, left_pose, right_pose)
        if guess is None:
            guess = self._straight_guess(left_pose, right_pose)
        # A fresh lattice needs more iterations than a carried one.
        return self._fit(self._lay_along(guess), points, tree, targets, 3 * self.cfg.iterations)

    def _gripper_targets(self, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray:
        """(2, 9, 3) positions of the end cross-sections' nodes held by the grippers."""
        lat, r = self.lattice, self.cfg.radius_m
        out = np.empty((2, 9, 3))
        for e, pose in enumerate((left_pose, right_pose)):
            centre = np.array([pose[0], pose[1], r])
            out[e] = centre + lat.end_offsets @ _gripper_frame(pose).T
        return out

    def _fit(
        self, nodes: np.ndarray, points: np.ndarray, tree: cKDTree, grip_targets: np.ndarray, iterations: int | None = None
    ) -> tuple[np.ndarray, float]:
        """Local/global ARAP iterations with correspondences refreshed each time."""
        cfg, lat = self.cfg, self.lattice
        x = nodes.copy()
        fixed_rhs = np.zeros_like(x)
        fixed_rhs[lat.end_nodes.ravel()] = lat.grip_w * grip_targets.reshape(-1, 3)
        fixed_rhs[:, 2] += lat.plane_w * lat.rest_height
        factors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        for _ in range(cfg.iterations if iterations is None else iterations):
            target, weight = self._correspondence_targets(lat.binding @ x, points, tree)
            # Local step: best rotation per cross-section.
            rot = _polar_rotations((lat.moments @ x).reshape(-1, 3, 3))
            # Global step: the banded normal equations with this iteration's weights.
            rhs = lat.moments_t @ rot.transpose(0, 2, 1).reshape(-1, 3)
            rhs += lat.data_w * (lat.binding_t @ (weight[:, None] * target)) + fixed_rhs
            if factors is None or not np.array_equal(weight, factors[0]):
                factors = (weight, *lat.factor(weight))
            _, chol_xy, chol_z = factors
            new = np.empty_like(x)
            new[:, :2] = cho_solve_banded((chol_xy, False), rhs[:, :2], check_finite=False)
            new[:, 2] = cho_solve_banded((chol_z, False), rhs[:, 2], check_finite=False)
            moved = float(np.abs(new - x).max())
            x = new
            if moved < cfg.converge_m:
                break
        # In the table plane: depth noise moves points mostly along the view
        # axis, which says nothing about the fit of the (z-dropped) shape.
        # A high quantile rather than the mean: a wrong fit usually leaves one
        # part of the DLO unexplained, which a mean over all points dilutes.
        d, _ = cKDTree((lat.binding @ x)[:, :2]).query(points[:, :2])
        residual = float(np.quantile(d, cfg.residual_quantile))
        return x, residual

    def _correspondence_targets(self, ref: np.ndarray, points: np.ndarray, tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
        """Per reference point: the mean of its nearest observed point and the observed
        points that chose it, and a weight (1 matched, 0 not: occluded parts follow ARAP)."""
        dmax = self.cfg.match_max_m
        n_ref = len(ref)
        d1, j1 = tree.query(ref, distance_upper_bound=dmax)
        ok1 = np.isfinite(d1)
        d2, i2 = cKDTree(ref).query(points, distance_upper_bound=dmax)
        ok2 = np.isfinite(d2)
        count = ok1.astype(np.float64) + np.bincount(i2[ok2], minlength=n_ref)
        acc = np.zeros_like(ref)
        acc[ok1] = points[j1[ok1]]
        for c in range(3):
            acc[:, c] += np.bincount(i2[ok2], weights=points[ok2, c], minlength=n_ref)
        matched = count > 0
        target = ref.copy()
        target[matched] = acc[matched] / count[matched, None]
        return target, matched.astype(np.float64)


def make_tracker(cfg: TrackerConfig) -> LatticeTracker:
    return LatticeTracker(cfg)


class OnlineTracker:
    """The per-frame chain for the robot loop: (rgb, depth) + gripper poses -> shape.

    Used by ``evaluate_robot`` (paper Fig. 2: camera -> DLO tracking -> policy).
    """

    def __init__(self, cfg: TrackerConfig, material: str, camera: CameraModel) -> None:
        self.cfg = cfg
        self.hsv = cfg.hsv_for(material)
        self.camera = camera
        self.tracker = LatticeTracker(cfg)
        self.last: FrameResult | None = None

    def reset(self, left_pose: np.ndarray, right_pose: np.ndarray) -> None:
        self.tracker.reset(left_pose, right_pose)

    def update(self, rgb: np.ndarray, depth_m: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray:
        cam = self.camera
        points = point_cloud(segment_dlo(rgb, self.hsv), depth_m, cam.K, cam.rotation, cam.translation, self.cfg)
        self.last = self.tracker.update(points, left_pose, right_pose)
        return self.last.shape


def make_online_tracker(cfg: TrackerConfig, material: str, camera: CameraConfig) -> OnlineTracker:
    return OnlineTracker(cfg, material, CameraModel.from_config(camera))


# -- episodes ---------------------------------------------------------------------------


def track_frames(
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    poses: Iterable[tuple[np.ndarray, np.ndarray]],
    camera: CameraModel,
    cfg: TrackerConfig,
    material: str,
    tracker: LatticeTracker | None = None,
) -> list[FrameResult]:
    """Raw per-frame results of an episode (before :func:`postprocess`)."""
    hsv = cfg.hsv_for(material)
    # A fresh tracker starts straight between the first frame's grippers; a
    # given one carries on from its state (e.g. across back-to-back episodes).
    tracker = tracker if tracker is not None else LatticeTracker(cfg)
    results: list[FrameResult] = []
    for (rgb, depth), (left, right) in zip(frames, poses, strict=True):
        pts = point_cloud(segment_dlo(rgb, hsv), depth, camera.K, camera.rotation, camera.translation, cfg)
        results.append(tracker.update(pts, left, right))
    return results


def track_sequence(
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    poses: Iterable[tuple[np.ndarray, np.ndarray]],
    camera: CameraModel,
    cfg: TrackerConfig,
    material: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Track an episode: (shapes (T, n_points, 2), quality (T,) int8)."""
    results = track_frames(frames, poses, camera, cfg, material)
    if not results:
        return np.zeros((0, cfg.n_points, 2)), np.zeros(0, np.int8)
    shapes = np.stack([r.shape for r in results])
    status = np.array([r.status for r in results], dtype=np.int8)
    return postprocess(shapes, status, cfg)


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
    missing = ~usable
    t = 0
    while t < T:
        if not missing[t]:
            t += 1
            continue
        end = t
        while end < T and missing[end]:
            end += 1
        if t > 0 and end < T and end - t <= cfg.max_gap_frames:
            w = (np.arange(t, end) - (t - 1)) / (end - (t - 1))
            shapes[t:end] = (1 - w)[:, None, None] * shapes[t - 1] + w[:, None, None] * shapes[end]
            quality[t:end] = TRACK_FILLED
        else:
            shapes[t:end] = shapes[t - 1] if t > 0 else shapes[end]
            quality[t:end] = TRACK_LOST
        t = end
    if cfg.smoothing_frames > 1:
        shapes = _smooth_runs(shapes, quality != TRACK_LOST, cfg.smoothing_frames)
    return shapes, quality


def _smooth_runs(shapes: np.ndarray, keep: np.ndarray, window: int) -> np.ndarray:
    out = shapes.copy()
    half = window // 2
    T = len(shapes)
    t = 0
    while t < T:
        if not keep[t]:
            t += 1
            continue
        end = t
        while end < T and keep[end]:
            end += 1
        run = shapes[t:end]
        for n in range(len(run)):
            out[t + n] = run[max(0, n - half) : n + half + 1].mean(axis=0)
        t = end
    return out


# -- evaluation against the sim's ground truth ----------------------------------------------


@dataclass(frozen=True)
class SimSequence:
    """Encoded frames as ingest delivers them, with measured poses and ground truth."""

    color_jpeg: list[bytes]
    depth_png: list[bytes]
    left_poses: np.ndarray  # (T, 3)
    right_poses: np.ndarray  # (T, 3)
    gt_shapes: np.ndarray  # (T, N, 2)

    def __len__(self) -> int:
        return len(self.color_jpeg)

    def frames(self) -> Iterable[tuple[np.ndarray, np.ndarray]]:
        return (decode_frame(c, d) for c, d in zip(self.color_jpeg, self.depth_png, strict=True))

    def poses(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return list(zip(self.left_poses, self.right_poses, strict=True))


def record_sim_sequence(
    rig: SimRig,
    waypoints: Sequence[tuple[np.ndarray, np.ndarray, float | None]],
    frame_period_s: float = 0.1,
    settle_s: float = 0.5,
    jpeg_quality: int = 90,
    depth_noise_m: float = 0.0,
    seed: int = 0,
) -> SimSequence:
    """Drive ``rig`` through (left, right, duration_s or None) waypoints, one frame per period.

    Each waypoint runs for its trajectory's duration (the controller's timing
    law when None) plus ``settle_s``. Gaussian depth noise is added as the
    collect stage does. The first frame is the rig's state before any motion.
    """
    n_steps = max(1, int(round(frame_period_s / rig.timestep_s)))
    jpegs, pngs, lefts, rights, gts = [], [], [], [], []
    rng = np.random.default_rng(seed)

    def grab() -> None:
        rgb, depth = rig.sim.render_rgbd()
        if depth_noise_m > 0:
            depth = depth + rng.normal(0.0, depth_noise_m, depth.shape).astype(np.float32)
        c, d = encode_frame(rgb, depth, jpeg_quality)
        left, right = rig.measured_poses()
        jpegs.append(c)
        pngs.append(d)
        lefts.append(left)
        rights.append(right)
        gts.append(rig.sim.shape())

    grab()
    for left, right, duration in waypoints:
        dur = rig.send_desired(np.asarray(left), np.asarray(right), None if duration is None else (duration, duration))
        for _ in range(int(math.ceil((dur + settle_s) / frame_period_s))):
            rig.advance(n_steps)
            grab()
    return SimSequence(jpegs, pngs, np.array(lefts), np.array(rights), np.array(gts))


def tracking_errors(shapes: np.ndarray, gt_shapes: np.ndarray) -> dict[str, float]:
    """Per-point Euclidean error statistics in millimetres."""
    err = np.linalg.norm(np.asarray(shapes) - np.asarray(gt_shapes), axis=-1).ravel() * 1000.0
    return {
        "mean_mm": float(err.mean()),
        "p95_mm": float(np.percentile(err, 95)),
        "max_mm": float(err.max()),
    }
