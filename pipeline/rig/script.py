"""Scripted motions on the simulated rig, recorded as the 10 Hz commands a policy would have sent.

For tests and benchmarks that need a goal with its recorded commands (``replay``, the planner's
recorded candidate) without a collection: no stage imports it.
"""

from __future__ import annotations

import numpy as np

from pipeline.core.workspace import poses_to_action
from pipeline.rig.robot import SimRig

Motion = list[tuple[float, list[float], list[float]]]  # (t_s, left [x, y, yaw], right [x, y, yaw]) targets


def run_script(rig: SimRig, motion: Motion, duration_s: float) -> np.ndarray:
    """Drive ``rig`` from its state through ``motion``'s targets, each through the command layer; the
    commands in force as 10 Hz rows ``[t_s, xl, yl, xr, yr, yaw_l, yaw_r]``."""
    rows, i = [], 0
    cmd = rig.desired_poses()
    for n in range(int(round(duration_s * 10))):
        t = n / 10
        while i < len(motion) and motion[i][0] <= t + 1e-9:
            cmd = rig.layer.apply(np.array(motion[i][1]), np.array(motion[i][2]))
            rig.send_desired(*cmd)
            i += 1
        rows.append([t, *poses_to_action(*cmd)])
        rig.wait(0.1)
    return np.array(rows)
