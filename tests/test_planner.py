"""pipeline.evaluation.planner: the simulator planner plans on copies of the live rig.

The slow tests drive MuJoCo through the rollout's loop (:func:`_rollout`, the contract of
``run_sequence``: ``start_goal``, then per query ``layer.apply`` -> ``send_desired`` -> waits) and
check that (a) the RMSE a plan predicts is the RMSE the live rig then gets, (b) with the source
episode's recorded commands the planner is at least as good as replaying them, (c) every command
is inside the command layer, and (d) the same goal from the same state gets the same plan.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from pipeline.core.config import ConfigError
from pipeline.core.mdp import OBS_DIM, make_observation
from pipeline.core.shape import rmse, shape_class, signed_bow
from pipeline.core.workspace import action_to_poses, poses_to_action
from pipeline.evaluation.config import PolicyError
from pipeline.evaluation.planner import (
    PlannerConfig,
    SimPlanner,
    end_tangent_yaws,
    recorded_schedule,
    shape_end_poses,
)
from pipeline.evaluation.protocol import Goal

try:  # the replay reference (evaluation's `replay` policy); the local Replay below until it exists
    from pipeline.evaluation.policies import ReplayPolicy
except ImportError:  # pragma: no cover
    ReplayPolicy = None
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.script import run_script
from pipeline.rig.sim import SimConfig

SIM, RIG = SimConfig(), RigConfig()
MATERIAL = "soft"
POLICY_HZ, LOG_HZ = 2.0, 20.0
HOLD_S = 3.0

if any(f.name == "commands" for f in dataclasses.fields(Goal)):
    GoalWithCommands: Any = Goal
else:  # until protocol.Goal has its `commands` field

    @dataclasses.dataclass(frozen=True)
    class GoalWithCommands(Goal):  # type: ignore[no-redef]
        commands: np.ndarray | None = None


# Scripted motions from the start: (t_s, left, right) targets, changed off the 2 Hz query grid so that
# a 2 Hz replay of the 10 Hz recording is not the recording.
MOTIONS = {
    "convex": [(0.0, [0.5, 0.23, 0.2], [0.5, -0.23, -0.2]), (0.7, [0.49, 0.21, 0.5], [0.5, -0.21, -0.45])],
    "concave": [(0.0, [0.48, 0.24, -0.3], [0.48, -0.24, 0.3]), (1.3, [0.47, 0.2, -0.6], [0.49, -0.21, 0.5])],
    "inverted": [(0.0, [0.5, 0.2, 0.5], [0.5, -0.2, -0.5]), (2.3, [0.5, 0.24, -0.5], [0.5, -0.24, 0.5])],
}


def make_goal(episode: int, rig: SimRig, commands: np.ndarray | None) -> Any:
    shape = rig.sim.shape()
    left, right = rig.measured_poses()
    return GoalWithCommands(episode, shape, shape_class(shape, 0.01), signed_bow(shape), left, right, commands=commands)


@pytest.fixture(scope="module")
def rig() -> SimRig:
    r = SimRig(SIM, RIG, MATERIAL)
    r.reset_start()
    return r


@pytest.fixture(scope="module")
def goals(rig: SimRig) -> list[Any]:
    """One goal per motion: its end shape and poses, and its commands, each recorded from the start."""
    out = []
    for k, motion in enumerate(MOTIONS.values()):
        rig.reset_start()
        commands = run_script(rig, motion, HOLD_S)
        out.append(make_goal(k, rig, commands))
    return out


@pytest.fixture(scope="module")
def planner() -> SimPlanner:
    return SimPlanner(SIM, RIG, MATERIAL, policy_rate_hz=POLICY_HZ, log_rate_hz=LOG_HZ)


class RecordingRig:
    """A SimRig that keeps every send_desired's poses (as the rollout passes them)."""

    def __init__(self, rig: SimRig) -> None:
        self.rig, self.sent = rig, []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.rig, name)

    def send_desired(self, left: np.ndarray, right: np.ndarray) -> float:
        self.sent.append((np.array(left), np.array(right)))
        return self.rig.send_desired(left, right)


def _rollout(robot: Any, policy: Any, goals: list[Any], hold_s: float, actions: list | None = None) -> list[float]:
    """The contract of rollout.run_sequence in sim mode (no logging): per goal ``start_goal``, then per
    query the observation, ``layer.apply``, ``send_desired`` and the 20 Hz waits; the RMSE of each goal."""
    layer = RIG.command_layer()
    n_q, ticks = int(round(hold_s * POLICY_HZ)), int(round(LOG_HZ / POLICY_HZ))
    out = []
    for goal in goals:
        if hasattr(policy, "start_goal"):
            policy.start_goal(goal, robot, hold_s)
        for _ in range(n_q):
            obs = robot.observe()
            action = np.asarray(policy(make_observation(goal.shape, robot.sim.shape(), obs.left_pose, obs.right_pose)[None]))[0]
            if actions is not None:
                actions.append(action.copy())
            left, right = layer.apply(*action_to_poses(action))
            robot.send_desired(left, right)
            for _ in range(ticks):
                robot.wait(1.0 / LOG_HZ)
        out.append(float(rmse(goal.shape, robot.sim.shape())))
    return out


