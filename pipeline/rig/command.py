"""The command layer: what every command of every policy passes before it reaches the arms.

It stands in for the paper's HQP constraints (§III-B) and is the same for
every policy - a trained actor, the servo baseline, the reference policies,
the simulator planner - in evaluation, and for the scripted procedure in
collection, so that the data's actions and the evaluated actions mean the
same thing:

1. the safe workspace: each gripper's (x, y, yaw) is clipped to its box
   (``rig.workspace``);
2. the stretch limit: the grippers are at most ``rig.max_gripper_distance_m``
   apart (0.545 m for the 0.55 m DLO: never overstretched). A pair farther
   apart is pulled together along the line through the two grippers about
   their midpoint, by the least amount that keeps both inside their boxes
   (a bisection on the scale; yaws are not touched).

:meth:`CommandLayer.apply` is idempotent: a command that already passed it
is unchanged. The motion law that follows it is the rig's
(:mod:`pipeline.rig.control`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.workspace import Workspace, action_to_poses, poses_to_action

_BISECTION_STEPS = 40  # the scale to 1e-12 of a step: far below any pose resolution


@dataclass(frozen=True)
class CommandLayer:
    workspace: Workspace
    max_gripper_distance_m: float

    def distance_m(self, left: np.ndarray, right: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(left)[:2] - np.asarray(right)[:2]))

    def apply(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` desired poses within the workspace and the stretch limit."""
        ws, limit = self.workspace, self.max_gripper_distance_m
        left = ws.clip_pose(np.asarray(left, dtype=np.float64), "left")
        right = ws.clip_pose(np.asarray(right, dtype=np.float64), "right")
        if self.distance_m(left, right) <= limit:
            return left, right
        mid = 0.5 * (left[:2] + right[:2])

        def scaled(s: float) -> tuple[np.ndarray, np.ndarray]:
            new_l, new_r = left.copy(), right.copy()
            new_l[:2] = mid + s * (left[:2] - mid)
            new_r[:2] = mid + s * (right[:2] - mid)
            return ws.clip_pose(new_l, "left"), ws.clip_pose(new_r, "right")

        lo, hi = 0.0, 1.0  # scaled(lo) is within the limit, scaled(hi) is not
        if self.distance_m(*scaled(lo)) > limit:
            raise ValueError(
                f"rig.max_gripper_distance_m: {limit} m is below the closest the workspace lets the grippers be "
                f"({self.distance_m(*scaled(lo)):.3f} m)"
            )
        for _ in range(_BISECTION_STEPS):
            s = 0.5 * (lo + hi)
            if self.distance_m(*scaled(s)) <= limit:
                lo = s
            else:
                hi = s
        return scaled(lo)

    def apply_action(self, action: np.ndarray) -> np.ndarray:
        """The same on a 6-D action ``[xl, yl, xr, yr, yaw_l, yaw_r]``."""
        return poses_to_action(*self.apply(*action_to_poses(np.asarray(action, dtype=np.float64))))
