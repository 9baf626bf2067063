"""The safe workspace W_k of the paper's §IV-A and the pose/action layout.

Poses are ``(x, y, yaw)`` in the table frame (metres, radians). The paper's
bounds: x in [0.3, 0.6] m, y_left in [0.1, 0.3] m, y_right in [-0.3, -0.1] m,
yaw in [-pi/4, pi/4] rad. The action vector follows eq. (3):
``[p_l^d (2), p_r^d (2), o_l^d, o_r^d]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.config import check_interval


@dataclass(frozen=True)
class Workspace:
    x: tuple[float, float] = (0.3, 0.6)
    y_left: tuple[float, float] = (0.1, 0.3)
    y_right: tuple[float, float] = (-0.3, -0.1)
    yaw: tuple[float, float] = (-0.7853981634, 0.7853981634)  # pi/4 to 10 decimals, as params.yaml states it

    def validate(self, prefix: str) -> None:
        for name in ("x", "y_left", "y_right", "yaw"):
            check_interval(getattr(self, name), f"{prefix}.{name}")

    def pose_bounds(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Lower/upper bounds of one gripper's (x, y, yaw)."""
        y = self.y_left if side == "left" else self.y_right
        lo = np.array([self.x[0], y[0], self.yaw[0]])
        hi = np.array([self.x[1], y[1], self.yaw[1]])
        return lo, hi

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the 6-D action ``[xl, yl, xr, yr, yaw_l, yaw_r]``."""
        lo = np.array([self.x[0], self.y_left[0], self.x[0], self.y_right[0], self.yaw[0], self.yaw[0]])
        hi = np.array([self.x[1], self.y_left[1], self.x[1], self.y_right[1], self.yaw[1], self.yaw[1]])
        return lo, hi

    def clip_pose(self, pose: np.ndarray, side: str) -> np.ndarray:
        lo, hi = self.pose_bounds(side)
        return np.clip(pose, lo, hi)


def poses_to_action(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(x, y, yaw) x 2 -> paper action layout ``[xl, yl, xr, yr, yaw_l, yaw_r]``."""
    left = np.asarray(left)
    right = np.asarray(right)
    return np.concatenate([left[..., :2], right[..., :2], left[..., 2:3], right[..., 2:3]], axis=-1)


def action_to_poses(action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    action = np.asarray(action)
    left = np.concatenate([action[..., 0:2], action[..., 4:5]], axis=-1)
    right = np.concatenate([action[..., 2:4], action[..., 5:6]], axis=-1)
    return left, right
