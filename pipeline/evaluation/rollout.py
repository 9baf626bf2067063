"""Rolling a policy out on a robot through a test sequence, recorded as one MCAP log.

Each sequence starts from the rig's start (:meth:`EvalRobot.reset`: the DLO
straight along ``x = rig.start_x_m``, the grippers at the stretch limit,
settled) or from a recorded start state (the ``from_source`` protocol), where
tracking is initialised; rollout seed r > 0 then perturbs the start
(:func:`perturbation_rng`, ``evaluate.perturb_qvel``). Its goals follow
without a reset, each held the sequence's ``hold_s`` (5 s; ``single_hold_s``
for the single protocol). The policy is queried at ``policy_rate_hz`` (2 Hz);
a policy with a ``start_goal(goal, robot, hold_s)`` method (the replay
reference, the simulator planner) is told when each goal becomes active. Its
6-D action ``[xl, yl, xr, yr, yaw_l, yaw_r]`` passes the command layer
(:mod:`pipeline.rig.command`: workspace, stretch limit; the same for every
policy) and becomes the new desired gripper poses
(:meth:`EvalRobot.send_desired`), which the robot's motion law and 50 Hz
controller track. The logged command is the limited one.

The current shape q^c of each observation comes from a :class:`ShapeSource`:
the simulator's state in sim mode (:class:`GroundTruthSource`), or camera
frames through an :class:`OnlineTracker` in robot mode (:class:`TrackedSource`,
paper Fig. 2). :class:`NoisyDepthRobot` adds the camera's depth noise to a
simulated robot's frames, as collection does.

Log contract
------------
Every sequence is one 20 Hz MCAP log (``<log_dir>/<sequence name>.mcap``) in
the topic contract of :mod:`pipeline.rawlog.contract`: measured and commanded poses at
every tick, the ground-truth centreline when the robot is simulated, camera
frames (``camera_rate_hz``) when the shape source needs them or
``sim_log_camera`` is set. Events on the events topic (JSON, each with
``episode`` = sequence index):

* ``{"type": "start", "sequence": <protocol>, "set": s, "order": o,
  "rollout_seed": r, "policy": ..., "material": ..., "eval_mode":
  "sim"|"robot", "mode": "evaluate", "hold_s": ..., "policy_rate_hz": ...}``
* ``{"type": "goal", "index": j, "source_episode": k, "curvature": c,
  "shape": [36 values]}`` when goal j becomes active (plus ``"stands_for":
  class`` for an S-shape standing in for a class the pool lacks);
* ``{"type": "target", "left": [x, y, yaw], "right": [...]}`` at every
  policy query (the collection contract's target event);
* ``{"type": "shape", "source": "tracked", "shape": [36]}`` at every tracker
  update (robot mode: the shape the policy saw; the contract has no tracked
  shape topic);
* ``{"type": "end"}``.

A log is committed (renamed from ``.partial``) only when its sequence
completed; an unstable simulation or a bad action stops the evaluation with
an error naming the sequence, policy step, goal and time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np

from pipeline.core.mdp import ACTION_DIM, make_observation
from pipeline.core.workspace import action_to_poses
from pipeline.evaluation.config import PROTOCOLS, EvaluateConfig, EvaluationError, PolicyError
from pipeline.evaluation.policies import Policy
from pipeline.evaluation.protocol import SequenceSpec, check_shape
from pipeline.rawlog.contract import LogConfig, LogWriter
from pipeline.rig.command import CommandLayer
from pipeline.rig.robot import RobotObservation
from pipeline.rig.sim import CameraConfig, SimUnstableError

if TYPE_CHECKING:
    from pipeline.core.config import Params


class EvalRobot(Protocol):
    """A :class:`pipeline.rig.robot.Robot` that can also be brought to a sequence's start.

    ``reset(None)`` is the rig's start; a path is a recorded snapshot (simulated rigs only).
    A simulated rig also has ``perturb(rng, sigma)`` (rollout seeds > 0)."""

    def observe(self, with_camera: bool = False) -> RobotObservation: ...

    def send_desired(self, left: np.ndarray, right: np.ndarray) -> Any: ...

    def wait(self, duration_s: float) -> None: ...

    def reset(self, start_state: Path | None = None) -> None: ...


class OnlineTracker(Protocol):
    """What evaluation needs of :func:`pipeline.tracking.make_online_tracker`'s tracker."""

    def reset(self, left_pose: np.ndarray, right_pose: np.ndarray) -> None: ...

    def update(self, rgb: np.ndarray, depth_m: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray: ...


def load_online_tracker(params: Params, material: str, camera: CameraConfig) -> OnlineTracker:
    """The project's online tracker, configured by the ``tracker`` section of ``params``."""
    from pipeline.tracking import TrackerConfig, make_online_tracker

    return make_online_tracker(params.section(TrackerConfig, "tracker"), material, camera)


class NoisyDepthRobot:
    """Adds the camera's depth noise (``sim.camera.depth_noise_m``) to a simulated
    robot's frames, as collection does, so online tracking sees what the
    offline tracker saw."""

    def __init__(self, robot: EvalRobot, noise_m: float, seed: int | Sequence[int]) -> None:
        self.robot, self.noise_m = robot, noise_m
        self._rng = np.random.default_rng(seed)

    def reseed(self, seed: int | Sequence[int]) -> None:
        """A fresh noise stream (per sequence, so a sequence's frames do not depend on what ran before)."""
        self._rng = np.random.default_rng(seed)

    def observe(self, with_camera: bool = False) -> RobotObservation:
        obs = self.robot.observe(with_camera)
        if obs.depth_m is not None and self.noise_m > 0:
            obs.depth_m = obs.depth_m + self._rng.normal(0.0, self.noise_m, obs.depth_m.shape).astype(np.float32)
        return obs

    def send_desired(self, left: np.ndarray, right: np.ndarray) -> Any:
        return self.robot.send_desired(left, right)

    def wait(self, duration_s: float) -> None:
        self.robot.wait(duration_s)

    def reset(self, start_state: Path | None = None) -> None:
        self.robot.reset(start_state)

    def perturb(self, rng: np.random.Generator, sigma: float) -> None:
        perturb = getattr(self.robot, "perturb", None)
        if perturb is not None:
            perturb(rng, sigma)


class ShapeSource(Protocol):
    """Where the policy's current shape q^c comes from.

    ``start``/``update`` see every logged observation and return a shape to
    record as a ``shape`` event (a tracker's output), or ``None``;
    ``current`` is the shape the policy gets at a query.
    """

    name: str  # "ground_truth" | "tracked"
    needs_camera: bool

    def start(self, obs: RobotObservation) -> np.ndarray | None: ...

    def update(self, obs: RobotObservation) -> np.ndarray | None: ...

    def current(self) -> np.ndarray: ...


class GroundTruthSource:
    """Sim mode: the simulator's 18-point state (``DloSim.shape``), read at each query.

    Records no events: the log's ground-truth topic already holds it."""

    name = "ground_truth"
    needs_camera = False

    def __init__(self, shape_fn: Callable[[], np.ndarray]) -> None:
        self._shape_fn = shape_fn

    def start(self, obs: RobotObservation) -> np.ndarray | None:
        return None

    def update(self, obs: RobotObservation) -> np.ndarray | None:
        return None

    def current(self) -> np.ndarray:
        return np.asarray(self._shape_fn(), dtype=np.float64)


class TrackedSource:
    """Robot mode (Fig. 2): camera frames through the online tracker; the policy
    gets the latest tracked shape."""

    name = "tracked"
    needs_camera = True

    def __init__(self, tracker: OnlineTracker) -> None:
        self.tracker = tracker
        self._latest: np.ndarray | None = None

    def _track(self, obs: RobotObservation) -> np.ndarray:
        assert obs.rgb is not None and obs.depth_m is not None
        shape = self.tracker.update(obs.rgb, obs.depth_m, obs.left_pose, obs.right_pose)
        self._latest = check_shape(shape, f"tracker output at t={obs.time_s:.2f} s")
        return self._latest

    def start(self, obs: RobotObservation) -> np.ndarray | None:
        if obs.rgb is None or obs.depth_m is None:
            raise EvaluationError("robot mode: the robot returned no camera frame at the start")
        self.tracker.reset(obs.left_pose, obs.right_pose)
        return self._track(obs)

    def update(self, obs: RobotObservation) -> np.ndarray | None:
        if obs.rgb is None or obs.depth_m is None:
            return None
        return self._track(obs)

    def current(self) -> np.ndarray:
        if self._latest is None:
            raise EvaluationError("robot mode: no tracked shape yet")
        return self._latest


@dataclass(frozen=True)
class RolloutContext:
    """Everything a rollout needs besides the policy, robot and sequence."""

    cfg: EvaluateConfig
    log_cfg: LogConfig
    layer: CommandLayer
    policy_name: str
    material: str
    mode: str
    camera: CameraConfig
    ground_truth: Callable[[], np.ndarray] | None = None  # (K, 3) centreline, sim only
    pose_z_m: float = 0.0


def perturbation_rng(cfg: EvaluateConfig, spec: SequenceSpec) -> np.random.Generator:
    """The start perturbation of rollout seed r > 0: ``default_rng([evaluate.seed, protocol, sequence index, r])``."""
    return np.random.default_rng([cfg.seed, PROTOCOLS.index(spec.kind), spec.index, spec.rollout_seed])


def _check_action(action: Any, what: str) -> np.ndarray:
    arr = np.asarray(action, dtype=np.float64)
    if arr.shape != (1, ACTION_DIM):
        raise PolicyError(f"{what}: policy returned shape {arr.shape}, expected (1, {ACTION_DIM})")
    if not np.isfinite(arr).all():
        raise PolicyError(f"{what}: policy returned a non-finite action {arr[0].tolist()}")
    return arr[0]


def _t_ns(obs: RobotObservation) -> int:
    return int(round(obs.time_s * 1e9))


class SequenceLogger:
    """The 20 Hz tick of one evaluation log (topic contract of pipeline.rawlog.contract)."""

    def __init__(self, writer: LogWriter, ctx: RolloutContext, episode: int) -> None:
        self.writer, self.ctx, self.episode = writer, ctx, episode
        self.topics = ctx.log_cfg.topics
        self.K = ctx.camera.intrinsics()

    def tick(self, obs: RobotObservation, cmd: tuple[np.ndarray, np.ndarray], shape_event: np.ndarray | None) -> None:
        t_ns = _t_ns(obs)
        w, z = self.writer, self.ctx.pose_z_m
        w.write_pose(self.topics.left_pose, t_ns, obs.left_pose, z)
        w.write_pose(self.topics.right_pose, t_ns, obs.right_pose, z)
        w.write_pose(self.topics.left_cmd, t_ns, cmd[0], z)
        w.write_pose(self.topics.right_cmd, t_ns, cmd[1], z)
        if self.ctx.ground_truth is not None:
            w.write_centreline(t_ns, self.ctx.ground_truth())
        if obs.rgb is not None and obs.depth_m is not None:
            ok, jpeg = cv2.imencode(".jpg", obs.rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.ctx.camera.jpeg_quality])
            if not ok:
                raise EvaluationError(f"t={obs.time_s:.2f} s: could not JPEG-encode the camera frame")
            depth_mm = np.clip(np.round(np.nan_to_num(obs.depth_m) * 1000.0), 0, 65535).astype(np.uint16)
            w.write_camera(t_ns, jpeg.tobytes(), depth_mm, self.K)
        if shape_event is not None:
            self.event(t_ns, {"type": "shape", "source": "tracked", "shape": np.ravel(shape_event).tolist()})

    def event(self, t_ns: int, event: dict[str, Any]) -> None:
        self.writer.write_event(t_ns, {**event, "episode": self.episode})

    def start(self, obs: RobotObservation, spec: SequenceSpec) -> None:
        """The camera pose and the start event."""
        cfg, ctx = self.ctx.cfg, self.ctx
        rot, trans = ctx.camera.optical_pose()
        self.writer.write_tf_static(_t_ns(obs), rot, trans)
        self.event(
            _t_ns(obs),
            {
                "type": "start",
                "mode": "evaluate",
                "sequence": spec.kind,
                "set": spec.set_index,
                "order": spec.order_index,
                "rollout_seed": spec.rollout_seed,
                "policy": ctx.policy_name,
                "material": ctx.material,
                "eval_mode": ctx.mode,
                "hold_s": spec.hold_s,
                "policy_rate_hz": cfg.policy_rate_hz,
            },
        )


