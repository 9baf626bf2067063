"""Policy evaluation on the paper's test protocol (§IV-A "Testing Procedure", §IV-C/D, Table I).

Protocol
--------
Each test starts with the DLO stretched along the ``x = start_x_m`` (0.5 m)
line, where tracking is initialised. A sequence of ``n_shapes`` (8) goal
shapes follows without a reset, each held ``hold_s`` (5 s, 40 s in all). The
policy is queried at ``policy_rate_hz`` (2 Hz); its 6-D action
``[xl, yl, xr, yr, yaw_l, yaw_r]`` becomes the new desired gripper poses
(:meth:`Robot.send_desired`), which the 50 Hz trajectory generator +
controller inside the robot track. The RMSE (eq. 2) is measured at the end of
each goal's window.

Goals come only from the goals (final shapes) of the held-out ``split.test``
episodes of a tracked folder, classified by
:func:`pipeline.shape.curvature_class` with ``straight_tol_m``: |mean signed
bow| below it is *straight*, else *convex* (+x) or *concave*. Nothing is
tuned to them.

* **Paper sequence** (deterministic): the goals are taken per class in
  episode-id order (the first 2 straight, first 3 convex, first 3 concave
  test episodes) and placed in the order of ``sequence_pattern``: the j-th
  occurrence of a class in the pattern gets that class's j-th goal. The paper
  does not publish its interleaving; the default pattern alternates the
  curvature so that the sequence asks for curvature inversions, which the
  paper's Fig. 5 highlights (``convex, concave, straight, convex, concave,
  straight, convex, concave``).
* **Random sequences** (beyond the paper, the order sensitivity its §IV-E
  mentions): ``n_random_sequences`` sequences in sets of ``orders_per_set``.
  Set ``s`` draws, with ``rng = default_rng([seed, s])``, the pattern's class
  counts from the pool without replacement; each of its sequences is a random
  permutation of that set. Sequences depend only on the pool and ``seed``,
  so every policy and the baseline face the same ones; robot mode runs the
  first ``n_random_sequences_robot`` of them.

Recording and scoring
---------------------
Every sequence is recorded as one 20 Hz MCAP log in the topic contract of
:mod:`pipeline.logs` (measured and commanded poses, the ground-truth
centreline when the robot is simulated, camera frames in robot mode), and
the score is computed **from that log** (:func:`read_sequence_log`,
:func:`score_sequence`), so logs recorded elsewhere are scored the same way.
Events on the events topic (JSON, each with ``episode`` = sequence index):

* ``{"type": "start", "sequence": "paper"|"random", "set": s, "order": o,
  "policy": ..., "material": ..., "eval_mode": "sim"|"robot", "mode": "evaluate"}``
* ``{"type": "goal", "index": j, "source_episode": k, "curvature": c,
  "shape": [36 values]}`` when goal j becomes active;
* ``{"type": "target", "left": [x, y, yaw], "right": [...]}`` at every
  policy query (the collection contract's target event);
* ``{"type": "shape", "source": "tracked", "shape": [36]}`` at every tracker
  update (robot mode: the shape the policy saw; the contract has no tracked
  shape topic);
* ``{"type": "end"}``.

Goal j's window ends at the next goal event (the ``end`` event for the last
one); its score uses the last shape sample at or before that time. The
scored shape is the tracked one when the log has it (what a real rig can
measure, as in the paper), else the ground truth; robot-mode metrics also
carry the ground-truth score under ``ground_truth`` when the log has it.

Outputs (:func:`build_metrics`): ``rmse_per_shape`` (paper sequence),
``rmse_mean/std/min/max`` over it (metres, population std as Table I),
``inversion_success`` (share of curved goals whose curvature class was
reached), ``inversion_success_required`` (the same over goals whose window
started with the opposite curvature), ``final_shapes`` (goal vs reached,
18x2 each), and ``random`` with the same statistics over all random
sequences plus ``order_sensitivity`` (mean over sets and goals of the std of
a goal's RMSE across the orders of its set) and
``order_sensitivity_sequence`` (mean over sets of the std of the sequence
mean across orders).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from pipeline.config import ConfigError, check, check_range, to_dict
from pipeline.episodes import (
    SHAPE_DIM,
    TRACKED_EPISODE_SCHEMA,
    SchemaError,
    atomic_write_json,
    column_array,
    episode_path,
    read_info,
    read_table,
)
from pipeline.logs import LogConfig, LogWriter, pose_from_msg
from pipeline.rig import RobotObservation, SimRig
from pipeline.shape import N_POINTS, curvature_class, resample_polyline, rmse, signed_bow
from pipeline.sim import CameraConfig, SimUnstableError
from pipeline.stage import DataError
from pipeline.workspace import Workspace, action_to_poses, poses_to_action

OBS_DIM = 2 * SHAPE_DIM + 6  # eq. (3): g || s = [q^d, q^c, p_l, p_r, o_l, o_r]
ACTION_DIM = 6
CLASSES = ("straight", "convex", "concave")
PAPER = "paper"
RANDOM = "random"
MODES = ("sim", "robot")
GOAL_SPLITS = ("test", "train")
logger = logging.getLogger("pipeline.evaluate")

DEFAULT_PATTERN = ("convex", "concave", "straight", "convex", "concave", "straight", "convex", "concave")


@dataclass(frozen=True)
class EvaluateConfig:
    """The ``evaluate`` section of params.yaml (paper §IV-A testing procedure)."""

    hold_s: float = 5.0  # each goal is held this long (paper: 5 s, 40 s for 8 goals)
    n_shapes: int = 8  # goals per sequence; must equal len(sequence_pattern)
    sequence_pattern: tuple[str, ...] = DEFAULT_PATTERN  # curvature class of each position (paper: 2 straight, 3+3 curved)
    policy_rate_hz: float = 2.0  # policy queries per second (paper: 2 Hz)
    n_random_sequences: int = 20  # random balanced sequences in sim mode (beyond the paper)
    n_random_sequences_robot: int = 2  # the same in robot mode (renders + tracks: ~4x slower)
    orders_per_set: int = 2  # random sequences share a goal set in groups of this many orders
    seed: int = 0  # seed of the random sequences (same for every policy)
    straight_tol_m: float = 0.01  # |mean signed bow| below this is "straight"
    start_x_m: float = 0.5  # the DLO starts straight along this x line (paper: 0.5 m)
    sim_log_camera: bool = False  # also render and log camera frames in sim mode (slow)

    def validate(self, prefix: str) -> None:
        check_range(self.hold_s, f"{prefix}.hold_s", lo=0.1, hi=600.0)
        check_range(self.n_shapes, f"{prefix}.n_shapes", lo=1, hi=100)
        check(
            len(self.sequence_pattern) == self.n_shapes,
            f"{prefix}.sequence_pattern",
            f"has {len(self.sequence_pattern)} entries but n_shapes is {self.n_shapes}",
        )
        for i, c in enumerate(self.sequence_pattern):
            check(c in CLASSES, f"{prefix}.sequence_pattern[{i}]", f"must be one of {list(CLASSES)}, got {c!r}")
        check_range(self.policy_rate_hz, f"{prefix}.policy_rate_hz", lo=0.1, hi=50.0)
        queries = self.hold_s * self.policy_rate_hz
        check(
            abs(queries - round(queries)) < 1e-6,
            f"{prefix}.hold_s",
            f"{self.hold_s} s is not a whole number of {self.policy_rate_hz} Hz policy steps",
        )
        check_range(self.orders_per_set, f"{prefix}.orders_per_set", lo=1, hi=100)
        for name in ("n_random_sequences", "n_random_sequences_robot"):
            value = getattr(self, name)
            check_range(value, f"{prefix}.{name}", lo=0, hi=10_000)
            check(
                value % self.orders_per_set == 0,
                f"{prefix}.{name}",
                f"{value} is not a multiple of orders_per_set={self.orders_per_set}",
            )
        check_range(self.seed, f"{prefix}.seed", lo=0)
        check_range(self.straight_tol_m, f"{prefix}.straight_tol_m", lo=0.0, hi=0.2)
        check_range(self.start_x_m, f"{prefix}.start_x_m", lo=0.0, hi=2.0)

    @property
    def queries_per_goal(self) -> int:
        return int(round(self.hold_s * self.policy_rate_hz))

    def class_counts(self) -> dict[str, int]:
        return {c: self.sequence_pattern.count(c) for c in CLASSES}

    def n_random(self, mode: str) -> int:
        return self.n_random_sequences_robot if mode == "robot" else self.n_random_sequences


def check_against_logs(cfg: EvaluateConfig, log_cfg: LogConfig, timestep_s: float) -> None:
    """Cross-section checks: the policy, camera and log clocks must share ticks."""
    ratio = log_cfg.rate_hz / cfg.policy_rate_hz
    check(abs(ratio - round(ratio)) < 1e-6, "evaluate.policy_rate_hz", f"must divide logs.rate_hz={log_cfg.rate_hz}")
    cam = log_cfg.rate_hz / log_cfg.camera_rate_hz
    check(abs(cam - round(cam)) < 1e-6, "logs.camera_rate_hz", f"must divide logs.rate_hz={log_cfg.rate_hz}")
    steps = 1.0 / (log_cfg.rate_hz * timestep_s)
    check(abs(steps - round(steps)) < 1e-6, "logs.rate_hz", f"not a whole number of {timestep_s} s physics steps")


class EvaluationError(DataError):
    """An evaluation could not complete (policy, goal, log or simulation problem)."""


class PolicyError(EvaluationError):
    """The policy file is missing, unreadable or has the wrong input/output shape."""


# --------------------------------------------------------------------------- goals


@dataclass(frozen=True)
class Goal:
    """One test goal: the final shape of a held-out episode."""

    episode: int
    shape: np.ndarray  # (18, 2)
    curvature: str
    bow_m: float


def check_shape(values: Any, what: str) -> np.ndarray:
    """A flat or (18, 2) shape as a finite (18, 2) array, or an error naming ``what``."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size != SHAPE_DIM:
        raise EvaluationError(f"{what}: shape has {arr.size} values, expected {SHAPE_DIM} ({N_POINTS}x2)")
    if not np.isfinite(arr).all():
        raise EvaluationError(f"{what}: shape has non-finite values (NaN/inf)")
    return arr.reshape(N_POINTS, 2)


