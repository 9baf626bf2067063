"""The controller stack of the paper's Fig. 2, in task space.

* :class:`CubicTrajectory` - the trajectory generator: per-axis cubic
  interpolation from the current pose *and velocity* to the desired pose
  (zero final velocity) over a duration given by a distance-dependent timing
  law. A new target restarts it from the current pose and velocity.
* :class:`PdVelocityController` - the 50 Hz PD velocity controller that tracks
  the generated trajectory, with velocity limits.
* Task-space limits replace the arm's HQP inverse kinematics: the integrated
  pose is clipped to the safe workspace, and velocities to their limits. The
  paper's HQP additionally enforces joint position/velocity and elbow limits,
  which a 3-DoF task-space model of each gripper does not have.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.config import check_range
from pipeline.core.workspace import Workspace


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float = 50.0
    kp: float = 4.0
    kd: float = 0.2
    max_speed_mps: float = 0.15
    max_yaw_rate_rps: float = 0.8
    min_duration_s: float = 1.0
    nominal_speed_mps: float = 0.02
    nominal_yaw_rate_rps: float = 0.12

    def validate(self, prefix: str) -> None:
        check_range(self.rate_hz, f"{prefix}.rate_hz", lo=1.0, hi=1000.0)
        check_range(self.kp, f"{prefix}.kp", lo=0.0)
        check_range(self.kd, f"{prefix}.kd", lo=0.0)
        check_range(self.max_speed_mps, f"{prefix}.max_speed_mps", lo=1e-3)
        check_range(self.max_yaw_rate_rps, f"{prefix}.max_yaw_rate_rps", lo=1e-3)
        check_range(self.min_duration_s, f"{prefix}.min_duration_s", lo=0.05)
        check_range(self.nominal_speed_mps, f"{prefix}.nominal_speed_mps", lo=1e-3)
        check_range(self.nominal_yaw_rate_rps, f"{prefix}.nominal_yaw_rate_rps", lo=1e-3)

    def duration_s(self, start: np.ndarray, goal: np.ndarray) -> float:
        """Timing law: the slower of translation and rotation at nominal rates."""
        dist = float(np.linalg.norm(goal[:2] - start[:2]))
        dyaw = float(abs(goal[2] - start[2]))
        return max(self.min_duration_s, dist / self.nominal_speed_mps, dyaw / self.nominal_yaw_rate_rps)


class CubicTrajectory:
    """p(t) = a0 + a1 t + a2 t^2 + a3 t^3 with p(0)=p0, p'(0)=v0, p(T)=p1, p'(T)=0."""

    def __init__(self, p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, t0_s: float, duration_s: float) -> None:
        T = max(duration_s, 1e-6)
        p0 = np.asarray(p0, dtype=np.float64)
        v0 = np.asarray(v0, dtype=np.float64)
        p1 = np.asarray(p1, dtype=np.float64)
        self.t0_s, self.duration_s, self.goal = t0_s, T, p1
        d = p1 - p0
        self._a = (p0, v0, (3 * d - 2 * v0 * T) / T**2, (-2 * d + v0 * T) / T**3)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference pose and velocity at absolute time ``t_s``."""
        tau = min(max(t_s - self.t0_s, 0.0), self.duration_s)
        a0, a1, a2, a3 = self._a
        pos = a0 + a1 * tau + a2 * tau**2 + a3 * tau**3
        vel = a1 + 2 * a2 * tau + 3 * a3 * tau**2
        if t_s - self.t0_s >= self.duration_s:
            return self.goal.copy(), np.zeros_like(pos)
        return pos, vel

    def done(self, t_s: float) -> bool:
        return t_s - self.t0_s >= self.duration_s


class ArmController:
    """Trajectory generator + PD velocity controller for one gripper.

    ``update`` returns the velocity command; the caller integrates it (the
    robot). The desired pose is clipped to the safe workspace on arrival.
    """

    def __init__(self, cfg: ControlConfig, workspace: Workspace, side: str, pose: np.ndarray) -> None:
        self.cfg, self.workspace, self.side = cfg, workspace, side
        self.pose = np.asarray(pose, dtype=np.float64).copy()
        self.velocity = np.zeros(3)
        self.desired = self.pose.copy()
        self.trajectory: CubicTrajectory | None = None
        self._last_error = np.zeros(3)

    def set_target(self, desired: np.ndarray, t_s: float, duration_s: float | None = None) -> float:
        """Start a new trajectory from the current pose and velocity; returns its duration."""
        self.desired = self.workspace.clip_pose(np.asarray(desired, dtype=np.float64), self.side)
        T = self.cfg.duration_s(self.pose, self.desired) if duration_s is None else duration_s
        self.trajectory = CubicTrajectory(self.pose, self.velocity, self.desired, t_s, T)
        return T

    def update(self, t_s: float) -> np.ndarray:
        """One controller tick: velocity command (vx, vy, yaw rate) within limits."""
        if self.trajectory is None:
            ref_p, ref_v = self.desired, np.zeros(3)
        else:
            ref_p, ref_v = self.trajectory.sample(t_s)
        error = ref_p - self.pose
        dt = 1.0 / self.cfg.rate_hz
        cmd = ref_v + self.cfg.kp * error + self.cfg.kd * (error - self._last_error) / dt
        self._last_error = error
        speed = np.linalg.norm(cmd[:2])
        if speed > self.cfg.max_speed_mps:
            cmd[:2] *= self.cfg.max_speed_mps / speed
        cmd[2] = np.clip(cmd[2], -self.cfg.max_yaw_rate_rps, self.cfg.max_yaw_rate_rps)
        return cmd

    def integrate(self, cmd: np.ndarray) -> np.ndarray:
        """The robot's side: apply the velocity for one tick within the workspace."""
        dt = 1.0 / self.cfg.rate_hz
        new = self.workspace.clip_pose(self.pose + cmd * dt, self.side)
        self.velocity = (new - self.pose) / dt
        self.pose = new
        return new

    def motion_done(self, t_s: float, pos_tol_m: float = 1e-3, yaw_tol: float = 1e-2) -> bool:
        at_goal = np.linalg.norm(self.pose[:2] - self.desired[:2]) < pos_tol_m and abs(self.pose[2] - self.desired[2]) < yaw_tol
        return (self.trajectory is None or self.trajectory.done(t_s)) and bool(at_goal)
