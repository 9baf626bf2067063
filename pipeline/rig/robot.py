"""The simulated rig: the MuJoCo scene driven by the paper's controller stack.

:class:`SimRig` advances physics (``sim.timestep_s``), the 50 Hz controller and
the logging clocks on one integer step counter, so that 20 Hz logs and 50 Hz
control ticks land on exact times. It is also the default implementation of
the :class:`Robot` interface that evaluation talks to; a real rig implements
the same three calls.

The start (:meth:`SimRig.reset_start`) is a state collection visits: every
collection session and every evaluation sequence that does not start from a
recorded state begins with the DLO straight along ``x = start_x_m``, the
grippers then moved to ``max_gripper_distance_m`` apart (the stretch limit,
inside the data; the rope is 0.55 m, so straight means 0.55 m apart, which
no command may reach) and held for ``start_settle_s``. The clock is then 0.

Snapshots (:meth:`SimRig.snapshot` / :meth:`SimRig.restore`) carry the
physics state (with the solver's warm start), both arms' controller state and
the step counter, so that a restored rig continues bit for bit as the
original did: collection resumes from them, the ``from_source`` protocol
starts from a test episode's recorded start, and the simulator planner rolls
candidates out on copies of the live state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from pipeline.core.config import ConfigError, check_range
from pipeline.core.workspace import Workspace
from pipeline.rig.command import CommandLayer
from pipeline.rig.control import ArmController, ControlConfig
from pipeline.rig.sim import DloSim, SimConfig, make_sim

SIDES = ("left", "right")


@dataclass(frozen=True)
class RigConfig:
    workspace: Workspace = field(default_factory=Workspace)
    control: ControlConfig = field(default_factory=ControlConfig)
    max_gripper_distance_m: float = 0.545  # the command layer's stretch limit (< the 0.55 m DLO)
    start_x_m: float = 0.5  # the start: the DLO straight along this line ...
    start_settle_s: float = 3.0  # ... grippers at the stretch limit, held this long (it buckles in the second second)

    def validate(self, prefix: str) -> None:
        check_range(self.max_gripper_distance_m, f"{prefix}.max_gripper_distance_m", lo=0.01, hi=10.0)
        check_range(self.start_x_m, f"{prefix}.start_x_m", lo=-10.0, hi=10.0)
        check_range(self.start_settle_s, f"{prefix}.start_settle_s", lo=0.0, hi=60.0)

    def command_layer(self) -> CommandLayer:
        return CommandLayer(self.workspace, self.max_gripper_distance_m)


@dataclass(frozen=True)
class RigSnapshot:
    """A rig's whole state: physics (:meth:`DloSim.get_state`), each arm's controller rows, the step counter."""

    sim_state: np.ndarray
    arms: dict[str, np.ndarray]  # side -> ArmController.state()
    step_count: int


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
        self.clock_origin = 0  # step_count at time 0 (a restored rig keeps its control phase)
        self.layer = rig_cfg.command_layer()
        self.arms = {side: ArmController(rig_cfg.control, rig_cfg.workspace, side, self.sim.gripper_pose(side)) for side in SIDES}
        self._start: RigSnapshot | None = None
        self._loaded: dict[str, RigSnapshot] = {}  # start_state file -> its snapshot

    @property
    def time_s(self) -> float:
        return (self.step_count - self.clock_origin) * self.timestep_s

    def time_ns(self) -> int:
        return int(round((self.step_count - self.clock_origin) * self.timestep_s * 1e9))

    def reset_straight(self, x_m: float = 0.5) -> None:
        """The DLO straight along ``x = x_m``, grippers at its ends (0.55 m apart), clock at 0: not a start
        (no command may reach it); :meth:`reset_start` begins from it."""
        self.sim.reset_straight(x_m)
        self.step_count = self.clock_origin = 0
        for side in SIDES:
            self.arms[side] = ArmController(self.cfg.control, self.cfg.workspace, side, self.sim.gripper_pose(side))

    def reset_start(self) -> None:
        """The start every session and sequence begins from (module docstring); computed once per rig."""
        if self._start is None:
            self.reset_straight(self.cfg.start_x_m)
            left, right = self.layer.apply(self.sim.gripper_pose("left"), self.sim.gripper_pose("right"))
            for side, pose in (("left", left), ("right", right)):
                self.sim.set_gripper_pose(side, pose)
                self.arms[side] = ArmController(self.cfg.control, self.cfg.workspace, side, pose)
            self.advance(int(round(self.cfg.start_settle_s / self.timestep_s)))
            self.step_count = self.clock_origin = 0
            self._start = self.snapshot()
        self.restore(self._start)

    def reset(self, start_state: Path | None = None) -> None:
        """A sequence's start: the rig's start, or the snapshot file ``start_state`` (clock at 0)."""
        if start_state is None:
            self.reset_start()
            return
        key = str(start_state)
        if key not in self._loaded:
            self._loaded[key] = load_snapshot(Path(start_state))
        self.restore(self._loaded[key], zero_clock=True)

    def perturb(self, rng: np.random.Generator, sigma: float) -> None:
        """Add N(0, sigma) to every velocity DOF of the DLO (m/s and rad/s): a rollout seed's perturbation."""
        self.sim.perturb_velocity(rng, sigma)

    def snapshot(self) -> RigSnapshot:
        return RigSnapshot(self.sim.get_state(), {side: self.arms[side].state() for side in SIDES}, self.step_count)

    def restore(self, snap: RigSnapshot, zero_clock: bool = True) -> None:
        """Put the rig in ``snap``'s state; with ``zero_clock`` its time starts at 0 (the control phase is kept)."""
        self.sim.set_state(snap.sim_state)
        self.step_count = int(snap.step_count)
        self.clock_origin = self.step_count if zero_clock else 0
        for side in SIDES:
            arm = ArmController(self.cfg.control, self.cfg.workspace, side, self.sim.gripper_pose(side))
            arm.set_state(snap.arms[side])
            self.arms[side] = arm

    # -- Robot interface ---------------------------------------------------------
    def observe(self, with_camera: bool = False) -> RobotObservation:
        rgb = depth = None
        if with_camera:
            rgb, depth = self.sim.render_rgbd()
        return RobotObservation(self.time_s, self.arms["left"].pose.copy(), self.arms["right"].pose.copy(), rgb, depth)

    def send_desired(self, left: np.ndarray, right: np.ndarray) -> float:
        """New desired poses, through the command layer (idempotent: the caller may have applied it).
        Returns the longer travel time of the two references."""
        left, right = self.layer.apply(left, right)
        return max(self.arms["left"].set_target(left), self.arms["right"].set_target(right))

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
        for side in SIDES:
            arm = self.arms[side]
            self.sim.set_gripper_pose(side, arm.integrate(arm.update()))

    def measured_poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arms["left"].pose.copy(), self.arms["right"].pose.copy()

    def desired_poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arms["left"].desired.copy(), self.arms["right"].desired.copy()

    def motion_done(self) -> bool:
        return all(self.arms[s].motion_done() for s in SIDES)


def save_snapshot(path: Path, snap: RigSnapshot) -> None:
    """``snap`` as an ``.npz`` (``sim_state``, ``step_count``, ``arm_left``, ``arm_right``), renamed into place."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, sim_state=snap.sim_state, step_count=snap.step_count, **{f"arm_{side}": snap.arms[side] for side in SIDES})  # type: ignore[arg-type]
    tmp.replace(path)


def load_snapshot(path: Path) -> RigSnapshot:
    """The snapshot :func:`save_snapshot` wrote (plain arrays only: nothing in it is unpickled)."""
    with np.load(Path(path), allow_pickle=False) as saved:
        return RigSnapshot(
            np.asarray(saved["sim_state"], dtype=np.float64),
            {side: np.asarray(saved[f"arm_{side}"], dtype=np.float64) for side in SIDES},
            int(saved["step_count"]),
        )