def make_goal(episode: int, shape: np.ndarray, straight_tol_m: float, what: str) -> Goal:
    q = check_shape(shape, what)
    return Goal(episode, q, curvature_class(q, straight_tol_m), signed_bow(q))


def load_goal_pool(tracked_dir: Path, straight_tol_m: float, split: str = "test") -> list[Goal]:
    """The goals of a split's episodes of a tracked folder, by episode id.

    ``split`` is ``test`` for every reported number; ``train`` exists so that
    parameters (e.g. the baseline's) can be tuned without seeing test shapes.
    """
    tracked_dir = Path(tracked_dir)
    if split not in GOAL_SPLITS:
        raise ConfigError(f"--goal-split: must be one of {list(GOAL_SPLITS)}, got {split!r}")
    info_path = tracked_dir / "meta" / "info.json"
    try:
        info = read_info(tracked_dir)
    except SchemaError as exc:
        raise EvaluationError(str(exc)) from exc
    try:
        ids = sorted(int(k) for k in info["split"][split])
    except (KeyError, TypeError, ValueError) as exc:
        raise EvaluationError(f"{info_path}: no usable split.{split} list ({exc})") from exc
    if not ids:
        raise EvaluationError(f"{info_path}: split.{split} is empty; there are no {split} goals")
    goals = []
    for k in ids:
        path = episode_path(tracked_dir, k)
        if not path.exists():
            raise EvaluationError(f"{path}: {split} episode {k} listed in split.{split} is missing")
        try:
            table = read_table(path, TRACKED_EPISODE_SCHEMA)
        except SchemaError as exc:
            raise EvaluationError(f"goal of {split} episode {k}: {exc}") from exc
        if table.num_rows == 0:
            raise EvaluationError(f"{path}: {split} episode {k} has no frames, so no goal")
        goals.append(make_goal(k, column_array(table, "goal")[-1], straight_tol_m, f"{path} (goal of {split} episode {k})"))
    return goals


# --------------------------------------------------------------------------- sequences


def sequence_name(kind: str, index: int) -> str:
    """``paper`` or ``random_000`` (random sequence indices start at 1)."""
    return PAPER if kind == PAPER else f"{RANDOM}_{index - 1:03d}"


@dataclass(frozen=True)
class SequenceSpec:
    """One test sequence: goals in order, with where it came from."""

    kind: str  # "paper" | "random"
    index: int  # 0 for the paper sequence, 1.. for random ones (the log's episode id)
    goals: tuple[Goal, ...]
    set_index: int | None = None
    order_index: int | None = None

    @property
    def name(self) -> str:
        return sequence_name(self.kind, self.index)


def pool_by_class(pool: Sequence[Goal], cfg: EvaluateConfig) -> dict[str, list[Goal]]:
    """Goals per curvature class, by episode id; error if a class has too few."""
    by_class = {c: sorted((g for g in pool if g.curvature == c), key=lambda g: g.episode) for c in CLASSES}
    need = cfg.class_counts()
    short = [c for c in CLASSES if len(by_class[c]) < need[c]]
    if short:
        have = ", ".join(f"{c}: {len(by_class[c])}/{need[c]}" for c in CLASSES)
        raise EvaluationError(
            f"goal pool: too few {', '.join(short)} shapes for evaluate.sequence_pattern ({have} available/needed "
            f"with evaluate.straight_tol_m={cfg.straight_tol_m} m among {len(pool)} episodes)"
        )
    return by_class