class Replay:
    """The source episode's recorded commands at each query time (what the replay reference does)."""

    def start_goal(self, goal: Any, robot: Any, hold_s: float) -> None:
        self.cmds, self.k = recorded_schedule(goal.commands, int(round(hold_s * POLICY_HZ)), POLICY_HZ), 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.k += 1
        return poses_to_action(*self.cmds[self.k - 1])[None]


# -- fast ---------------------------------------------------------------------------------------


def test_config_defaults_and_ranges() -> None:
    cfg = PlannerConfig()
    cfg.validate("planner")
    assert cfg.n_candidates() == 8  # the default budget: about 8 candidates a goal
    assert cfg.n_candidates(has_commands=False, has_end_poses=False) == 6
    for bad in ({"n_random": -1}, {"pos_noise_m": float("nan")}, {"via_share": 1.5}, {"seed": -1}, {"hold": 1}):
        with pytest.raises(ConfigError):
            dataclasses.replace(cfg, **bad).validate("planner")


def test_recorded_schedule_takes_the_command_active_at_each_query() -> None:
    rows = np.array([[0.0, *[1.0] * 6], [0.49, *[2.0] * 6], [1.0 - 1e-10, *[3.0] * 6], [1.2, *[4.0] * 6]])
    sched = recorded_schedule(rows, 5, 2.0)  # queries at 0, 0.5, 1.0, 1.5, 2.0 s
    assert [float(left[0]) for left, _ in sched] == [1.0, 2.0, 3.0, 4.0, 4.0]
    late = recorded_schedule(rows[1:], 3, 2.0)  # times count from the first row (0.49 s here)
    assert [float(left[0]) for left, _ in late] == [2.0, 2.0, 4.0]
    left, right = sched[0]
    np.testing.assert_array_equal(poses_to_action(left, right), rows[0, 1:])
    for bad in (rows[:, :6], rows[::-1], np.zeros((0, 7))):
        with pytest.raises(PolicyError):
            recorded_schedule(bad, 3, 2.0)


def test_shape_poses_of_the_start_and_a_synthetic_bow() -> None:
    straight = np.stack([np.full(18, 0.5), np.linspace(0.27, -0.27, 18)], axis=1)
    left, right = shape_end_poses(straight)
    np.testing.assert_allclose(left, [0.5, 0.27, 0.0], atol=1e-12)
    np.testing.assert_allclose(right, [0.5, -0.27, 0.0], atol=1e-12)
    s = np.linspace(0, np.pi, 18)  # a bow towards +x: convex, so yaw_l > 0 and yaw_r < 0
    bow = np.stack([0.45 + 0.05 * np.sin(s), 0.2 * np.cos(s)], axis=1)
    yaw_l, yaw_r = end_tangent_yaws(bow)
    assert yaw_l > 0.3 and yaw_r < -0.3 and abs(yaw_l + yaw_r) < 1e-12


def test_policy_errors_before_planning(planner: SimPlanner) -> None:
    fresh = SimPlanner(SIM, RIG, MATERIAL)
    with pytest.raises(PolicyError, match="before start_goal"):
        fresh(np.zeros((1, OBS_DIM)))
    with pytest.raises(PolicyError, match="batch of 2"):
        fresh(np.zeros((2, OBS_DIM)))
    with pytest.raises(PolicyError, match="snapshot"):
        fresh.start_goal(object(), object(), HOLD_S)  # a real robot: nothing to plan on
    with pytest.raises(ConfigError):
        SimPlanner(SIM, RIG, MATERIAL, policy_rate_hz=3.0, log_rate_hz=20.0)
    other_rope = SimRig(SIM, RIG, "elastic")
    with pytest.raises(PolicyError, match="material differ"):
        fresh.start_goal(object(), other_rope, HOLD_S)  # checked before any planning


# -- slow: MuJoCo through the rollout's loop ----------------------------------------------------


@pytest.mark.slow
def test_tangent_yaws_read_the_measured_yaws_of_settled_shapes(rig: SimRig) -> None:
    """The sign convention on the rig itself: the yaws read off a settled shape are the grippers'."""
    for left, right in (([0.47, 0.2, 0.5], [0.48, -0.2, -0.3]), ([0.5, 0.18, -0.4], [0.47, -0.2, 0.6])):
        rig.reset_start()
        rig.send_desired(np.array(left), np.array(right))
        rig.wait(8.0)
        measured_l, measured_r = rig.measured_poses()
        np.testing.assert_allclose(end_tangent_yaws(rig.sim.shape()), [measured_l[2], measured_r[2]], atol=0.06)


