"""What evaluation can evaluate: policies and the sources that name and build them.

A :class:`Policy` maps a batch of raw 78-D observations ``g || s``
(:mod:`pipeline.core.mdp`, eq. 3) to a batch of 6-D desired gripper poses
``[xl, yl, xr, yr, yaw_l, yaw_r]``. Four kinds share the protocol, so one
rollout loop, controller and set of limits serve them all:

* a trained actor, ``processed/models/<group>/<run>/``, rebuilt as data from
  ``policy_weights.npz`` and ``config.json``'s ``policy`` entry
  (:func:`load_policy`, :mod:`pipeline.train.actor`); its ``policy.pt`` is
  TorchScript, a program, and is never loaded here. Its run spec is read from
  ``config.json`` (:func:`read_model_info`);
* Berenson's diminishing-rigidity servo (:class:`DiminishingRigidityPolicy`,
  the math in :mod:`pipeline.evaluation.servo`), the paper's baseline (§IV-A);
* reference policies: :func:`do_nothing` holds the start poses (it returns
  the measured poses of its observation), so its RMSE is the distance of
  each goal from where the DLO already is (the floor every controller must
  beat); :class:`EndPoseReplay` commands, for the active goal, the gripper
  poses measured at the end of the goal's source episode, open loop from
  wherever the sequence is (it reads the goal part of the observation and
  looks the goal up in the pool it was built from): a pose-only controller
  that ignores the path, not an upper bound; :class:`ReplayPolicy` sends the
  source episode's recorded commands, at their recorded times, and is meant
  for the ``from_source`` protocol, where it starts from the source's
  recorded state and must reproduce the goal (the rig is deterministic);
  the simulator planner (:mod:`pipeline.evaluation.planner`) is the upper
  reference: it plans on copies of the live simulator.

A :class:`PolicySource` is a policy to evaluate together with its name (the
``policy`` of the logs and metrics), material and what the metrics file
records about it (``info``, and ``results_info`` computed from its own
scores: the end-pose replay's per-goal ``reachability``); ``make(pool)`` builds
the policy only when a rollout needs it (re-scoring logs loads nothing). :func:`trained_source`,
:func:`baseline_source` and :func:`reference_source` make the sources of the
evaluation stages.

Importing this module is light: torch is imported when a trained actor is
loaded.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from pipeline.core.config import to_dict
from pipeline.core.mdp import ACTION_DIM, OBS_DIM, SHAPE_DIM, split_observation
from pipeline.core.workspace import poses_to_action
from pipeline.evaluation.config import EvaluateConfig, EvaluationError, PolicyError
from pipeline.evaluation.metrics import reachability
from pipeline.evaluation.protocol import Goal
from pipeline.evaluation.servo import BaselineConfig, servo_step
from pipeline.train.actor import ActorFileError, load_actor
from pipeline.train.runs import CONFIG_FILE

TRAIN_INFO_KEYS = ("ratio", "alpha", "seed", "study", "strategy")  # the run spec's sweep axes, as metrics record them
REFERENCE_POLICIES = ("do_nothing", "end_pose_replay", "replay")
PLANNER = "sim_planner"
REPLAY_PROTOCOLS = ("from_source",)  # where replaying a source's commands starts from the source's state
BASELINE = "baseline"
NON_LEARNED = (BASELINE, *REFERENCE_POLICIES, PLANNER)  # what the baseline stage evaluates: <name>-<material>


class Policy(Protocol):
    """Batch of raw 78-D observations ``g || s`` -> batch of 6-D desired poses."""

    def __call__(self, observations: np.ndarray) -> np.ndarray: ...


def check_batch(observations: np.ndarray, who: str) -> np.ndarray:
    """``observations`` as a float (batch, 78) array, or ValueError naming the policy."""
    obs = np.asarray(observations, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[1] != OBS_DIM:
        raise ValueError(f"{who}: expected (batch, {OBS_DIM}) observations, got {obs.shape}")
    return obs


class TrainedPolicy:
    """A trained actor rebuilt from its model folder's data (weights and config.json), on CPU.

    Never executes ``policy.pt``: TorchScript can read and write files
    (``torch.from_file``), so a planted one would run with evaluation's rights."""

    def __init__(self, model: Path) -> None:
        import torch

        self.model = Path(model)
        try:
            # Shapes are checked against the spec here: the actor maps (B, 78) to (B, 6) by construction.
            self._actor = load_actor(self.model)
        except (ActorFileError, OSError) as exc:  # OSError: a missing or unreadable file, named in the message
            raise PolicyError(str(exc)) from None
        self._torch = torch

    def _forward(self, observations: np.ndarray) -> np.ndarray:
        torch = self._torch
        # One thread: a batch-1 MLP gains nothing from intra-op parallelism, and on a
        # shared 2-core machine OpenMP spinning made each call 18 ms instead of 0.13 ms.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.no_grad():
                out = self._actor(torch.as_tensor(np.asarray(observations, dtype=np.float32)))
        finally:
            torch.set_num_threads(threads)
        return out.numpy().astype(np.float64)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return self._forward(check_batch(observations, str(self.model)))


