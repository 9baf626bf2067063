"""Shape-servoing baseline: Berenson's diminishing-rigidity Jacobian (paper §IV-A).

D. Berenson, "Manipulation of deformable objects without modeling and
simulating deformation", IROS 2013. For DLO point i and gripper g in the
plane, the diminishing-rigidity Jacobian maps the gripper's twist
``(v_x, v_y, omega)`` to the point's velocity::

    J_ig = exp(-k d_ig) [[1, 0, -(y_i - y_g)],
                         [0, 1,   x_i - x_g ]]

where ``d_ig`` is the geodesic distance along the DLO (arc length of the
current shape) from point i to the end that gripper g holds (the left one
holds the first point, the right one the last). Stacking both grippers for
the 18 points gives J (36 x 6, columns ``[v_xl, v_yl, w_l, v_xr, v_yr,
w_r]``). The gripper twists are the damped least-squares solution

    u = gain * (J^T J + damping^2 I)^-1 J^T (q^d - q^c),

saturated per gripper at ``max_speed_mps`` / ``max_yaw_rate_rps``,
integrated over one policy period (``1 / evaluate.policy_rate_hz``) from the
measured poses. Berenson's stretching constraint and the safe workspace are
the command layer's (:mod:`pipeline.rig.command`), which every policy's
actions pass: the servo has no private limit.

Units: ``k`` is per metre, as ``d`` is in metres. The paper uses ``k = 1``
after a non-exhaustive tuning, but with d in metres exp(-1 * 0.55) = 0.58 at
the far end of our 0.55 m rope, so k = 1 models a nearly rigid rope (on the
soft rope k = 10 /m gave 0.050 m instead of 0.084 m on the same sequence).
``k`` and ``gain`` are therefore tuned on the grid ``tuning`` over training
goals only (:mod:`pipeline.evaluation.tuning`, ``stages/tune_baseline.py``); the
values of this section are the defaults when no selection is given. The
other values were set once from the geometry (never tuned on test shapes).

This module is the math and its config; :func:`servo_step` is one policy
period of it. :class:`pipeline.evaluation.policies.DiminishingRigidityPolicy`
wraps it with the RL policy's call signature (batch of 78-D observations ->
batch of 6-D desired poses), so the same evaluation loop, controller and
limits serve both.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipeline.core.config import check, check_range


@dataclass(frozen=True)
class BaselineGrid:
    """``baseline.tuning``: the (k, gain) grid tuned on selection goals (every pair is evaluated).

    Selection goals are the validation episodes' where ingest wrote a
    validation split, else the training episodes' (never test goals:
    :func:`pipeline.evaluation.protocol.selection_split`).

    k spans a rope that bends within ~3 cm (30 /m) to a nearly rigid one
    (1 /m, the paper's value in our units); the gain halves or doubles the
    default rate of correction."""

    k_per_m: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0)
    gain: tuple[float, ...] = (0.5, 1.0, 2.0)

    def validate(self, prefix: str) -> None:
        for name, hi in (("k_per_m", 100.0), ("gain", 100.0)):
            values = getattr(self, name)
            check(len(values) > 0, f"{prefix}.{name}", "must list at least one value")
            check(len(set(values)) == len(values), f"{prefix}.{name}", f"lists a value twice: {list(values)}")
            for i, v in enumerate(values):
                check_range(v, f"{prefix}.{name}[{i}]", lo=0.0, hi=hi)

    def points(self) -> list[tuple[float, float]]:
        """Every (k, gain) pair, k-major, in the order listed."""
        return [(k, g) for k in self.k_per_m for g in self.gain]


@dataclass(frozen=True)
class BaselineConfig:
    """The ``baseline`` section of params.yaml."""

    k: float = 1.0  # diminishing-rigidity constant (1/m) without a selection; paper: k = 1
    gain: float = 1.0  # servo gain (1/s): fraction of the shape error corrected per second
    damping: float = 0.05  # damped least-squares lambda (m): regularises the near-collinear translation columns
    max_speed_mps: float = 0.05  # per-gripper translational speed limit of the servo command
    max_yaw_rate_rps: float = 0.3  # per-gripper yaw-rate limit of the servo command
    tuning: BaselineGrid = BaselineGrid()  # the grid stages/tune_baseline.py tunes k and gain on, over selection goals

    def with_gains(self, k: float, gain: float) -> BaselineConfig:
        """This config with another (k, gain), e.g. a grid point or the selected one."""
        return replace(self, k=float(k), gain=float(gain))

    def validate(self, prefix: str) -> None:
        check_range(self.k, f"{prefix}.k", lo=0.0, hi=100.0)
        check_range(self.gain, f"{prefix}.gain", lo=0.0, hi=100.0)
        check_range(self.damping, f"{prefix}.damping", lo=0.0, hi=10.0)
        check_range(self.max_speed_mps, f"{prefix}.max_speed_mps", lo=1e-4, hi=10.0)
        check_range(self.max_yaw_rate_rps, f"{prefix}.max_yaw_rate_rps", lo=1e-4, hi=100.0)


def geodesic_distances(shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length from each point to the left end (point 0) and to the right end (last point)."""
    q = np.asarray(shape, dtype=np.float64).reshape(-1, 2)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    return s, s[-1] - s


def gripper_jacobian(shape: np.ndarray, gripper_xy: np.ndarray, d: np.ndarray, k: float) -> np.ndarray:
    """(2N, 3) J of one gripper: rows ``[x0, y0, x1, y1, ...]``, columns ``(v_x, v_y, omega)``."""
    q = np.asarray(shape, dtype=np.float64).reshape(-1, 2)
    w = np.exp(-k * d)
    rel = q - np.asarray(gripper_xy, dtype=np.float64)[:2]
    J = np.zeros((2 * len(q), 3))
    J[0::2, 0] = w
    J[1::2, 1] = w
    J[0::2, 2] = -w * rel[:, 1]
    J[1::2, 2] = w * rel[:, 0]
    return J


def diminishing_rigidity_jacobian(shape: np.ndarray, left: np.ndarray, right: np.ndarray, k: float) -> np.ndarray:
    """Stacked (36, 6) Jacobian, columns ``[v_xl, v_yl, w_l, v_xr, v_yr, w_r]``."""
    d_left, d_right = geodesic_distances(shape)
    return np.hstack([gripper_jacobian(shape, left, d_left, k), gripper_jacobian(shape, right, d_right, k)])


def servo_twists(goal: np.ndarray, shape: np.ndarray, left: np.ndarray, right: np.ndarray, cfg: BaselineConfig) -> np.ndarray:
    """Saturated damped least-squares twists (6,) ``[v_xl, v_yl, w_l, v_xr, v_yr, w_r]``."""
    J = diminishing_rigidity_jacobian(shape, left, right, cfg.k)
    error = (np.asarray(goal, dtype=np.float64) - np.asarray(shape, dtype=np.float64)).reshape(-1)
    u = cfg.gain * np.linalg.solve(J.T @ J + cfg.damping**2 * np.eye(6), J.T @ error)
    for g in (0, 3):
        speed = float(np.linalg.norm(u[g : g + 2]))
        if speed > cfg.max_speed_mps:
            u[g : g + 2] *= cfg.max_speed_mps / speed
        u[g + 2] = np.clip(u[g + 2], -cfg.max_yaw_rate_rps, cfg.max_yaw_rate_rps)
    return u


def servo_step(
    goal: np.ndarray, shape: np.ndarray, left: np.ndarray, right: np.ndarray, cfg: BaselineConfig, period_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The servo's next gripper poses: the twists integrated over one policy period from the
    measured poses (the command layer limits them, as every policy's)."""
    u = servo_twists(goal, shape, left, right, cfg)
    return left + u[:3] * period_s, right + u[3:] * period_s