@pytest.mark.slow
def test_predicted_rmse_is_the_executed_rmse(rig: SimRig, goals: list[Any], planner: SimPlanner) -> None:
    """(a) A sequence of goals on a live rig (each planned from where the last one left it)."""
    rig.reset_start()
    planner.plans.clear()
    executed = _rollout(rig, planner, goals[:2], HOLD_S)
    assert len(planner.plans) == 2
    for plan, got in zip(planner.plans, executed, strict=True):
        assert abs(plan.predicted_rmse - got) <= 1e-12, (plan.chosen, plan.predicted_rmse, got)
        assert plan.pose_deviation == 0.0  # every observation was the predicted one
        assert plan.predicted_rmse == min(plan.rmses.values())
        assert len(plan.rmses) == PlannerConfig().n_candidates()


@pytest.mark.slow
def test_at_least_as_good_as_replaying_the_recorded_commands(rig: SimRig, goals: list[Any], planner: SimPlanner) -> None:
    """(b) From the start the goals were recorded from, the planner is never worse than the replay;
    its ``recorded`` and ``hold`` candidates are the replay and do-nothing references exactly."""
    for goal in goals:
        rig.reset_start()
        replay = ReplayPolicy(POLICY_HZ) if ReplayPolicy is not None else Replay()
        replayed = _rollout(rig, replay, [goal], HOLD_S)[0]
        rig.reset_start()
        planned = _rollout(rig, planner, [goal], HOLD_S)[0]
        plan = planner.last_plan
        assert plan is not None and plan.episode == goal.episode
        assert plan.rmses["recorded"] == replayed
        assert planned <= replayed
        assert planned < 0.02  # these goals are reachable from the start
    rig.reset_start()
    held = _rollout(rig, lambda obs: obs[:, -6:], [goals[-1]], HOLD_S)[0]  # do_nothing: the measured poses
    assert plan.rmses["hold"] == held


@pytest.mark.slow
def test_commands_stay_inside_the_command_layer(rig: SimRig, goals: list[Any]) -> None:
    """(c) Wide noise and a stretched goal make raw candidates the layer must change; what the
    planner sends never is."""
    layer = RIG.command_layer()
    cfg = PlannerConfig(pos_noise_m=0.2, yaw_noise_rad=1.5, n_random=4, seed=3)
    wide = SimPlanner(SIM, RIG, MATERIAL, cfg)
    stretched = dataclasses.replace(goals[0], episode=7, shape=goals[0].shape * np.array([1.0, 1.4]))
    raw = [cand(k, rig.measured_poses()) for _, cand in wide.candidates(stretched, 6) for k in range(6)]
    changed = [c for c in raw if not all(np.array_equal(a, b) for a, b in zip(layer.apply(*c), c, strict=True))]
    assert changed, "the test needs candidates outside the layer"
    robot = RecordingRig(rig)
    rig.reset_start()
    actions: list[np.ndarray] = []
    _rollout(robot, wide, [stretched, goals[1]], HOLD_S, actions)
    assert len(robot.sent) == len(actions) == 2 * int(HOLD_S * POLICY_HZ)
    for action in actions:
        left, right = action_to_poses(action)
        applied = layer.apply(left, right)
        np.testing.assert_array_equal(applied[0], left)
        np.testing.assert_array_equal(applied[1], right)
    for plan in wide.plans:
        for left, right in plan.commands:
            assert layer.distance_m(left, right) <= RIG.max_gripper_distance_m


@pytest.mark.slow
def test_same_goal_same_state_same_plan(rig: SimRig, goals: list[Any], planner: SimPlanner) -> None:
    """(d) Two planners (fresh scratch rigs), the same snapshot: the same candidates, RMSEs and commands."""
    rig.reset_start()
    rig.send_desired(np.array([0.5, 0.22, 0.3]), np.array([0.5, -0.22, -0.3]))
    rig.wait(1.3)  # a mid-motion state: the arms' references and the control phase matter
    snap = rig.snapshot()
    other = SimPlanner(SIM, RIG, MATERIAL)
    first, second = planner.plan(goals[2], snap, HOLD_S), other.plan(goals[2], snap, HOLD_S)
    assert first.chosen == second.chosen and first.rmses == second.rmses
    for (l1, r1), (l2, r2) in zip(first.commands, second.commands, strict=True):
        np.testing.assert_array_equal(l1, l2)
        np.testing.assert_array_equal(r1, r2)
    rig.restore(snap, zero_clock=False)
    assert planner.plan(goals[2], rig.snapshot(), HOLD_S).rmses == first.rmses  # restoring the live rig changes nothing
