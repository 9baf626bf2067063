"""DLO shape helpers shared by the sim, tracking, augmentation and evaluation.

A *shape* is the paper's state q in R^{18x2}: the DLO centreline resampled at
N points evenly spaced by arc length, in the table's xy plane (§IV-A).
Classes: :func:`curvature_class` (the sign of the mean bow, used by
collection's bookkeeping) and :func:`shape_class` (the test protocol's:
straight only when near the chord everywhere, S-shapes apart).
"""

from __future__ import annotations

import numpy as np

N_POINTS = 18


def resample_polyline(points: np.ndarray, n: int = N_POINTS) -> np.ndarray:
    """Resample a polyline (K, D) at ``n`` points evenly spaced by arc length."""
    points = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(points[:1], n, axis=0)
    targets = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(targets, s, points[:, d]) for d in range(points.shape[1])], axis=1)


def polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.asarray(points), axis=0), axis=1).sum())


def rmse(goal: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Eq. (2) without the sign: sqrt(mean_j ||q_j^d - q_j^c||^2), over the last two axes."""
    goal = np.asarray(goal).reshape(*np.shape(goal)[:-1], -1, 2) if np.shape(goal)[-1] != 2 else np.asarray(goal)
    shape = np.asarray(shape).reshape(*np.shape(shape)[:-1], -1, 2) if np.shape(shape)[-1] != 2 else np.asarray(shape)
    return np.sqrt(np.mean(np.sum((goal - shape) ** 2, axis=-1), axis=-1))


def signed_bow(shape: np.ndarray) -> float:
    """Signed mean deviation (m) of the shape from the chord between its ends.

    Positive means the DLO bows towards +x (away from the robot), which we call
    *convex*; negative is *concave*. The sign follows the chord's left normal
    when walking from the left gripper (first point) to the right one.
    """
    return float(np.mean(chord_deviations(shape)))


def curvature_class(shape: np.ndarray, straight_tol_m: float) -> str:
    """``straight`` | ``convex`` | ``concave`` from :func:`signed_bow`."""
    bow = signed_bow(shape)
    if abs(bow) < straight_tol_m:
        return "straight"
    return "convex" if bow > 0 else "concave"


def chord_deviations(shape: np.ndarray) -> np.ndarray:
    """Signed distance (m) of every point from the chord between the shape's ends.

    Same sign convention as :func:`signed_bow` (positive towards +x, *convex*),
    whose value is the mean of these."""
    shape = np.asarray(shape, dtype=np.float64).reshape(-1, 2)
    a, b = shape[0], shape[-1]
    chord = b - a
    length = np.linalg.norm(chord)
    if length < 1e-9:
        return np.zeros(len(shape))
    # Walking from +y (left) to -y (right), the normal (chord_y, -chord_x)
    # points to +x when the chord is along -y.
    normal = np.array([-chord[1], chord[0]]) / length
    normal = -normal if normal[0] < 0 else normal
    # Written out, not `@`: a BLAS matrix-vector product picks its kernel by CPU
    # (OpenBLAS's coretype), and the kernels differ in the last digit.
    d = shape - a
    return d[:, 0] * normal[0] + d[:, 1] * normal[1]


S_SHAPE_RATIO = 0.25  # the smaller excursion of an S is at least this share of the larger


def chord_excursions(shape: np.ndarray) -> tuple[float, float]:
    """How far (m, >= 0) the shape leaves its chord towards +x (convex side) and towards -x."""
    dev = chord_deviations(shape)
    return float(max(dev.max(), 0.0)), float(max(-dev.min(), 0.0))


def shape_class(shape: np.ndarray, straight_tol_m: float, s_ratio: float = S_SHAPE_RATIO, sag_m: float = 0.0) -> str:
    """``straight`` | ``convex`` | ``concave`` | ``s_shape`` from the excursions from the chord.

    *Straight* means as near the chord as the rig can make it: every point
    within ``sag_m + straight_tol_m`` of it, where ``sag_m`` is the sag the
    stretch limit leaves (a 0.55 m rope between grippers at most 0.545 m
    apart is never within 1 cm of its chord; ``evaluate.straight_sag_m``). A
    mean signed bow near zero is not enough: an S has one. An *S-shape* leaves the chord to both sides, the smaller
    excursion at least ``straight_tol_m`` and at least ``s_ratio`` of the
    larger: neither convex nor concave. Otherwise the larger excursion names
    it, +x convex and -x concave (as :func:`signed_bow`); a bow with a small
    reverse hook at a gripper (a yawed end) keeps its bow's class.
    """
    above, below = chord_excursions(shape)
    if max(above, below) < sag_m + straight_tol_m:
        return "straight"
    if min(above, below) >= max(straight_tol_m, s_ratio * max(above, below)):
        return "s_shape"
    return "convex" if above > below else "concave"