def make_paper_sequence(pool: Sequence[Goal], cfg: EvaluateConfig) -> SequenceSpec:
    by_class = pool_by_class(pool, cfg)
    used = {c: 0 for c in CLASSES}
    goals = []
    for c in cfg.sequence_pattern:
        goals.append(by_class[c][used[c]])
        used[c] += 1
    return SequenceSpec(PAPER, 0, tuple(goals))


def make_random_sequences(pool: Sequence[Goal], cfg: EvaluateConfig, n_sequences: int) -> list[SequenceSpec]:
    by_class = pool_by_class(pool, cfg)
    need = cfg.class_counts()
    out: list[SequenceSpec] = []
    for s in range(n_sequences // cfg.orders_per_set):
        rng = np.random.default_rng([cfg.seed, s])
        chosen: list[Goal] = []
        for c in CLASSES:
            idx = rng.choice(len(by_class[c]), size=need[c], replace=False)
            chosen.extend(by_class[c][int(i)] for i in sorted(idx))
        for o in range(cfg.orders_per_set):
            perm = rng.permutation(len(chosen))
            out.append(SequenceSpec(RANDOM, len(out) + 1, tuple(chosen[int(i)] for i in perm), s, o))
    return out


def make_sequences(pool: Sequence[Goal], cfg: EvaluateConfig, mode: str) -> list[SequenceSpec]:
    """The paper sequence followed by the mode's random sequences."""
    return [make_paper_sequence(pool, cfg), *make_random_sequences(pool, cfg, cfg.n_random(mode))]


# --------------------------------------------------------------------------- policies


class Policy(Protocol):
    """Batch of raw 78-D observations ``g || s`` -> batch of 6-D desired poses."""

    def __call__(self, observations: np.ndarray) -> np.ndarray: ...


def make_observation(goal: np.ndarray, shape: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Eq. (3): ``[q^d (36) || q^c (36), p_l (2), p_r (2), o_l, o_r]`` (goal first)."""
    return np.concatenate([np.ravel(goal), np.ravel(shape), poses_to_action(left, right)]).astype(np.float64)


class TorchScriptPolicy:
    """A trained actor exported as TorchScript (scalers inside), loaded on CPU."""

    def __init__(self, path: Path) -> None:
        import torch

        self.path = Path(path)
        if not self.path.is_file():
            raise PolicyError(f"{self.path}: policy file not found")
        try:
            self._module = torch.jit.load(str(self.path), map_location="cpu")
        except Exception as exc:  # torch raises RuntimeError/ValueError on a bad archive
            raise PolicyError(f"{self.path}: not a loadable TorchScript policy ({type(exc).__name__}: {exc})") from exc
        self._module.eval()
        self._torch = torch
        probe = np.zeros((2, OBS_DIM))
        try:
            out = self._forward(probe)
        except Exception as exc:
            raise PolicyError(
                f"{self.path}: policy does not accept a (batch, {OBS_DIM}) observation ({type(exc).__name__}: {exc})"
            ) from exc
        if out.shape != (2, ACTION_DIM):
            raise PolicyError(
                f"{self.path}: policy maps (2, {OBS_DIM}) observations to {tuple(out.shape)}, expected (2, {ACTION_DIM})"
            )

    def _forward(self, observations: np.ndarray) -> np.ndarray:
        torch = self._torch
        # One thread: a batch-1 MLP gains nothing from intra-op parallelism, and on a
        # shared 2-core machine OpenMP spinning made each call 18 ms instead of 0.13 ms.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.no_grad():
                out = self._module(torch.as_tensor(np.asarray(observations, dtype=np.float32)))
        finally:
            torch.set_num_threads(threads)
        if not isinstance(out, torch.Tensor):
            raise TypeError(f"returned {type(out).__name__}, not a tensor")
        return out.detach().cpu().numpy().astype(np.float64)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return self._forward(observations)


def load_policy(model: Path) -> TorchScriptPolicy:
    """``<model>/policy.pt`` (or the file itself)."""
    model = Path(model)
    return TorchScriptPolicy(model / "policy.pt" if model.is_dir() or model.suffix != ".pt" else model)


def read_model_info(model: Path) -> dict[str, Any]:
    """The run spec of ``<model>/config.json`` (pipeline.train: ``run`` holds material,
    ratio, alpha, seed, strategy, study; ``mlflow_run_id`` the training run), flattened;
    ``{}`` when absent."""
    path = Path(model) / "config.json"
    if not path.exists():
        return {}
    try:
        info = json.loads(path.read_text())
    except ValueError as exc:
        raise EvaluationError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(info, dict):
        raise EvaluationError(f"{path}: expected a JSON object")
    spec = info.get("run")
    flat = {k: v for k, v in info.items() if not isinstance(v, Mapping)}
    if isinstance(spec, Mapping):
        flat.update({"run_name" if k == "run" else k: v for k, v in spec.items()})
    return flat


def train_run_id(info: Mapping[str, Any]) -> str | None:
    """The training run's MLflow id (``mlflow_run_id`` of config.json)."""
    value = info.get("mlflow_run_id")
    return value if isinstance(value, str) and value else None


# --------------------------------------------------------------------------- robots and state sources


class EvalRobot(Protocol):
    """A :class:`pipeline.rig.Robot` that can also be brought to the straight start."""

    def observe(self, with_camera: bool = False) -> RobotObservation: ...

    def send_desired(self, left: np.ndarray, right: np.ndarray) -> Any: ...

    def wait(self, duration_s: float) -> None: ...

    def reset_straight(self, x_m: float = 0.5) -> None: ...


class OnlineTracker(Protocol):
    """What :func:`pipeline.tracking.make_online_tracker` returns."""

    def reset(self, left_pose: np.ndarray, right_pose: np.ndarray) -> None: ...

    def update(self, rgb: np.ndarray, depth_m: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray: ...


class NoisyDepthRobot:
    """Adds the camera's depth noise (``sim.camera.depth_noise_m``) to a simulated
    robot's frames, as collection does, so online tracking sees what the
    offline tracker saw."""

    def __init__(self, robot: EvalRobot, noise_m: float, seed: int) -> None:
        self.robot, self.noise_m = robot, noise_m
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

    def reset_straight(self, x_m: float = 0.5) -> None:
        self.robot.reset_straight(x_m)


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


def load_online_tracker(params: Path, material: str, camera: CameraConfig) -> OnlineTracker:
    """The project's online tracker, configured by the ``tracker`` section of ``params``."""
    from pipeline.config import load_section
    from pipeline.tracking import TrackerConfig, make_online_tracker

    return make_online_tracker(load_section(TrackerConfig, "tracker", params), material, camera)


# --------------------------------------------------------------------------- rollout


@dataclass(frozen=True)
class RolloutContext:
    """Everything a rollout needs besides the policy, robot and sequence."""

    cfg: EvaluateConfig
    log_cfg: LogConfig
    workspace: Workspace
    policy_name: str
    material: str
    mode: str
    camera: CameraConfig
    ground_truth: Callable[[], np.ndarray] | None = None  # (K, 3) centreline, sim only
    pose_z_m: float = 0.0


def _check_action(action: Any, what: str) -> np.ndarray:
    arr = np.asarray(action, dtype=np.float64)
    if arr.shape != (1, ACTION_DIM):
        raise PolicyError(f"{what}: policy returned shape {arr.shape}, expected (1, {ACTION_DIM})")
    if not np.isfinite(arr).all():
        raise PolicyError(f"{what}: policy returned a non-finite action {arr[0].tolist()}")
    return arr[0]


class _SequenceLogger:
    """The 20 Hz tick of one evaluation log (topic contract of pipeline.logs)."""

    def __init__(self, writer: LogWriter, ctx: RolloutContext, episode: int) -> None:
        self.writer, self.ctx, self.episode = writer, ctx, episode
        self.topics = ctx.log_cfg.topics
        self.K = ctx.camera.intrinsics()

    def tick(self, obs: RobotObservation, cmd: tuple[np.ndarray, np.ndarray], shape_event: np.ndarray | None) -> None:
        t_ns = int(round(obs.time_s * 1e9))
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


def run_sequence(
    robot: EvalRobot, policy: Policy, spec: SequenceSpec, source: ShapeSource, ctx: RolloutContext, log_path: Path
) -> Path:
    """Run one sequence from the straight start and record it; returns the committed log."""
    cfg, log_cfg = ctx.cfg, ctx.log_cfg
    ticks_per_query = int(round(log_cfg.rate_hz / cfg.policy_rate_hz))
    ticks_per_camera = int(round(log_cfg.rate_hz / log_cfg.camera_rate_hz))
    camera = source.needs_camera or (ctx.mode == "sim" and cfg.sim_log_camera)
    dt_s = 1.0 / log_cfg.rate_hz
    robot.reset_straight(cfg.start_x_m)
    obs = robot.observe(with_camera=camera)
    first_shape = source.start(obs)
    cmd = (ctx.workspace.clip_pose(obs.left_pose, "left"), ctx.workspace.clip_pose(obs.right_pose, "right"))
    with LogWriter(log_path, log_cfg) as writer:
        log = _SequenceLogger(writer, ctx, spec.index)
        t_ns = int(round(obs.time_s * 1e9))
        rot, trans = ctx.camera.optical_pose()
        writer.write_tf_static(t_ns, rot, trans)
        log.event(
            t_ns,
            {
                "type": "start",
                "mode": "evaluate",
                "sequence": spec.kind,
                "set": spec.set_index,
                "order": spec.order_index,
                "policy": ctx.policy_name,
                "material": ctx.material,
                "eval_mode": ctx.mode,
                "hold_s": cfg.hold_s,
                "policy_rate_hz": cfg.policy_rate_hz,
            },
        )
        log.tick(obs, cmd, first_shape)
        tick = 0
        step = 0
        for j, goal in enumerate(spec.goals):
            log.event(
                int(round(obs.time_s * 1e9)),
                {
                    "type": "goal",
                    "index": j,
                    "source_episode": goal.episode,
                    "curvature": goal.curvature,
                    "shape": goal.shape.ravel().tolist(),
                },
            )
            for _ in range(cfg.queries_per_goal):
                where = f"{spec.name} sequence, policy step {step} (goal {j}, test episode {goal.episode}, t={obs.time_s:.2f} s)"
                observation = make_observation(goal.shape, source.current(), obs.left_pose, obs.right_pose)
                action = _check_action(policy(observation[None]), where)
                left, right = action_to_poses(action)
                robot.send_desired(left, right)
                cmd = (ctx.workspace.clip_pose(left, "left"), ctx.workspace.clip_pose(right, "right"))
                log.event(int(round(obs.time_s * 1e9)), {"type": "target", "left": cmd[0].tolist(), "right": cmd[1].tolist()})
                for _ in range(ticks_per_query):
                    try:
                        robot.wait(dt_s)
                    except SimUnstableError as exc:
                        raise EvaluationError(f"{where}: simulation became unstable ({exc}); no metrics written") from exc
                    tick += 1
                    obs = robot.observe(with_camera=camera and tick % ticks_per_camera == 0)
                    log.tick(obs, cmd, source.update(obs))
                step += 1
        log.event(int(round(obs.time_s * 1e9)), {"type": "end"})
        writer.commit()
    return Path(log_path)


# --------------------------------------------------------------------------- reading logs


@dataclass
class GoalWindow:
    index: int
    episode: int
    curvature: str | None
    shape: np.ndarray  # (18, 2)
    start_ns: int
    end_ns: int = -1


@dataclass
class SequenceLog:
    """One evaluation log, decoded (times in ns, shapes (T, 18, 2), poses (T, 3))."""

    path: Path
    kind: str
    index: int
    set_index: int | None
    order_index: int | None
    policy: str | None
    material: str | None
    eval_mode: str | None
    start_ns: int
    end_ns: int
    goals: list[GoalWindow]
    pose_times_ns: np.ndarray
    left: np.ndarray
    right: np.ndarray
    gt_times_ns: np.ndarray | None = None
    gt_shapes: np.ndarray | None = None
    tracked_times_ns: np.ndarray | None = None
    tracked_shapes: np.ndarray | None = None
    camera_times_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    camera_jpegs: list[bytes] = field(default_factory=list)

    @property
    def name(self) -> str:
        return sequence_name(self.kind, self.index)

    def shapes(self, source: str) -> tuple[np.ndarray, np.ndarray] | None:
        if source == "tracked" and self.tracked_shapes is not None:
            return self.tracked_times_ns, self.tracked_shapes  # type: ignore[return-value]
        if source == "ground_truth" and self.gt_shapes is not None:
            return self.gt_times_ns, self.gt_shapes  # type: ignore[return-value]
        return None

    @property
    def default_source(self) -> str:
        return "tracked" if self.tracked_shapes is not None else "ground_truth"


def _centreline_xy(msg: Any) -> np.ndarray:
    """(K, 2) of a decoded PoseArray; ingest's fast CDR path yields ``positions`` (K, 3)."""
    if hasattr(msg, "positions"):
        return np.asarray(msg.positions, dtype=np.float64)[:, :2]
    return np.array([[p.position.x, p.position.y] for p in msg.poses], dtype=np.float64)


def read_sequence_log(path: Path, log_cfg: LogConfig, with_images: bool = False) -> SequenceLog:
    """Decode one evaluation log; errors name the file (and the goal)."""
    from pipeline.ingest import LogReader

    path = Path(path)
    topics = log_cfg.topics
    reader = LogReader(path, topics)
    start: dict[str, Any] | None = None
    end_ns: int | None = None
    goals: list[GoalWindow] = []
    pose: dict[str, list[tuple[int, np.ndarray]]] = {topics.left_pose: [], topics.right_pose: []}
    gt: list[tuple[int, np.ndarray]] = []
    tracked: list[tuple[int, np.ndarray]] = []
    cam_t: list[int] = []
    cam: list[bytes] = []
    try:
        for m in reader:
            if m.topic == topics.events:
                try:
                    event = json.loads(m.msg.data)
                    etype = event["type"]
                except (ValueError, KeyError, TypeError) as exc:
                    raise EvaluationError(f"{path}: malformed event at log_time {m.log_time_ns} ({exc})") from exc
                if etype == "start":
                    start, goals, end_ns = event | {"_t": m.stamp_ns}, [], None
                elif etype == "goal":
                    j = int(event.get("index", len(goals)))
                    what = f"{path}: goal {j} (test episode {event.get('source_episode')})"
                    shape = check_shape(event.get("shape", []), what)
                    if goals:
                        goals[-1].end_ns = m.stamp_ns
                    goals.append(GoalWindow(j, int(event.get("source_episode", -1)), event.get("curvature"), shape, m.stamp_ns))
                elif etype == "shape":
                    tracked.append((m.stamp_ns, check_shape(event.get("shape", []), f"{path}: tracked shape at {m.stamp_ns} ns")))
                elif etype == "end":
                    end_ns = m.stamp_ns
            elif m.topic in pose:
                pose[m.topic].append((m.stamp_ns, pose_from_msg(m.msg)))
            elif m.topic == topics.ground_truth:
                gt.append((m.stamp_ns, resample_polyline(_centreline_xy(m.msg), N_POINTS)))
            elif m.topic == topics.color and with_images:
                cam_t.append(m.stamp_ns)
                cam.append(bytes(m.msg.data))
    except DataError:
        raise
    except Exception as exc:  # a file that is not MCAP at all, bad framing before any message
        raise EvaluationError(f"{path}: unreadable evaluation log ({type(exc).__name__}: {exc})") from exc
    if reader.damage:
        raise EvaluationError(f"{path}: damaged log ({reader.damage[0].reason}); cannot score it")
    if start is None:
        raise EvaluationError(f"{path}: no start event on {topics.events}; not an evaluation log")
    if not goals:
        raise EvaluationError(f"{path}: no goal events on {topics.events}")
    if end_ns is None:
        raise EvaluationError(f"{path}: no end event (the evaluation was cut short)")
    goals[-1].end_ns = end_ns
    if not gt and not tracked:
        raise EvaluationError(f"{path}: neither ground-truth centreline ({topics.ground_truth}) nor tracked shape events")

    def stack(samples: list[tuple[int, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        samples = sorted(samples, key=lambda s: s[0])
        return np.array([s[0] for s in samples], np.int64), np.stack([s[1] for s in samples])

    lt, left = stack(pose[topics.left_pose]) if pose[topics.left_pose] else (np.zeros(0, np.int64), np.zeros((0, 3)))
    rt, right = stack(pose[topics.right_pose]) if pose[topics.right_pose] else (lt, left)
    n = min(len(lt), len(rt))
    gt_t, gt_s = stack(gt) if gt else (None, None)
    tr_t, tr_s = stack(tracked) if tracked else (None, None)
    kind = start.get("sequence", PAPER if path.stem == PAPER else RANDOM)
    return SequenceLog(
        path=path,
        kind=str(kind),
        index=int(start.get("episode", 0)),
        set_index=start.get("set"),
        order_index=start.get("order"),
        policy=start.get("policy"),
        material=start.get("material"),
        eval_mode=start.get("eval_mode"),
        start_ns=int(start["_t"]),
        end_ns=end_ns,
        goals=goals,
        pose_times_ns=lt[:n],
        left=left[:n],
        right=right[:n],
        gt_times_ns=gt_t,
        gt_shapes=gt_s,
        tracked_times_ns=tr_t,
        tracked_shapes=tr_s,
        camera_times_ns=np.array(cam_t, np.int64),
        camera_jpegs=cam,
    )


def find_sequence_logs(folder: Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise EvaluationError(f"{folder}: evaluation log folder not found")
    files = sorted(folder.glob("*.mcap"))
    if not files:
        raise EvaluationError(f"{folder}: no *.mcap evaluation logs")
    return files


# --------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class GoalScore:
    index: int
    episode: int
    curvature: str
    goal: np.ndarray  # (18, 2)
    start_shape: np.ndarray  # shape when the goal became active
    reached: np.ndarray  # shape at the end of the window
    rmse_m: float
    goal_bow_m: float
    reached_bow_m: float
    reached_curvature: str

    @property
    def sign_reached(self) -> bool | None:
        """For a curved goal: was its curvature class reached? ``None`` for straight goals."""
        return None if self.curvature == "straight" else self.reached_curvature == self.curvature

    def inversion_required(self, straight_tol_m: float) -> bool:
        opposite = {"convex": "concave", "concave": "convex"}.get(self.curvature)
        return opposite is not None and curvature_class(self.start_shape, straight_tol_m) == opposite


@dataclass(frozen=True)
class SequenceScore:
    kind: str
    index: int
    set_index: int | None
    order_index: int | None
    source: str
    path: Path
    goals: tuple[GoalScore, ...]

    @property
    def rmse(self) -> np.ndarray:
        return np.array([g.rmse_m for g in self.goals])


def _sample_at(times_ns: np.ndarray, shapes: np.ndarray, t_ns: int, what: str) -> np.ndarray:
    i = int(np.searchsorted(times_ns, t_ns, side="right")) - 1
    if i < 0:
        raise EvaluationError(f"{what}: no shape sample at or before t={t_ns * 1e-9:.3f} s")
    return np.asarray(shapes[i])


def score_sequence(log: SequenceLog, straight_tol_m: float, source: str | None = None) -> SequenceScore:
    """Eq. (2) RMSE of each goal against the last shape at or before its window's end."""
    source = source or log.default_source
    series = log.shapes(source)
    if series is None:
        raise EvaluationError(f"{log.path}: no {source} shapes to score")
    times, shapes = series
    scores = []
    for w in log.goals:
        what = f"{log.path}: goal {w.index} (test episode {w.episode})"
        reached = _sample_at(times, shapes, w.end_ns, what)
        start = _sample_at(times, shapes, w.start_ns, what)
        curvature = w.curvature if w.curvature in CLASSES else curvature_class(w.shape, straight_tol_m)
        scores.append(
            GoalScore(
                index=w.index,
                episode=w.episode,
                curvature=str(curvature),
                goal=w.shape,
                start_shape=start,
                reached=reached,
                rmse_m=float(rmse(w.shape, reached)),
                goal_bow_m=signed_bow(w.shape),
                reached_bow_m=signed_bow(reached),
                reached_curvature=curvature_class(reached, straight_tol_m),
            )
        )
    return SequenceScore(log.kind, log.index, log.set_index, log.order_index, source, log.path, tuple(scores))


def rmse_stats(values: Iterable[float]) -> dict[str, float | None]:
    """mean / population std / min / max (Table I), ``None`` when empty."""
    arr = np.asarray(list(values), dtype=np.float64)
    if arr.size == 0:
        return {"rmse_mean": None, "rmse_std": None, "rmse_min": None, "rmse_max": None}
    return {
        "rmse_mean": float(arr.mean()),
        "rmse_std": float(arr.std()),
        "rmse_min": float(arr.min()),
        "rmse_max": float(arr.max()),
    }


def _share(flags: Iterable[bool | None]) -> float | None:
    vals = [bool(f) for f in flags if f is not None]
    return float(np.mean(vals)) if vals else None


def inversion_metrics(goals: Sequence[GoalScore], straight_tol_m: float) -> dict[str, float | None]:
    required = [g.sign_reached for g in goals if g.inversion_required(straight_tol_m)]
    return {
        "inversion_success": _share(g.sign_reached for g in goals),
        "inversion_success_required": _share(required),
        "n_inversions_required": float(len(required)),
    }


def order_sensitivity(scores: Sequence[SequenceScore]) -> dict[str, float | None]:
    """Std across the orders of one goal set, of each goal's RMSE and of the sequence mean."""
    by_set: dict[int, list[SequenceScore]] = {}
    for s in scores:
        if s.set_index is not None:
            by_set.setdefault(int(s.set_index), []).append(s)
    per_goal, per_seq = [], []
    for seqs in by_set.values():
        if len(seqs) < 2:
            continue
        by_goal: dict[int, list[float]] = {}
        for s in seqs:
            for g in s.goals:
                by_goal.setdefault(g.episode, []).append(g.rmse_m)
        per_goal.append(float(np.mean([np.std(v) for v in by_goal.values() if len(v) >= 2])))
        per_seq.append(float(np.std([s.rmse.mean() for s in seqs])))
    return {
        "order_sensitivity": float(np.mean(per_goal)) if per_goal else None,
        "order_sensitivity_sequence": float(np.mean(per_seq)) if per_seq else None,
    }


def summarise(scores: Sequence[SequenceScore], straight_tol_m: float) -> dict[str, Any]:
    """Paper-sequence and random-sequence statistics of one shape source."""
    paper = [s for s in scores if s.kind == PAPER]
    if len(paper) != 1:
        raise EvaluationError(f"expected exactly one paper-sequence log, got {len(paper)}")
    p = paper[0]
    rand = sorted((s for s in scores if s.kind == RANDOM), key=lambda s: s.index)
    out: dict[str, Any] = {
        "rmse_per_shape": p.rmse.tolist(),
        **rmse_stats(p.rmse),
        **inversion_metrics(p.goals, straight_tol_m),
        "paper_sequence": [
            {
                "index": g.index,
                "episode": g.episode,
                "curvature": g.curvature,
                "rmse_m": g.rmse_m,
                "goal_bow_m": g.goal_bow_m,
                "reached_bow_m": g.reached_bow_m,
                "reached_curvature": g.reached_curvature,
                "sign_reached": g.sign_reached,
                "inversion_required": g.inversion_required(straight_tol_m),
            }
            for g in p.goals
        ],
        "final_shapes": [
            {
                "index": g.index,
                "episode": g.episode,
                "curvature": g.curvature,
                "goal": g.goal.tolist(),
                "reached": g.reached.tolist(),
            }
            for g in p.goals
        ],
    }
    all_goals = [g for s in rand for g in s.goals]
    out["random"] = {
        "n_sequences": len(rand),
        "n_sets": len({s.set_index for s in rand}),
        **rmse_stats(g.rmse_m for g in all_goals),
        "sequence_rmse_mean": [float(s.rmse.mean()) for s in rand],
        **inversion_metrics(all_goals, straight_tol_m),
        **order_sensitivity(rand),
    }
    return out


def build_metrics(
    logs: Sequence[SequenceLog], cfg: EvaluateConfig, mode: str, policy: str, material: str
) -> tuple[dict[str, Any], list[SequenceScore]]:
    """Metrics JSON content of one evaluation, computed from its logs."""
    scores = [score_sequence(log, cfg.straight_tol_m) for log in logs]
    sources = {s.source for s in scores}
    if len(sources) != 1:
        raise EvaluationError(f"evaluation logs mix shape sources {sorted(sources)}")
    metrics: dict[str, Any] = {
        "material": material,
        "policy": policy,
        "mode": mode,
        "shape_source": scores[0].source,
        **summarise(scores, cfg.straight_tol_m),
    }
    if scores[0].source == "tracked" and all(log.gt_shapes is not None for log in logs):
        gt_scores = [score_sequence(log, cfg.straight_tol_m, "ground_truth") for log in logs]
        gt = summarise(gt_scores, cfg.straight_tol_m)
        gt.pop("final_shapes")
        paper_tr = next(s for s in scores if s.kind == PAPER)
        paper_gt = next(s for s in gt_scores if s.kind == PAPER)
        gt["tracking_rmse_at_window_end_m"] = [
            float(rmse(a.reached, b.reached)) for a, b in zip(paper_tr.goals, paper_gt.goals, strict=True)
        ]
        gt["reached_ground_truth"] = [g.reached.tolist() for g in paper_gt.goals]
        metrics["ground_truth"] = gt
    return metrics, scores


# --------------------------------------------------------------------------- orchestration


@dataclass(frozen=True)
class EvaluationResult:
    metrics: dict[str, Any]
    logs: list[SequenceLog]
    scores: list[SequenceScore]


RrdWriter = Callable[[Sequence[SequenceLog], Sequence[SequenceScore], Path], Path]


def _clear_logs(log_dir: Path) -> None:
    """Old sequence logs of this evaluation would be scored with the new ones."""
    for pattern in (f"{PAPER}.mcap*", f"{RANDOM}_*.mcap*"):
        for old in log_dir.glob(pattern):
            old.unlink()


def run_evaluation(
    robot: EvalRobot,
    policy: Policy,
    source: ShapeSource,
    sequences: Sequence[SequenceSpec],
    ctx: RolloutContext,
    log_dir: Path,
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """Roll out every sequence into ``log_dir`` (``paper.mcap``, ``random_000.mcap``, ...)."""
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    _clear_logs(log_dir)
    paths = []
    for spec in sequences:
        t0 = time.perf_counter()
        paths.append(run_sequence(robot, policy, spec, source, ctx, log_dir / f"{spec.name}.mcap"))
        if progress is not None:
            progress(f"{spec.name}: {time.perf_counter() - t0:.1f} s")
    return paths


def score_logs(
    paths: Sequence[Path],
    cfg: EvaluateConfig,
    log_cfg: LogConfig,
    mode: str | None,
    policy: str | None,
    material: str | None,
    with_images: bool,
) -> EvaluationResult:
    """Read and score evaluation logs (this evaluation's or recorded elsewhere)."""
    logs = [read_sequence_log(p, log_cfg, with_images=with_images) for p in paths]
    first = logs[0]
    metrics, scores = build_metrics(
        logs,
        cfg,
        mode or first.eval_mode or "unknown",
        policy or first.policy or "unknown",
        material or first.material or "unknown",
    )
    return EvaluationResult(metrics, logs, scores)


def write_outputs(
    result: EvaluationResult,
    out_json: Path,
    rrd: Path | None,
    write_rrd: RrdWriter | None,
    extra: Mapping[str, Any],
) -> dict[str, Any]:
    """The metric file (atomically) and the Rerun recording; returns the metrics written."""
    metrics = {**result.metrics, **extra, "logs": [str(log.path) for log in result.logs]}
    if rrd is not None and write_rrd is not None:
        metrics["rrd"] = str(write_rrd(result.logs, result.scores, Path(rrd)))
    _check_finite(metrics)
    atomic_write_json(Path(out_json), metrics)
    return metrics


def _check_finite(metrics: Mapping[str, Any]) -> None:
    for key in ("rmse_mean", "rmse_std", "rmse_min", "rmse_max"):
        v = metrics.get(key)
        if v is None or not math.isfinite(v):
            raise EvaluationError(f"metric {key} is {v!r}; not writing the metric file")


def mlflow_metrics(metrics: Mapping[str, Any], prefix: str) -> dict[str, float]:
    """Scalar metrics for MLflow, grouped under ``prefix/`` (e.g. ``eval_sim/rmse_mean``)."""
    out: dict[str, float] = {}
    for key in ("rmse_mean", "rmse_std", "rmse_min", "rmse_max", "inversion_success", "inversion_success_required"):
        if metrics.get(key) is not None:
            out[f"{prefix}/{key}"] = float(metrics[key])
    for i, v in enumerate(metrics.get("rmse_per_shape", [])):
        out[f"{prefix}/rmse_shape_{i}"] = float(v)
    rand = metrics.get("random", {})
    for key in (
        "rmse_mean",
        "rmse_std",
        "rmse_min",
        "rmse_max",
        "inversion_success",
        "order_sensitivity",
        "order_sensitivity_sequence",
    ):
        if rand.get(key) is not None:
            out[f"{prefix}/random_{key}"] = float(rand[key])
    gt = metrics.get("ground_truth")
    if isinstance(gt, Mapping):
        for key in ("rmse_mean", "rmse_std"):
            if gt.get(key) is not None:
                out[f"{prefix}/gt_{key}"] = float(gt[key])
    if metrics.get("wall_s") is not None:
        out[f"{prefix}/wall_s"] = float(metrics["wall_s"])
    return out


def resolved_config(cfg: EvaluateConfig, **more: Any) -> dict[str, Any]:
    return {"evaluate": to_dict(cfg), **{k: to_dict(v) for k, v in more.items()}}


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ConfigError(f"--mode: must be one of {list(MODES)}, got {mode!r}")
    return mode


# --------------------------------------------------------------------------- one evaluation, end to end


@dataclass(frozen=True)
class EvaluationPaths:
    tracked: Path | None  # tracked folder (goal pool); unused when scoring existing logs
    out_json: Path  # reports/eval/<mode>/<run>.json
    rrd: Path | None  # reports/rerun/<mode>/<run>.rrd
    log_dir: Path  # processed/eval_logs/<mode>/<run>/ (written), or the logs to score


def evaluate_policy(
    policy: Policy,
    policy_name: str,
    material: str,
    mode: str,
    paths: EvaluationPaths,
    sim_cfg: Any,
    rig_cfg: Any,
    log_cfg: LogConfig,
    cfg: EvaluateConfig,
    tracker: OnlineTracker | None = None,
    rig: SimRig | None = None,
    robot: EvalRobot | None = None,
    write_rrd: RrdWriter | None = None,
    extra: Mapping[str, Any] | None = None,
    goal_split: str = "test",
) -> dict[str, Any]:
    """Roll out the paper + random sequences, score them from their logs, write the outputs.

    The robot is ``robot`` if given, else the simulated ``rig`` (a new
    :class:`~pipeline.rig.SimRig` of ``material`` when neither is given). A
    simulated rig also provides the ground truth: sim mode feeds it to the
    policy, robot mode only logs it next to what ``tracker`` made of the
    camera frames. No metric file is written unless every sequence completed.
    """
    check_mode(mode)
    check_against_logs(cfg, log_cfg, sim_cfg.timestep_s)
    if paths.tracked is None:
        raise EvaluationError("evaluation needs a tracked folder (--tracked) for its test goals")
    pool = load_goal_pool(paths.tracked, cfg.straight_tol_m, goal_split)
    sequences = make_sequences(pool, cfg, mode)
    t0 = time.perf_counter()
    owns_rig = rig is None and robot is None
    sim_rig = SimRig(sim_cfg, rig_cfg, material) if owns_rig else rig
    the_robot: EvalRobot = robot if robot is not None else sim_rig  # type: ignore[assignment]
    gt = sim_rig.sim.centreline if sim_rig is not None else None
    try:
        if mode == "sim":
            if sim_rig is None:
                raise EvaluationError("sim mode needs the simulated rig (its ground-truth state)")
            source: ShapeSource = GroundTruthSource(sim_rig.sim.shape)
        else:
            if tracker is None:
                raise EvaluationError("robot mode needs an online tracker")
            source = TrackedSource(tracker)
            if robot is None and sim_cfg.camera.depth_noise_m > 0:
                the_robot = NoisyDepthRobot(the_robot, sim_cfg.camera.depth_noise_m, cfg.seed)
        ctx = RolloutContext(
            cfg=cfg,
            log_cfg=log_cfg,
            workspace=rig_cfg.workspace,
            policy_name=policy_name,
            material=material,
            mode=mode,
            camera=sim_cfg.camera,
            ground_truth=gt,
            pose_z_m=sim_cfg.diameter_m / 2,
        )
        files = run_evaluation(the_robot, policy, source, sequences, ctx, paths.log_dir, progress=logger.info)
    finally:
        if owns_rig and sim_rig is not None:
            sim_rig.sim.close()
    rollout_s = time.perf_counter() - t0
    result = score_logs(files, cfg, log_cfg, mode, policy_name, material, with_images=mode == "robot")
    info = {
        "wall_s": time.perf_counter() - t0,
        "rollout_wall_s": rollout_s,
        "sim_time_s": len(sequences) * cfg.n_shapes * cfg.hold_s,
        "goal_split": goal_split,
        "n_goals": len(pool),
        "goal_classes": {c: sum(g.curvature == c for g in pool) for c in CLASSES},
        "config": resolved_config(cfg),
        **(extra or {}),
    }
    return write_outputs(result, paths.out_json, paths.rrd, write_rrd, info)


def rescore_logs(
    mode: str | None,
    paths: EvaluationPaths,
    log_cfg: LogConfig,
    cfg: EvaluateConfig,
    policy_name: str | None = None,
    material: str | None = None,
    write_rrd: RrdWriter | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Score evaluation logs recorded elsewhere (``--score-logs``) into the same outputs."""
    t0 = time.perf_counter()
    result = score_logs(find_sequence_logs(paths.log_dir), cfg, log_cfg, mode, policy_name, material, with_images=True)
    info = {
        "wall_s": time.perf_counter() - t0,
        "scored_from": str(paths.log_dir),
        "config": resolved_config(cfg),
        **(extra or {}),
    }
    return write_outputs(result, paths.out_json, paths.rrd, write_rrd, info)


# --------------------------------------------------------------------------- stage glue (stages/evaluate_*.py, stages/baseline.py)


@dataclass(frozen=True)
class StageConfigs:
    sim: Any  # pipeline.sim.SimConfig
    rig: Any  # pipeline.rig.RigConfig
    logs: LogConfig
    evaluate: EvaluateConfig


def load_stage_configs(params: Path) -> StageConfigs:
    """The params sections every evaluation stage reads, validated before any work."""
    from pipeline.config import load_section
    from pipeline.rig import RigConfig
    from pipeline.sim import SimConfig

    sim_cfg = load_section(SimConfig, "sim", params)
    log_cfg = load_section(LogConfig, "logs", params)
    cfg = load_section(EvaluateConfig, "evaluate", params)
    check_against_logs(cfg, log_cfg, sim_cfg.timestep_s)
    return StageConfigs(sim_cfg, load_section(RigConfig, "rig", params), log_cfg, cfg)


def add_evaluation_args(parser: Any) -> None:
    parser.add_argument("--tracked", type=Path, help="tracked folder whose split.test goals are the test shapes")
    parser.add_argument("--out", type=Path, required=True, help="metrics JSON (reports/eval/<mode>/<run>.json)")
    parser.add_argument("--rrd", type=Path, help="Rerun recording (reports/rerun/<mode>/<run>.rrd)")
    parser.add_argument("--log-dir", type=Path, help="where the 20 Hz MCAP evaluation logs are written")
    parser.add_argument("--score-logs", type=Path, help="score the evaluation logs in this folder instead of running")
    parser.add_argument(
        "--goal-split",
        choices=GOAL_SPLITS,
        default="test",
        help="goals from split.test (reported) or split.train (for tuning only)",
    )


def record_evaluation(
    metrics: Mapping[str, Any],
    stage: str,
    study: str,
    run_name: str,
    params: Mapping[str, Any],
    inputs: Sequence[Path],
    out_json: Path,
    train_run: str | None,
) -> None:
    """MLflow: an own run in the study's experiment, key metrics onto the training run."""
    from pipeline import experiment

    prefix = f"eval_{metrics['mode']}"
    scalars = mlflow_metrics(metrics, prefix)
    with experiment.stage_run(stage, study, run_name, params, inputs=[p for p in inputs if p is not None]) as run:
        run.log_metrics(scalars)
        for i, v in enumerate(metrics.get("rmse_per_shape", [])):
            run.log_metrics({f"{prefix}/rmse_per_shape": v}, step=i)
        run.log_artifact(out_json)
    if train_run:
        experiment.log_metrics_to_run(train_run, scalars)


def evaluate_trained_run(
    mode: str,
    params: Path,
    run: str,
    model: Path,
    paths: EvaluationPaths,
    score_logs_only: bool,
    material: str | None = None,
    study: str | None = None,
    write_rrd: RrdWriter | None = None,
    tracker_factory: Callable[[Path, str, CameraConfig], OnlineTracker] | None = None,
    goal_split: str = "test",
) -> dict[str, Any]:
    """``evaluate_<mode>@<run>``: a training run's policy on the protocol, scored and recorded."""
    from pipeline.config import check_material, flatten

    cfgs = load_stage_configs(params)
    info = read_model_info(model)
    material = check_material(str(material or info.get("material", "")), "material (config.json or --material)")
    cfgs.sim.material(material)
    study = study or str(info.get("study") or "evaluation")
    stage = f"evaluate_{mode}"
    train_info: dict[str, Any] = {k: info[k] for k in ("ratio", "alpha", "seed", "study", "strategy") if k in info}
    extra: dict[str, Any] = {"run": run, "model": str(model), "train": train_info}
    if score_logs_only:
        metrics = rescore_logs(mode, paths, cfgs.logs, cfgs.evaluate, run, material, write_rrd, extra)
    else:
        policy = load_policy(model)
        tracker = None
        if mode == "robot":
            tracker = (tracker_factory or load_online_tracker)(params, material, cfgs.sim.camera)
        metrics = evaluate_policy(
            policy,
            run,
            material,
            mode,
            paths,
            cfgs.sim,
            cfgs.rig,
            cfgs.logs,
            cfgs.evaluate,
            tracker=tracker,
            write_rrd=write_rrd,
            extra=extra,
            goal_split=goal_split,
        )
    mlflow_params: dict[str, Any] = {
        "material": material,
        "run": run,
        "mode": mode,
        "goal_split": goal_split,
        **train_info,
        **flatten(cfgs.evaluate, "evaluate"),
    }
    inputs = [Path(model)] + ([paths.tracked] if paths.tracked is not None else [])
    from pipeline import experiment

    # Only test-goal results are the run's evaluation; train-goal ones are for tuning.
    reported = goal_split == "test"
    train_run = (train_run_id(info) or experiment.find_run_id(study, run, stage="train")) if reported else None
    name = f"{stage}-{run}" if reported else f"{stage}-{run}-{goal_split}-goals"
    record_evaluation(metrics, stage, study, name, mlflow_params, inputs, paths.out_json, train_run)
    return metrics


def run_evaluation_stage(mode: str, description: str | None, argv: Sequence[str] | None = None) -> None:
    """The shared ``main`` of ``stages/evaluate_sim.py`` and ``stages/evaluate_robot.py``."""
    from pipeline.stage import make_parser
    from pipeline.viz import write_evaluation_rrd

    parser = make_parser(description or "")
    parser.add_argument("--run", required=True, help="training run name (processed/models/<run>)")
    parser.add_argument("--model", type=Path, required=True, help="model folder with policy.pt and config.json")
    parser.add_argument("--material", help="override config.json's material")
    parser.add_argument("--study", help="MLflow experiment (default: config.json's study)")
    add_evaluation_args(parser)
    args = parser.parse_args(argv)
    log_dir = args.score_logs or args.log_dir
    if log_dir is None:
        parser.error("one of --log-dir or --score-logs is required")
    paths = EvaluationPaths(args.tracked, args.out, args.rrd, log_dir)
    m = evaluate_trained_run(
        mode, args.params, args.run, args.model, paths, args.score_logs is not None, args.material, args.study,
        write_evaluation_rrd, goal_split=args.goal_split,
    )  # fmt: skip
    rand = m["random"]
    random_mean = rand["rmse_mean"] if rand["rmse_mean"] is None else round(rand["rmse_mean"], 4)
    print(
        f"{args.run} ({m['material']}, {mode}): paper RMSE {m['rmse_mean']:.4f} ± {m['rmse_std']:.4f} m "
        f"[{m['rmse_min']:.4f}, {m['rmse_max']:.4f}], inversion {m['inversion_success']}; "
        f"{rand['n_sequences']} random: {random_mean} m; wall {m['wall_s']:.1f} s"
    )
