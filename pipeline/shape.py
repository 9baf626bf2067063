"""DLO shape helpers shared by the sim, tracking, augmentation and evaluation.

A *shape* is the paper's state q in R^{18x2}: the DLO centreline resampled at
N points evenly spaced by arc length, in the table's xy plane (§IV-A).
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
    shape = np.asarray(shape, dtype=np.float64).reshape(-1, 2)
    a, b = shape[0], shape[-1]
    chord = b - a
    length = np.linalg.norm(chord)
    if length < 1e-9:
        return 0.0
    # Walking from +y (left) to -y (right), the normal (chord_y, -chord_x)
    # points to +x when the chord is along -y.
    normal = np.array([-chord[1], chord[0]]) / length
    normal = -normal if normal[0] < 0 else normal
    return float(np.mean((shape - a) @ normal))


def curvature_class(shape: np.ndarray, straight_tol_m: float) -> str:
    """``straight`` | ``convex`` | ``concave`` from :func:`signed_bow`."""
    bow = signed_bow(shape)
    if abs(bow) < straight_tol_m:
        return "straight"
    return "convex" if bow > 0 else "concave"