def load_policy(model: Path) -> TrainedPolicy:
    """The trained actor of the model folder ``model`` (a file inside it, such as ``policy.pt``, names its folder)."""
    model = Path(model)
    return TrainedPolicy(model.parent if model.is_file() else model)


def read_model_info(model: Path) -> dict[str, Any]:
    """The run spec of ``<model>/config.json`` (pipeline.train.d3rlpy_backend: ``run`` holds material,
    ratio, alpha, seed, strategy, study; ``mlflow_run_id`` the training run), flattened;
    ``{}`` when absent."""
    path = Path(model) / CONFIG_FILE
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


def train_info(model_info: Mapping[str, Any]) -> dict[str, Any]:
    """The sweep axes of a model's run spec (the ``train`` entry of its metrics)."""
    return {k: model_info[k] for k in TRAIN_INFO_KEYS if k in model_info}


def train_run_id(info: Mapping[str, Any]) -> str | None:
    """The training run's MLflow id (``mlflow_run_id`` of config.json)."""
    value = info.get("mlflow_run_id")
    return value if isinstance(value, str) and value else None


class DiminishingRigidityPolicy:
    """Berenson's servo as a policy: (B, 78) observations -> (B, 6) desired poses (unlimited: the
    command layer limits them, as every policy's)."""

    def __init__(self, cfg: BaselineConfig, period_s: float) -> None:
        self.cfg, self.period_s = cfg, period_s

    def act(self, goal: np.ndarray, shape: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """One observation's desired poses, in action order."""
        return poses_to_action(*servo_step(goal, shape, left, right, self.cfg, self.period_s))

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        obs = split_observation(check_batch(observations, "baseline"))
        n = len(obs.goal)
        if n == 0:
            return np.zeros((0, ACTION_DIM))
        return np.stack([self.act(obs.goal[i], obs.shape[i], obs.left[i], obs.right[i]) for i in range(n)])


def make_baseline_policy(cfg: BaselineConfig, policy_rate_hz: float) -> DiminishingRigidityPolicy:
    return DiminishingRigidityPolicy(cfg, 1.0 / policy_rate_hz)


def do_nothing(observations: np.ndarray) -> np.ndarray:
    """Reference policy: command the measured poses, i.e. hold the start poses."""
    obs = split_observation(check_batch(observations, "do_nothing"))
    return poses_to_action(obs.left, obs.right)


class EndPoseReplay:
    """Reference policy: the gripper poses that ended the active goal's source episode.

    The active goal is found by its shape in the observation, which must be
    one of the pool's goals (the rollout passes them unchanged)."""

    def __init__(self, goals: Sequence[Goal], tol_m: float = 1e-9) -> None:
        missing = [g.episode for g in goals if g.end_left is None or g.end_right is None]
        if not goals or missing:
            raise PolicyError(f"end-pose replay: no end poses for the goals of episodes {missing or '(empty pool)'}")
        self.episodes = [g.episode for g in goals]
        self._shapes = np.stack([np.ravel(g.shape) for g in goals])  # (G, 36)
        self._actions = np.stack([poses_to_action(g.end_left, g.end_right) for g in goals])  # type: ignore[arg-type]
        self.tol_m = tol_m

    def goal_index(self, goals: np.ndarray) -> np.ndarray:
        """Pool index of each (B, 36) goal; PolicyError for a goal not in the pool."""
        dist = np.abs(goals[:, None, :] - self._shapes[None]).max(axis=2)  # (B, G)
        best = dist.argmin(axis=1)
        off = dist[np.arange(len(goals)), best] > self.tol_m
        if off.any():
            raise PolicyError(
                f"end-pose replay: the goal of observation {int(np.argmax(off))} is none of the pool's goals "
                f"(closest off by {float(dist[np.argmax(off)].min()):.3g} m)"
            )
        return best

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        goals = split_observation(check_batch(observations, "end_pose_replay")).goal
        return self._actions[self.goal_index(goals.reshape(len(goals), SHAPE_DIM))].copy()


class ReplayPolicy:
    """Reference policy: the active goal's source episode's recorded commands, at their recorded times.

    At each query it returns the command the source episode had at the same time since its start (the
    last 10 Hz frame at or before it; after the episode, its last command). Told about each goal by
    ``start_goal``; needs the goal's ``commands`` (test goals have them)."""

    def __init__(self, policy_rate_hz: float) -> None:
        self.period_s = 1.0 / policy_rate_hz
        self._commands: np.ndarray | None = None
        self._episode = -1
        self._query = 0

    def start_goal(self, goal: Goal, robot: Any, hold_s: float) -> None:
        if goal.commands is None or len(goal.commands) == 0:
            raise PolicyError(f"replay: the goal of episode {goal.episode} has no recorded commands")
        self._commands, self._episode, self._query = np.asarray(goal.commands, dtype=np.float64), goal.episode, 0

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        obs = check_batch(observations, "replay")
        if self._commands is None:
            raise PolicyError("replay: queried before its goal was set (start_goal)")
        if len(obs) != 1:
            raise PolicyError(f"replay: one observation per query, got {len(obs)}")
        t = self._query * self.period_s
        self._query += 1
        row = int(recorded_rows(self._commands, np.array([t]))[0])
        return self._commands[row, 1:][None].copy()


REPLAY_TIME_TOL_S = 1e-9  # a query at a frame's time gets that frame's command


def recorded_rows(commands: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Row of the recorded command active at each time since the first row (``commands`` (T, 7) with
    ``t_s`` first, sorted): the last row at or before it; after the episode, its last. The one rule of
    the replay reference and the planner's ``recorded`` candidate."""
    return np.maximum(np.searchsorted(commands[:, 0] - commands[0, 0], times + REPLAY_TIME_TOL_S, side="right") - 1, 0)


# What a source adds to its metrics from its own scores: (metrics, evaluate section) -> entries.
ResultsInfo = Callable[[Mapping[str, Any], EvaluateConfig], Mapping[str, Any]]


@dataclass(frozen=True)
class PolicySource:
    """A policy to evaluate: its name in logs and metrics, its material, how to build it
    from the goal pool, and what its metrics file records about it."""

    name: str
    material: str
    make: Callable[[Sequence[Goal]], Policy]
    info: Mapping[str, Any] = field(default_factory=dict)
    results_info: ResultsInfo | None = None
    protocols: tuple[str, ...] | None = None  # the protocols it runs (None: the evaluation's)


def end_pose_reachability(metrics: Mapping[str, Any], cfg: EvaluateConfig) -> dict[str, Any]:
    """The end-pose replay's RMSE per goal is that goal's reachability (threshold ``evaluate.reachable_tol_m``)."""
    return {"reachability": reachability(metrics.get("protocols") or {}, cfg.reachable_tol_m)}


# Sources are picklable (module-level makers, no lambdas): evaluation workers
# (``evaluate.workers``) build their policy from the source in their own process.
@dataclass(frozen=True)
class _Given:
    policy: Policy

    def __call__(self, pool: Sequence[Goal]) -> Policy:
        return self.policy


@dataclass(frozen=True)
class _Trained:
    model: Path

    def __call__(self, pool: Sequence[Goal]) -> Policy:
        return load_policy(self.model)


@dataclass(frozen=True)
class _Baseline:
    cfg: BaselineConfig
    policy_rate_hz: float

    def __call__(self, pool: Sequence[Goal]) -> Policy:
        return make_baseline_policy(self.cfg, self.policy_rate_hz)


@dataclass(frozen=True)
class _Replay:
    policy_rate_hz: float

    def __call__(self, pool: Sequence[Goal]) -> Policy:
        return ReplayPolicy(self.policy_rate_hz)


def _do_nothing(pool: Sequence[Goal]) -> Policy:
    return do_nothing


def policy_source(name: str, material: str, policy: Policy, info: Mapping[str, Any] | None = None) -> PolicySource:
    """A source for a policy object that already exists (tests, notebooks)."""
    return PolicySource(name, material, _Given(policy), dict(info or {}))


def trained_source(run: str, model: Path, material: str, model_info: Mapping[str, Any]) -> PolicySource:
    """``processed/models/<group>/<run>``'s actor (weights and config.json); metrics record the run, model folder and run spec."""
    info = {"run": run, "model": str(model), "train": train_info(model_info)}
    return PolicySource(run, material, _Trained(Path(model)), info)


def baseline_source(cfg: BaselineConfig, policy_rate_hz: float, material: str) -> PolicySource:
    """Berenson's servo as ``baseline-<material>``; metrics record its config."""
    return PolicySource(
        f"baseline-{material}",
        material,
        _Baseline(cfg, policy_rate_hz),
        {"baseline": to_dict(cfg)},
    )


def reference_source(name: str, material: str, policy_rate_hz: float = 2.0) -> PolicySource:
    """``do_nothing``, ``end_pose_replay`` or ``replay`` (``from_source`` only) as ``<name>-<material>``."""
    makers: dict[str, Callable[[Sequence[Goal]], Policy]] = {
        "do_nothing": _do_nothing,
        "end_pose_replay": EndPoseReplay,
        "replay": _Replay(policy_rate_hz),
    }
    if name not in makers:
        raise PolicyError(f"unknown reference policy {name!r} (known: {', '.join(REFERENCE_POLICIES)})")
    results = end_pose_reachability if name == "end_pose_replay" else None
    protocols = REPLAY_PROTOCOLS if name == "replay" else None
    return PolicySource(f"{name}-{material}", material, makers[name], {"reference": name}, results, protocols)
