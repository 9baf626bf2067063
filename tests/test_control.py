"""pipeline.rig.control (paper Fig. 2): the rate-limited reference moves at the law's speed and
keeps its place when retargeted, the PD velocity controller tracks it within its velocity limits and
the safe workspace. The last tests drive the real MuJoCo rig. (Arrival times for one target against
a series of steps: tests/test_command_layer.py.)"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.core.config import ConfigError
from pipeline.core.workspace import Workspace
from pipeline.rig.control import ArmController, ControlConfig
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig

CFG = ControlConfig()
WS = Workspace()
DT = 1.0 / CFG.rate_hz


def _run(arm: ArmController, n_ticks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tick the arm as the rig does; returns commands, poses, velocities and references per tick."""
    cmds, poses, vels, refs = [], [], [], []
    for _ in range(n_ticks):
        cmd = arm.update()
        arm.integrate(cmd)
        cmds.append(cmd.copy())
        poses.append(arm.pose.copy())
        vels.append(arm.velocity.copy())
        refs.append(arm.reference.copy())
    return np.array(cmds), np.array(poses), np.array(vels), np.array(refs)


def test_reference_moves_at_the_law_rates_on_a_straight_line() -> None:
    start, goal = np.array([0.4, 0.2, 0.0]), np.array([0.5, 0.25, 0.2])
    step = CFG.reference_step(start, goal)
    dist = np.linalg.norm(goal[:2] - start[:2])
    # the slower axis (translation: 5.6 s against yaw's 1.7 s) sets the pace; both scaled together
    assert np.linalg.norm(step[:2]) == pytest.approx(CFG.nominal_speed_mps * DT)
    np.testing.assert_allclose(step / np.linalg.norm(step[:2]), (goal - start) / dist, rtol=1e-12)
    assert CFG.travel_time_s(start, goal) == pytest.approx(dist / CFG.nominal_speed_mps)
    turned = start + np.array([0.0, 0.0, 0.6])
    assert CFG.travel_time_s(start, turned) == pytest.approx(0.6 / CFG.nominal_yaw_rate_rps)
    near = start + np.array([1e-5, 0.0, 0.0])
    np.testing.assert_array_equal(CFG.reference_step(start, near), near - start)  # the last step lands exactly


def test_arm_tracks_the_reference_and_stops_at_the_goal() -> None:
    start = np.array([0.45, 0.25, 0.0])
    goal = np.array([0.5, 0.15, 0.4])
    arm = ArmController(CFG, WS, "left", start)
    T = arm.set_target(goal)
    cmds, poses, _, refs = _run(arm, int(round(T * CFG.rate_hz)) + 50)
    assert np.abs(poses - refs)[:, :2].max() < 1e-3  # feedforward + PD: on the reference
    np.testing.assert_allclose(arm.pose, goal, atol=1e-4)
    np.testing.assert_allclose(cmds[-1], 0.0, atol=1e-3)
    assert arm.motion_done()


def test_a_new_target_keeps_the_reference_where_it_is() -> None:
    arm = ArmController(CFG, WS, "left", np.array([0.35, 0.28, -0.3]))
    arm.set_target(np.array([0.55, 0.12, 0.5]))
    _run(arm, 100)
    ref_before = arm.reference.copy()
    arm.set_target(np.array([0.35, 0.28, -0.3]))  # reverse
    np.testing.assert_array_equal(arm.reference, ref_before)
    _, _, vels, refs = _run(arm, 1)
    assert np.linalg.norm(refs[0][:2] - ref_before[:2]) == pytest.approx(CFG.nominal_speed_mps * DT)


def test_velocity_limits_hold_for_an_aggressive_law() -> None:
    fast = replace(CFG, nominal_speed_mps=5.0, nominal_yaw_rate_rps=50.0)  # a reference far faster than the limits
    for side, start, goal in (
        ("left", [0.3, 0.1, -0.78], [0.6, 0.3, 0.78]),
        ("right", [0.6, -0.3, 0.78], [0.3, -0.1, -0.78]),
    ):
        arm = ArmController(fast, WS, side, np.array(start))
        arm.set_target(np.array(goal))
        cmds, _, vels, _ = _run(arm, 400)
        speeds = np.linalg.norm(cmds[:, :2], axis=1)
        assert speeds.max() == pytest.approx(fast.max_speed_mps)  # the limit is hit ...
        assert (speeds <= fast.max_speed_mps * (1 + 1e-12)).all()  # ... and never exceeded
        assert (np.abs(cmds[:, 2]) <= fast.max_yaw_rate_rps).all()
        assert (np.linalg.norm(vels[:, :2], axis=1) <= fast.max_speed_mps * (1 + 1e-9)).all()
        np.testing.assert_allclose(arm.pose, goal, atol=1e-4)  # it still gets there


def test_targets_and_poses_are_clipped_to_the_workspace() -> None:
    for side, outside in (("left", [0.9, -0.2, 1.5]), ("right", [0.1, 0.2, -1.5])):
        lo, hi = WS.pose_bounds(side)
        arm = ArmController(CFG, WS, side, 0.5 * (lo + hi))
        T = arm.set_target(np.array(outside))
        np.testing.assert_array_equal(arm.desired, np.clip(outside, lo, hi))
        _, poses, _, _ = _run(arm, int(round(T * CFG.rate_hz)) + 50)
        assert (poses >= lo - 1e-12).all() and (poses <= hi + 1e-12).all()
        np.testing.assert_allclose(arm.pose, arm.desired, atol=1e-6)


def test_integration_stops_at_the_workspace_boundary() -> None:
    lo, hi = WS.pose_bounds("left")
    arm = ArmController(CFG, WS, "left", hi.copy())
    pose = arm.integrate(np.array([0.1, 0.1, 0.5]))  # pushing out of W_k
    np.testing.assert_array_equal(pose, hi)
    np.testing.assert_array_equal(arm.velocity, 0.0)  # the measured velocity is what happened


def test_rig_runs_the_controller_on_the_physics_clock() -> None:
    """SimRig: 50 Hz ticks on the 200 Hz physics, grippers at the integrated poses, commands through
    the command layer."""
    rig = SimRig(SimConfig(), RigConfig(), "soft")
    rig.reset_start()
    assert rig.steps_per_tick == 4 and rig.time_s == 0.0
    left0, right0 = rig.measured_poses()
    assert np.linalg.norm(left0[:2] - right0[:2]) == pytest.approx(RigConfig().max_gripper_distance_m)
    T = rig.send_desired(left0 + [-0.08, -0.1, 0.4], right0 + [0.05, 0.1, -0.3])
    for k in range(int((T + 1.0) * CFG.rate_hz)):
        rig.advance(rig.steps_per_tick)
        assert rig.step_count == (k + 1) * rig.steps_per_tick
        for side in ("left", "right"):
            np.testing.assert_allclose(rig.sim.gripper_pose(side), rig.arms[side].pose, atol=1e-12)
    assert rig.motion_done()
    rig.send_desired(np.array([0.5, 0.3, 0.0]), np.array([0.5, -0.3, 0.0]))  # 0.6 m: beyond the stretch limit
    left, right = rig.desired_poses()
    assert np.linalg.norm(left[:2] - right[:2]) == pytest.approx(RigConfig().max_gripper_distance_m, abs=1e-9)


def test_rig_rejects_a_control_rate_off_the_physics_grid() -> None:
    rig_cfg = RigConfig(control=ControlConfig(rate_hz=30.0))
    with pytest.raises(ConfigError, match=r"^rig.control.rate_hz"):
        SimRig(SimConfig(), rig_cfg, "soft")
