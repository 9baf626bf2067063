"""Step 3 of DLO tracking (paper §III-A; Shetab-Bushehri et al. 2022): the lattice and its ARAP fit.

A 3x3xM lattice around a reference semi-cylinder (the DLO's top half at
rest: straight, its length and radius). Reference points are bound to the
lattice by trilinear weights (:func:`make_lattice`). :func:`fit_lattice`
alternates nearest-neighbour correspondences (both ways, pairs farther than
``match_max_m`` rejected, unmatched reference points left to ARAP) with
as-rigid-as-possible local/global steps on the lattice. The global system is
banded (see :class:`Lattice`) and refactorised per iteration in
microseconds. The two end cross-sections are pulled to the measured gripper
poses (position and yaw, :func:`gripper_targets`), which anchors the ends
the gripper boxes hide; a weak prior keeps the lattice lying on the table.

Stateless: the temporal tracker that carries a lattice from frame to frame
is :mod:`pipeline.tracking.tracker`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_solve_banded, cholesky_banded
from scipy.spatial import cKDTree

from pipeline.core.shape import resample_polyline
from pipeline.tracking.config import TrackerConfig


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

    @property
    def n_sections(self) -> int:
        return len(self.rest) // 9

    def centreline(self, nodes: np.ndarray) -> np.ndarray:
        """(M, 3) cross-section means of deformed ``nodes`` (n, 3)."""
        return nodes.reshape(self.n_sections, 9, 3).mean(axis=1)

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


def lay_along(lat: Lattice, curve: np.ndarray) -> np.ndarray:
    """Nodes on a (K, 3) guess curve, rest arc length scaled to the curve's length."""
    M = lat.n_sections
    centres = resample_polyline(curve, M)
    tangents = np.gradient(centres[:, :2], axis=0)
    frames = _frames_along(tangents)  # (M, 3, 3)
    k = np.repeat(np.arange(M), 9)
    offs = lat.rest.copy()
    offs[:, 0] = 0.0
    return centres[k] + np.einsum("nij,nj->ni", frames[k], offs)


def gripper_targets(lat: Lattice, left_pose: np.ndarray, right_pose: np.ndarray, radius_m: float) -> np.ndarray:
    """(2, 9, 3) positions of the end cross-sections' nodes held by the grippers."""
    out = np.empty((2, 9, 3))
    for e, pose in enumerate((left_pose, right_pose)):
        centre = np.array([pose[0], pose[1], radius_m])
        out[e] = centre + lat.end_offsets @ _gripper_frame(pose).T
    return out


def fit_lattice(
    lat: Lattice,
    cfg: TrackerConfig,
    nodes: np.ndarray,
    points: np.ndarray,
    tree: cKDTree,
    grip_targets: np.ndarray,
    iterations: int,
) -> tuple[np.ndarray, float]:
    """Local/global ARAP iterations with correspondences refreshed each time: (nodes, residual_m).

    ``tree`` is the cKDTree of ``points`` (the caller builds it once per
    frame); ``grip_targets`` come from :func:`gripper_targets`.
    """
    x = nodes.copy()
    fixed_rhs = np.zeros_like(x)
    fixed_rhs[lat.end_nodes.ravel()] = lat.grip_w * grip_targets.reshape(-1, 3)
    fixed_rhs[:, 2] += lat.plane_w * lat.rest_height
    factors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    for _ in range(iterations):
        target, weight = _correspondence_targets(lat.binding @ x, points, tree, cfg.match_max_m)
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


def _correspondence_targets(ref: np.ndarray, points: np.ndarray, tree: cKDTree, dmax: float) -> tuple[np.ndarray, np.ndarray]:
    """Per reference point: the mean of its nearest observed point and the observed
    points that chose it, and a weight (1 matched, 0 not: occluded parts follow ARAP)."""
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