def run_sequence(
    robot: EvalRobot, policy: Policy, spec: SequenceSpec, source: ShapeSource, ctx: RolloutContext, log_path: Path
) -> Path:
    """Run one sequence from the straight start and record it; returns the committed log."""
    cfg, log_cfg = ctx.cfg, ctx.log_cfg
    ticks_per_query = int(round(log_cfg.rate_hz / cfg.policy_rate_hz))
    ticks_per_camera = int(round(log_cfg.rate_hz / log_cfg.camera_rate_hz))
    camera = source.needs_camera or (ctx.mode == "sim" and cfg.sim_log_camera)
    dt_s = 1.0 / log_cfg.rate_hz
    try:
        robot.reset(spec.start_state)
    except SimUnstableError as exc:
        raise EvaluationError(
            f"{spec.name} sequence, at its start: simulation became unstable ({exc}); no metrics written"
        ) from exc
    if spec.rollout_seed > 0 and cfg.perturb_qvel > 0:
        perturb = getattr(robot, "perturb", None)
        if perturb is None:
            raise EvaluationError(
                f"{spec.name}: rollout seed {spec.rollout_seed} needs a robot that can be perturbed (a simulated rig)"
            )
        perturb(perturbation_rng(cfg, spec), cfg.perturb_qvel)
    obs = robot.observe(with_camera=camera)
    first_shape = source.start(obs)
    cmd = ctx.layer.apply(obs.left_pose, obs.right_pose)
    start_goal = getattr(policy, "start_goal", None)
    with LogWriter(log_path, log_cfg) as writer:
        log = SequenceLogger(writer, ctx, spec.index)
        log.start(obs, spec)
        log.tick(obs, cmd, first_shape)
        tick = 0
        step = 0
        for j, goal in enumerate(spec.goals):
            log.event(
                _t_ns(obs),
                {
                    "type": "goal",
                    "index": j,
                    "source_episode": goal.episode,
                    "curvature": goal.curvature,
                    "shape": goal.shape.ravel().tolist(),
                    **({"stands_for": goal.stands_for} if goal.stands_for else {}),
                },
            )
            if start_goal is not None:
                start_goal(goal, robot, spec.hold_s)
            for _ in range(cfg.queries(spec.hold_s)):
                where = f"{spec.name} sequence, policy step {step} (goal {j}, test episode {goal.episode}, t={obs.time_s:.2f} s)"
                observation = make_observation(goal.shape, source.current(), obs.left_pose, obs.right_pose)
                action = _check_action(policy(observation[None]), where)
                cmd = ctx.layer.apply(*action_to_poses(action))
                robot.send_desired(*cmd)
                log.event(_t_ns(obs), {"type": "target", "left": cmd[0].tolist(), "right": cmd[1].tolist()})
                for _ in range(ticks_per_query):
                    try:
                        robot.wait(dt_s)
                    except SimUnstableError as exc:
                        raise EvaluationError(f"{where}: simulation became unstable ({exc}); no metrics written") from exc
                    tick += 1
                    obs = robot.observe(with_camera=camera and tick % ticks_per_camera == 0)
                    log.tick(obs, cmd, source.update(obs))
                step += 1
        log.event(_t_ns(obs), {"type": "end"})
        writer.commit()
    return Path(log_path)
