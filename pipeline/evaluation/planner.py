"""The simulator planner: an upper reference that plans each goal on copies of the live simulator.

:class:`SimPlanner` is a policy (``(B, 78) -> (B, 6)``, batch of one) with
the rollout's ``start_goal(goal, robot, hold_s)`` hook. When a goal becomes
active it takes the live rig's snapshot (:meth:`pipeline.rig.robot.SimRig.snapshot`:
physics, both arm controllers and the step counter, bit for bit), and rolls
each candidate command schedule out on one scratch :class:`SimRig` restored
from it, through the same loop the rollout runs (command layer,
``send_desired``, ``round(log_rate_hz / policy_rate_hz)`` waits of
``1 / log_rate_hz`` per query). It keeps the candidate whose shape at the
end of the window is nearest the goal (eq. 2's RMSE) and then answers the
rollout's queries with that candidate's commands, one per query.

The simulator is deterministic, so the RMSE the plan predicts is the RMSE
the rollout then scores (``tests/test_planner.py`` checks the equality); the
planner also checks, at every query, that the measured poses in the
observation are the ones the plan predicted (:attr:`PlanRecord.pose_deviation`,
0.0 when the rollout ran the plan as planned). It needs the simulated rig
itself (sim mode), the same ``sim``/``rig`` sections and material as the
live rig, and the rollout's clocks; on a real robot there is nothing to plan
on.

Candidates (best of N over (via pose, final pose); names as in
:attr:`PlanRecord.rmses`, in this order, ties going to the earlier one):

``recorded``
    the source episode's recorded commands (``goal.commands``, rows
    ``[t_s, xl, yl, xr, yr, yaw_l, yaw_r]``), the command active at each
    query time (:func:`recorded_schedule`, the rule of the ``replay``
    reference, :class:`~pipeline.evaluation.policies.ReplayPolicy`). On the
    ``from_source`` protocol (the rollout starts from the episode's recorded
    start) this candidate *is* the replay reference's rollout, and ties go to
    it, so the planner's RMSE is at most the replay's by construction;
``end_pose``
    the gripper poses measured at the end of the source episode
    (``goal.end_left`` / ``end_right``), held: the end-pose replay;
``shape_pose``
    poses read off the goal shape alone (:func:`shape_end_poses`): the
    grippers at its end points, yawed along its end tangents;
``hold``
    the measured poses commanded at every query: the do-nothing reference
    (``PlannerConfig.hold``);
``random_<i>``
    seeded perturbations of ``end_pose`` / ``shape_pose`` (in turn), held;
``via_<base>``
    the via pose of :func:`via_pose` (the grippers at the stretch limit,
    yawed towards the goal's bow side, as collection's curvature inversion
    stretches first) for ``via_share`` of the window, then the final pose
    ``<base>``: this is how a plan inverts a bow. Via candidates beyond the
    bases go to perturbed bases (``via_random_<i>``).

Random draws come from ``numpy.random.default_rng([cfg.seed, goal.episode])``:
the same goal gets the same candidates in every sequence and run.

Cost: one candidate costs one window of physics on the scratch rig, so the
default 8 candidates of a 5 s goal cost 40 s of sim time: 3 to 5 s of wall
time where the rig runs 8 to 13x real time (a shared 2-core machine;
``benchmarks/planner_speed.py`` measures it).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.core.config import MAX_SEED, ConfigError, check, check_range, to_dict
from pipeline.core.mdp import OBS_DIM, POSE_SLICE, SHAPE_DIM
from pipeline.core.shape import rmse, signed_bow
from pipeline.core.workspace import action_to_poses, poses_to_action
from pipeline.evaluation.config import PROTOCOLS, PolicyError
from pipeline.evaluation.policies import PLANNER, PolicySource, recorded_rows
from pipeline.rig.command import CommandLayer
from pipeline.rig.robot import RigConfig, RigSnapshot, SimRig
from pipeline.rig.sim import SimConfig, SimUnstableError

if TYPE_CHECKING:
    from pipeline.core.config import Params
    from pipeline.evaluation.evaluate import EvaluationConfigs

Command = tuple[np.ndarray, np.ndarray]  # (left, right) desired poses


@dataclass(frozen=True)
class PlannerConfig:
    """Candidates of :class:`SimPlanner` (module docstring). The defaults make 8 candidates for a
    goal with recorded commands and end poses (recorded, end_pose, shape_pose, hold, 2 random, 2 via)."""

    n_random: int = 2  # held perturbations of end_pose / shape_pose
    n_via: int = 2  # via candidates: via pose, then a base (end_pose, shape_pose, then perturbed bases)
    pos_noise_m: float = 0.01  # std of a perturbation of each gripper's x and y
    yaw_noise_rad: float = 0.1  # std of a perturbation of each gripper's yaw
    via_share: float = 0.5  # share of the window's queries a via candidate spends on its via pose
    via_yaw_rad: float = 0.6  # the via pose's yaw towards the goal's bow side (collection draws 0.55-0.78)
    hold: bool = True  # also the do-nothing candidate (command the measured poses)
    seed: int = 0
    protocols: tuple[str, ...] = ("from_source",)  # what it runs (each candidate costs a whole window of simulation)

    def validate(self, prefix: str) -> None:
        check_range(self.n_random, f"{prefix}.n_random", lo=0, hi=1000)
        check_range(self.n_via, f"{prefix}.n_via", lo=0, hi=1000)
        check_range(self.pos_noise_m, f"{prefix}.pos_noise_m", lo=0.0, hi=0.5)
        check_range(self.yaw_noise_rad, f"{prefix}.yaw_noise_rad", lo=0.0, hi=3.2)
        check_range(self.via_share, f"{prefix}.via_share", lo=0.0, hi=1.0)
        check_range(self.via_yaw_rad, f"{prefix}.via_yaw_rad", lo=0.0, hi=3.2)
        check(isinstance(self.hold, bool), f"{prefix}.hold", f"must be true or false, got {self.hold!r}")
        check_range(self.seed, f"{prefix}.seed", lo=0, hi=MAX_SEED)
        for i, name in enumerate(self.protocols):
            check(name in PROTOCOLS, f"{prefix}.protocols[{i}]", f"must be one of {list(PROTOCOLS)}, got {name!r}")
        check(len(self.protocols) > 0, f"{prefix}.protocols", "must name at least one protocol")

    def n_candidates(self, has_commands: bool = True, has_end_poses: bool = True) -> int:
        """How many candidates a goal gets."""
        return int(has_commands) + int(has_end_poses) + 1 + int(self.hold) + self.n_random + self.n_via


@dataclass
class PlanRecord:
    """What the planner chose for one goal (:attr:`SimPlanner.last_plan`)."""

    episode: int
    chosen: str  # the candidate's name
    predicted_rmse: float  # its RMSE at the end of the window on the scratch rig
    rmses: dict[str, float]  # every candidate's, in candidate order (inf: the sim went unstable)
    n_queries: int
    wall_s: float  # planning time
    commands: list[Command] = field(repr=False)  # the chosen schedule, through the command layer
    predicted_poses: list[Command] = field(repr=False)  # measured (left, right) at each query
    pose_deviation: float = 0.0  # max |observed - predicted| measured pose over the queries so far


# -- candidates ---------------------------------------------------------------------------------


def recorded_schedule(commands: np.ndarray, n_queries: int, policy_rate_hz: float) -> list[Command]:
    """The recorded command active at each query time ``t = k / policy_rate_hz`` (k < ``n_queries``),
    counted from the first row: the last row with ``t_s - t_s[0] <= t + 1e-9`` (after the episode, its
    last command).

    ``commands`` is ``(T, 7)``: ``[t_s, xl, yl, xr, yr, yaw_l, yaw_r]``, sorted by ``t_s``. The same rule,
    in the same floating-point operations, as the replay reference
    (:class:`pipeline.evaluation.policies.ReplayPolicy`), so the ``recorded`` candidate commands
    exactly what it does."""
    rows = np.asarray(commands, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 7 or len(rows) == 0:
        raise PolicyError(
            f"recorded commands: expected a non-empty (T, 7) array [t_s, xl, yl, xr, yr, yaw_l, yaw_r], got {rows.shape}"
        )
    if not np.isfinite(rows).all():
        raise PolicyError("recorded commands: non-finite values")
    if np.any(np.diff(rows[:, 0]) < 0):
        raise PolicyError("recorded commands: t_s is not sorted")
    times = np.arange(n_queries) * (1.0 / policy_rate_hz)
    idx = recorded_rows(rows, times)
    return [action_to_poses(rows[i, 1:]) for i in idx]


def end_tangent_yaws(shape: np.ndarray) -> tuple[float, float]:
    """The gripper yaws that hold ``shape``'s ends along its end tangents.

    The rig's convention (``pipeline.rig.sim``; checked on settled sim shapes in
    tests/test_planner.py): walking the shape from the left gripper (first point) to the right one
    (last), a gripper at yaw ``a`` holds the DLO along ``(sin a, -cos a)``, so at the start (the
    DLO along -y from the left gripper) both yaws are 0, and a convex bow (+x) has ``yaw_l > 0``,
    ``yaw_r < 0``. The tangents are the first and last segments of the 18 points: the clamped end
    segment of the cable is straight, and on settled sim shapes this reads the measured yaws to
    0.02 rad RMS, where a second-order difference (which assumes smooth curvature) was off by 0.16."""
    q = np.asarray(shape, dtype=np.float64).reshape(-1, 2)
    t_left = q[1] - q[0]
    t_right = q[-1] - q[-2]
    return float(np.arctan2(t_left[0], -t_left[1])), float(np.arctan2(t_right[0], -t_right[1]))


def shape_end_poses(shape: np.ndarray) -> Command:
    """Poses from the goal shape alone: each gripper at its end point, yawed along its end tangent."""
    q = np.asarray(shape, dtype=np.float64).reshape(-1, 2)
    yaw_l, yaw_r = end_tangent_yaws(q)
    return np.array([q[0, 0], q[0, 1], yaw_l]), np.array([q[-1, 0], q[-1, 1], yaw_r])


def via_pose(final: Command, bow_m: float, rig_cfg: RigConfig, via_yaw_rad: float) -> Command:
    """Both grippers at the stretch limit about the final pose's mean x, yawed towards the goal's bow
    side (``bow_m`` > 0: +x, convex), as collection's curvature inversion stretches first: the clamped
    end tangents then prefer the new side, and the compression to ``final`` buckles the DLO to it."""
    side = 1.0 if bow_m >= 0 else -1.0
    x = 0.5 * (float(final[0][0]) + float(final[1][0]))
    half = 0.5 * rig_cfg.max_gripper_distance_m
    return np.array([x, half, side * via_yaw_rad]), np.array([x, -half, -side * via_yaw_rad])


# A candidate: (query index, the rig's measured (left, right)) -> raw (left, right) desired poses.
Candidate = Callable[[int, Command], Command]


def _held(cmd: Command) -> Candidate:
    return lambda k, measured: cmd


def _scheduled(cmds: Sequence[Command]) -> Candidate:
    return lambda k, measured: cmds[min(k, len(cmds) - 1)]


def _via_then(via: Command, final: Command, n_via: int) -> Candidate:
    return lambda k, measured: via if k < n_via else final


def _hold_measured(k: int, measured: Command) -> Command:
    return measured


def _perturbed(base: Command, rng: np.random.Generator, cfg: PlannerConfig) -> Command:
    noise = rng.normal(size=(2, 3)) * np.array([cfg.pos_noise_m, cfg.pos_noise_m, cfg.yaw_noise_rad])
    return np.asarray(base[0], dtype=np.float64) + noise[0], np.asarray(base[1], dtype=np.float64) + noise[1]


def _attr(goal: Any, name: str) -> Any:
    return getattr(goal, name, None)


# -- the planner --------------------------------------------------------------------------------


class SimPlanner:
    """Best-of-N planning on a scratch copy of the live simulated rig (module docstring).

    ``sim_cfg``, ``rig_cfg`` and ``material`` must be the live rig's; ``policy_rate_hz`` and
    ``log_rate_hz`` the rollout's (``evaluate.policy_rate_hz``, ``logs.rate_hz``): the planner runs
    ``round(log_rate_hz / policy_rate_hz)`` waits of ``1 / log_rate_hz`` per query, as the rollout does.
    """

    def __init__(
        self,
        sim_cfg: SimConfig,
        rig_cfg: RigConfig,
        material: str,
        cfg: PlannerConfig | None = None,
        *,
        policy_rate_hz: float = 2.0,
        log_rate_hz: float = 20.0,
    ) -> None:
        self.cfg = cfg if cfg is not None else PlannerConfig()
        self.cfg.validate("planner")
        ratio = log_rate_hz / policy_rate_hz
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(f"evaluate.policy_rate_hz: {policy_rate_hz} Hz must divide logs.rate_hz={log_rate_hz}")
        self.sim_cfg, self.rig_cfg, self.material = sim_cfg, rig_cfg, material
        self.policy_rate_hz, self.log_rate_hz = float(policy_rate_hz), float(log_rate_hz)
        self.ticks_per_query = int(round(ratio))
        self.layer: CommandLayer = rig_cfg.command_layer()
        self.scratch = SimRig(sim_cfg, rig_cfg, material)  # built once, restored per candidate
        self.last_plan: PlanRecord | None = None
        self.plans: list[PlanRecord] = []  # every goal's, in order
        self._goal_shape: np.ndarray | None = None
        self._k = 0

    @classmethod
    def from_configs(
        cls, sim_cfg: SimConfig, rig_cfg: RigConfig, eval_cfg: Any, log_cfg: Any, material: str, cfg: PlannerConfig | None = None
    ) -> SimPlanner:
        """From the ``evaluate`` (:class:`~pipeline.evaluation.config.EvaluateConfig`) and ``logs`` sections."""
        return cls(sim_cfg, rig_cfg, material, cfg, policy_rate_hz=eval_cfg.policy_rate_hz, log_rate_hz=log_cfg.rate_hz)

    def n_queries(self, hold_s: float) -> int:
        return int(round(hold_s * self.policy_rate_hz))

    # -- candidates ----------------------------------------------------------------------------
    def candidates(self, goal: Any, n_queries: int) -> list[tuple[str, Candidate]]:
        """The named candidates for ``goal`` (module docstring), in tie-breaking order."""
        cfg = self.cfg
        out: list[tuple[str, Candidate]] = []
        commands = _attr(goal, "commands")
        if commands is not None:
            out.append(("recorded", _scheduled(recorded_schedule(commands, max(n_queries, 1), self.policy_rate_hz))))
        bases: list[tuple[str, Command]] = []
        end_l, end_r = _attr(goal, "end_left"), _attr(goal, "end_right")
        if end_l is not None and end_r is not None:
            bases.append(("end_pose", (np.asarray(end_l, dtype=np.float64), np.asarray(end_r, dtype=np.float64))))
        bases.append(("shape_pose", shape_end_poses(goal.shape)))
        out.extend((name, _held(cmd)) for name, cmd in bases)
        if cfg.hold:
            out.append(("hold", _hold_measured))
        rng = np.random.default_rng([cfg.seed, int(goal.episode)])
        for i in range(cfg.n_random):
            out.append((f"random_{i}", _held(_perturbed(bases[i % len(bases)][1], rng, cfg))))
        n_via = int(round(cfg.via_share * n_queries))
        if cfg.n_via and 0 < n_via < n_queries:
            bow = _attr(goal, "bow_m")
            bow = signed_bow(goal.shape) if bow is None else float(bow)
            for i in range(cfg.n_via):
                if i < len(bases):
                    name, final = f"via_{bases[i][0]}", bases[i][1]
                else:
                    name, final = f"via_random_{i - len(bases)}", _perturbed(bases[i % len(bases)][1], rng, cfg)
                out.append((name, _via_then(via_pose(final, bow, self.rig_cfg, cfg.via_yaw_rad), final, n_via)))
        return out

    # -- rolling out ---------------------------------------------------------------------------
    def run(self, rig: SimRig, candidate: Candidate, n_queries: int) -> tuple[list[Command], list[Command]]:
        """``candidate`` on ``rig`` from its current state through the rollout's loop: the commands it
        sent (after the command layer) and the measured poses at each query."""
        dt_s = 1.0 / self.log_rate_hz
        sent: list[Command] = []
        measured: list[Command] = []
        for k in range(n_queries):
            obs = rig.observe()
            here = (obs.left_pose.copy(), obs.right_pose.copy())
            measured.append(here)
            raw = candidate(k, here)
            # What the rollout does with the action this command becomes (poses_to_action round trip).
            left, right = self.layer.apply(*action_to_poses(poses_to_action(*raw)))
            sent.append((left, right))
            rig.send_desired(left, right)
            for _ in range(self.ticks_per_query):
                rig.wait(dt_s)
        return sent, measured

    def plan(self, goal: Any, snapshot: RigSnapshot, hold_s: float) -> PlanRecord:
        """Roll every candidate out from ``snapshot`` on the scratch rig and keep the nearest to ``goal``."""
        t0 = time.perf_counter()
        n_q = self.n_queries(hold_s)
        goal_shape = np.asarray(goal.shape, dtype=np.float64).reshape(-1, 2)
        rmses: dict[str, float] = {}
        best: tuple[float, str, list[Command], list[Command]] | None = None
        for name, candidate in self.candidates(goal, n_q):
            self.scratch.restore(snapshot, zero_clock=False)
            try:
                sent, measured = self.run(self.scratch, candidate, n_q)
                err = float(rmse(goal_shape, self.scratch.sim.shape()))
            except SimUnstableError:
                err, sent, measured = float("inf"), [], []
            rmses[name] = err
            if best is None or err < best[0]:
                best = (err, name, sent, measured)
        assert best is not None  # shape_pose is always a candidate
        if not np.isfinite(best[0]):
            raise PolicyError(f"sim planner: every candidate of goal {goal.episode} made the simulation unstable")
        return PlanRecord(
            episode=int(goal.episode),
            chosen=best[1],
            predicted_rmse=best[0],
            rmses=rmses,
            n_queries=n_q,
            wall_s=time.perf_counter() - t0,
            commands=best[2],
            predicted_poses=best[3],
        )

    # -- the policy ----------------------------------------------------------------------------
    def start_goal(self, goal: Any, robot: Any, hold_s: float) -> None:
        """The rollout's hook, before the goal's first query: plan on the live rig's snapshot."""
        snapshot = getattr(robot, "snapshot", None)
        if snapshot is None:
            raise PolicyError(
                f"sim planner: the robot ({type(robot).__name__}) has no snapshot(): it plans on the simulated rig only (sim mode)"
            )
        self._check_rig(robot)
        record = self.plan(goal, snapshot(), hold_s)
        self.last_plan = record
        self.plans.append(record)
        self._goal_shape = np.asarray(goal.shape, dtype=np.float64).ravel()
        self._k = 0

    def _check_rig(self, robot: Any) -> None:
        """The live rig must be the one the scratch rig copies (same sections and material), or the
        plan's predictions mean nothing."""
        sim = getattr(robot, "sim", None)
        live = {
            "rig": getattr(robot, "cfg", self.rig_cfg),
            "sim": getattr(sim, "cfg", self.sim_cfg),
            "material": getattr(sim, "material", self.material),
        }
        mine = {"rig": self.rig_cfg, "sim": self.sim_cfg, "material": self.material}
        differ = [k for k in mine if live[k] != mine[k]]
        if differ:
            raise PolicyError(
                f"sim planner: the live rig's {', '.join(differ)} differ from the planner's: it would plan another rig"
            )

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        obs = np.asarray(observations, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != OBS_DIM:
            raise ValueError(f"sim planner: expected (batch, {OBS_DIM}) observations, got {obs.shape}")
        if obs.shape[0] != 1:
            raise PolicyError(f"sim planner: plans one rig, got a batch of {obs.shape[0]} observations")
        plan = self.last_plan
        if plan is None or self._goal_shape is None:
            raise PolicyError("sim planner: queried before start_goal(goal, robot, hold_s): nothing is planned")
        if self._k >= plan.n_queries:
            raise PolicyError(
                f"sim planner: query {self._k + 1} of goal {plan.episode}, which was planned for {plan.n_queries} "
                "(hold_s and policy_rate_hz must be the rollout's)"
            )
        goal_part = obs[0, :SHAPE_DIM]
        if np.max(np.abs(goal_part - self._goal_shape)) > 1e-9:
            raise PolicyError(f"sim planner: the observation's goal is not goal {plan.episode}, the one start_goal planned")
        left_obs, right_obs = action_to_poses(obs[0, POSE_SLICE])
        pl, pr = plan.predicted_poses[self._k]
        plan.pose_deviation = max(plan.pose_deviation, float(np.max(np.abs(np.concatenate([left_obs - pl, right_obs - pr])))))
        left, right = plan.commands[self._k]
        self._k += 1
        return poses_to_action(left, right)[None].copy()

    def close(self) -> None:
        self.scratch.sim.close()


@dataclass(frozen=True)
class SimPlannerMaker:
    """Picklable maker of a :class:`SimPlanner` (a :class:`~pipeline.evaluation.policies.PolicySource`'s
    ``make``: evaluation workers build their own planner, each with its own scratch rig)."""

    sim_cfg: SimConfig
    rig_cfg: RigConfig
    material: str
    cfg: PlannerConfig = field(default_factory=PlannerConfig)
    policy_rate_hz: float = 2.0
    log_rate_hz: float = 20.0

    def __call__(self, pool: Sequence[Any]) -> SimPlanner:
        return SimPlanner(
            self.sim_cfg, self.rig_cfg, self.material, self.cfg, policy_rate_hz=self.policy_rate_hz, log_rate_hz=self.log_rate_hz
        )


def planner_source(params: Params, cfgs: EvaluationConfigs, material: str) -> PolicySource:
    """The simulator planner as ``sim_planner-<material>``, configured by the ``planner`` section;
    it runs ``planner.protocols`` only (the default: ``from_source``, where it is the upper reference)."""
    cfg = params.section(PlannerConfig, "planner")
    maker = SimPlannerMaker(cfgs.sim, cfgs.rig, material, cfg, cfgs.evaluate.policy_rate_hz, cfgs.logs.rate_hz)
    info = {"planner": to_dict(cfg)}
    return PolicySource(f"{PLANNER}-{material}", material, maker, info, protocols=tuple(cfg.protocols))
