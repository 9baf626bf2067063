"""The simulated rig: the MuJoCo scene driven by the paper's controller stack.

:class:`SimRig` advances physics (``sim.timestep_s``), the 50 Hz controller and
the logging clocks on one integer step counter, so that 20 Hz logs and 50 Hz
control ticks land on exact times. It is also the default implementation of
the :class:`Robot` interface that evaluation talks to; a real rig implements
the same three calls.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pipeline.core.config import ConfigError
from pipeline.core.workspace import Workspace
from pipeline.rig.control import ArmController, ControlConfig
from pipeline.rig.sim import DloSim, SimConfig, make_sim

SIDES = ("left", "right")


@dataclass(frozen=True)
class RigConfig:
    workspace: Workspace = field(default_factory=Workspace)
    control: ControlConfig = field(default_factory=ControlConfig)

    def validate(self, prefix: str) -> None:
        pass


@dataclass
class RobotObservation:
    time_s: float
    left_pose: np.ndarray
    right_pose: np.ndarray
    rgb: np.ndarray | None = None
    depth_m: np.ndarray | None = None


class Robot(Protocol):
    """What a rig offers to evaluation: observe, send desired poses, let time pass."""

    def observe(self, with_camera: bool = False) -> RobotObservation: ...

    def send_desired(self, left: np.ndarray, right: np.ndarray) -> None: ...

    def wait(self, duration_s: float) -> None: ...


class SimRig:
    """Sim + two arm controllers on a shared clock."""

    def __init__(self, sim_cfg: SimConfig, rig_cfg: RigConfig, material: str, sim: DloSim | None = None) -> None:
        self.sim = sim if sim is not None else make_sim(sim_cfg, material)
        self.cfg = rig_cfg
        steps = 1.0 / (rig_cfg.control.rate_hz * sim_cfg.timestep_s)
        if abs(steps - round(steps)) > 1e-6:
            raise ConfigError(
                f"rig.control.rate_hz: {rig_cfg.control.rate_hz} Hz is not a whole number of "
                f"sim.timestep_s={sim_cfg.timestep_s} s physics steps"
            )
        self.steps_per_tick = int(round(steps))
        self.timestep_s = sim_cfg.timestep_s
        self.step_count = 0
        self.arms = {side: ArmController(rig_cfg.control, rig_cfg.workspace, side, self.sim.gripper_pose(side)) for side in SIDES}

    @property
    def time_s(self) -> float:
        return self.step_count * self.timestep_s

    def time_ns(self) -> int:
        return int(round(self.step_count * self.timestep_s * 1e9))

    def reset_straight(self, x_m: float = 0.5) -> None:
        """The straight start, with the rig clock back at 0: what follows does not depend on what came before."""
        self.sim.reset_straight(x_m)
        self.step_count = 0
        for side in SIDES:
            self.arms[side] = ArmController(self.cfg.control, self.cfg.workspace, side, self.sim.gripper_pose(side))

    def sync_arms_from_sim(self) -> None:
        """Re-seat the controllers on the sim's gripper poses (after set_state)."""
        for side in SIDES:
            self.arms[side] = ArmController(self.cfg.control, self.cfg.workspace, side, self.sim.gripper_pose(side))

    # -- Robot interface ---------------------------------------------------------
    def observe(self, with_camera: bool = False) -> RobotObservation:
        rgb = depth = None
        if with_camera:
            rgb, depth = self.sim.render_rgbd()
        return RobotObservation(self.time_s, self.arms["left"].pose.copy(), self.arms["right"].pose.copy(), rgb, depth)

    def send_desired(self, left: np.ndarray, right: np.ndarray, durations_s: tuple[float, float] | None = None) -> float:
        """New desired poses; trajectories restart from current pose/velocity. Returns the longer duration."""
        t = self.time_s
        dl = self.arms["left"].set_target(left, t, None if durations_s is None else durations_s[0])
        dr = self.arms["right"].set_target(right, t, None if durations_s is None else durations_s[1])
        return max(dl, dr)

    def wait(self, duration_s: float) -> None:
        self.advance(int(round(duration_s / self.timestep_s)))

    # -- stepping --------------------------------------------------------------
    def advance(self, n_steps: int) -> None:
        """Advance physics by ``n_steps`` steps, ticking the controller on schedule."""
        end = self.step_count + n_steps
        while self.step_count < end:
            if self.step_count % self.steps_per_tick == 0:
                self._control_tick()
            nxt = min(end, (self.step_count // self.steps_per_tick + 1) * self.steps_per_tick)
            self.sim.step(nxt - self.step_count)
            self.step_count = nxt

    def _control_tick(self) -> None:
        t = self.time_s
        for side in SIDES:
            arm = self.arms[side]
            cmd = arm.update(t)
            self.sim.set_gripper_pose(side, arm.integrate(cmd))

    def measured_poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arms["left"].pose.copy(), self.arms["right"].pose.copy()

    def desired_poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arms["left"].desired.copy(), self.arms["right"].desired.copy()

    def motion_done(self) -> bool:
        t = self.time_s
        return all(self.arms[s].motion_done(t) for s in SIDES)
