"""The controller stack of the paper's Fig. 2, in task space.

* The motion law (:meth:`ArmController.update`): a rate-limited reference.
  Each 50 Hz tick moves the reference pose straight towards the desired pose
  by at most ``nominal_speed_mps`` / ``nominal_yaw_rate_rps`` times the tick
  (both axes scaled together, so that translation and yaw arrive at the same
  time). A new target changes where the reference goes, never how fast: the
  reference keeps its place and speed. A target sent once and the same target
  sent as a series of steps along the way therefore arrive at the same time,
  and a policy gains nothing by aiming near (docs/rig.md, "Motion law"). The
  law it replaces restarted a cubic at every target over a distance-dependent
  duration, which made short steps faster than one far target.
* :class:`ArmController` - the reference and the 50 Hz PD velocity controller
  that tracks it, with velocity limits.
* Task-space limits replace the arm's HQP inverse kinematics: the integrated
  pose is clipped to the safe workspace, and velocities to their limits. The
  paper's HQP additionally enforces joint position/velocity and elbow limits,
  which a 3-DoF task-space model of each gripper does not have. Every command
  of every policy passes the command layer first
  (:mod:`pipeline.rig.command`: workspace and stretch limit).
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
    nominal_speed_mps: float = 0.02
    nominal_yaw_rate_rps: float = 0.12

    def validate(self, prefix: str) -> None:
        check_range(self.rate_hz, f"{prefix}.rate_hz", lo=1.0, hi=1000.0)
        check_range(self.kp, f"{prefix}.kp", lo=0.0)
        check_range(self.kd, f"{prefix}.kd", lo=0.0)
        check_range(self.max_speed_mps, f"{prefix}.max_speed_mps", lo=1e-3)
        check_range(self.max_yaw_rate_rps, f"{prefix}.max_yaw_rate_rps", lo=1e-3)
        check_range(self.nominal_speed_mps, f"{prefix}.nominal_speed_mps", lo=1e-3)
        check_range(self.nominal_yaw_rate_rps, f"{prefix}.nominal_yaw_rate_rps", lo=1e-3)

    def travel_time_s(self, start: np.ndarray, goal: np.ndarray) -> float:
        """How long the reference takes from ``start`` to ``goal``: the slower of translation and yaw at their rates."""
        dist = float(np.linalg.norm(np.asarray(goal)[:2] - np.asarray(start)[:2]))
        dyaw = float(abs(goal[2] - start[2]))
        return max(dist / self.nominal_speed_mps, dyaw / self.nominal_yaw_rate_rps)

    def reference_step(self, reference: np.ndarray, desired: np.ndarray) -> np.ndarray:
        """One tick of the rate-limited reference: the step (3,) from ``reference`` towards ``desired``."""
        step = np.asarray(desired, dtype=np.float64) - reference
        dt = 1.0 / self.rate_hz
        dist, dyaw = float(np.linalg.norm(step[:2])), float(abs(step[2]))
        scale = 1.0
        if dist > self.nominal_speed_mps * dt:
            scale = min(scale, self.nominal_speed_mps * dt / dist)
        if dyaw > self.nominal_yaw_rate_rps * dt:
            scale = min(scale, self.nominal_yaw_rate_rps * dt / dyaw)
        return step * scale


class ArmController:
    """The rate-limited reference + PD velocity controller for one gripper.

    ``update`` returns the velocity command; the caller integrates it (the
    robot). The desired pose is clipped to the safe workspace.
    """

    STATE_ROWS = ("pose", "velocity", "desired", "last_error", "reference")  # what state() and set_state() carry

    def __init__(self, cfg: ControlConfig, workspace: Workspace, side: str, pose: np.ndarray) -> None:
        self.cfg, self.workspace, self.side = cfg, workspace, side
        self.pose = np.asarray(pose, dtype=np.float64).copy()
        self.velocity = np.zeros(3)
        self.desired = self.pose.copy()
        self.reference = self.pose.copy()
        self._last_error = np.zeros(3)

    def set_target(self, desired: np.ndarray) -> float:
        """A new desired pose; the reference goes on from where it is. Returns its travel time."""
        self.desired = self.workspace.clip_pose(np.asarray(desired, dtype=np.float64), self.side)
        return self.cfg.travel_time_s(self.reference, self.desired)

    def update(self) -> np.ndarray:
        """One controller tick: advance the reference, then the velocity command (vx, vy, yaw rate) within limits."""
        dt = 1.0 / self.cfg.rate_hz
        step = self.cfg.reference_step(self.reference, self.desired)
        self.reference = self.reference + step
        error = self.reference - self.pose
        cmd = step / dt + self.cfg.kp * error + self.cfg.kd * (error - self._last_error) / dt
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

    def motion_done(self, pos_tol_m: float = 1e-3, yaw_tol: float = 1e-2) -> bool:
        """The reference has arrived and the gripper is within tolerance of the desired pose."""
        arrived = bool(np.array_equal(self.reference, self.desired))
        at_goal = np.linalg.norm(self.pose[:2] - self.desired[:2]) < pos_tol_m and abs(self.pose[2] - self.desired[2]) < yaw_tol
        return arrived and bool(at_goal)

    def state(self) -> np.ndarray:
        """(5, 3): the rows of :attr:`STATE_ROWS`, for a snapshot."""
        return np.stack([self.pose, self.velocity, self.desired, self._last_error, self.reference])

    def set_state(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.float64)
        if rows.shape != (len(self.STATE_ROWS), 3):
            raise ValueError(
                f"arm state has shape {rows.shape}, expected ({len(self.STATE_ROWS)}, 3): {', '.join(self.STATE_ROWS)}"
            )
        self.pose, self.velocity, self.desired, self._last_error, self.reference = (
            rows[i].copy() for i in range(len(self.STATE_ROWS))
        )
