"""pipeline.rig.control (paper Fig. 2): cubic trajectories meet their boundary
conditions, a new target restarts from the current pose *and velocity*
(continuous velocity), and the PD velocity controller respects its velocity
limits and the safe workspace. The last test drives the real MuJoCo rig."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.config import ConfigError
from pipeline.core.workspace import Workspace
from pipeline.rig.control import ArmController, ControlConfig, CubicTrajectory
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig

CFG = ControlConfig()
WS = Workspace()
DT = 1.0 / CFG.rate_hz


def _run(arm: ArmController, t0_s: float, n_ticks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Tick the arm as the rig does; returns commands, poses, velocities per tick and the end time."""
    cmds, poses, vels = [], [], []
    t = t0_s
    for _ in range(n_ticks):
        cmd = arm.update(t)
        arm.integrate(cmd)
        cmds.append(cmd.copy())
        poses.append(arm.pose.copy())
        vels.append(arm.velocity.copy())
        t += DT
    return np.array(cmds), np.array(poses), np.array(vels), t


def _max_acceleration(traj: CubicTrajectory) -> np.ndarray:
    """Per-axis max |p''| of a cubic: p'' is linear in tau, so it peaks at an end."""
    _, _, a2, a3 = traj._a
    return np.maximum(np.abs(2 * a2), np.abs(2 * a2 + 6 * a3 * traj.duration_s))


def test_cubic_boundary_conditions() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        p0, v0, p1 = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        t0, T = float(rng.uniform(0, 10)), float(rng.uniform(0.5, 5))
        traj = CubicTrajectory(p0, v0, p1, t0, T)
        pos, vel = traj.sample(t0)
        np.testing.assert_allclose(pos, p0, atol=1e-12)
        np.testing.assert_allclose(vel, v0, atol=1e-12)
        pos, vel = traj.sample(t0 + T * (1 - 1e-9))
        np.testing.assert_allclose(pos, p1, atol=1e-7)
        np.testing.assert_allclose(vel, 0.0, atol=1e-7)
        pos, vel = traj.sample(t0 + T + 1.0)
        np.testing.assert_array_equal(pos, p1)
        np.testing.assert_array_equal(vel, 0.0)
        assert traj.done(t0 + T + 1e-9) and not traj.done(t0 + 0.5 * T)
        # The reported velocity is the derivative of the reported pose.
        for tau in rng.uniform(0.05, 0.95, size=5) * T:
            h = 1e-6
            fd = (traj.sample(t0 + tau + h)[0] - traj.sample(t0 + tau - h)[0]) / (2 * h)
            np.testing.assert_allclose(traj.sample(t0 + tau)[1], fd, rtol=1e-5, atol=1e-6)


def test_timing_law_is_distance_dependent() -> None:
    start = np.array([0.4, 0.2, 0.0])
    assert CFG.duration_s(start, start) == CFG.min_duration_s
    far = start + np.array([0.1, 0.0, 0.0])
    assert CFG.duration_s(start, far) == pytest.approx(0.1 / CFG.nominal_speed_mps)
    turned = start + np.array([0.0, 0.0, 0.6])
    assert CFG.duration_s(start, turned) == pytest.approx(0.6 / CFG.nominal_yaw_rate_rps)
    both = start + np.array([0.03, 0.04, 0.6])  # 5 cm at 2 cm/s = 2.5 s < 5 s of rotation
    assert CFG.duration_s(start, both) == pytest.approx(0.6 / CFG.nominal_yaw_rate_rps)


def test_arm_tracks_trajectory_and_stops_at_goal() -> None:
    start = np.array([0.45, 0.25, 0.0])
    goal = np.array([0.5, 0.15, 0.4])
    arm = ArmController(CFG, WS, "left", start)
    T = arm.set_target(goal, 0.0)
    cmds, poses, _, t_end = _run(arm, 0.0, int(round(T * CFG.rate_hz)) + 25)
    refs = np.array([arm.trajectory.sample(k * DT + DT)[0] for k in range(len(poses))])
    # Feedforward velocity + PD: the integrated pose stays on the reference.
    assert np.abs(poses - refs)[:, :2].max() < 1e-4
    np.testing.assert_allclose(arm.pose, goal, atol=1e-4)
    np.testing.assert_allclose(cmds[-1], 0.0, atol=1e-3)
    assert arm.motion_done(t_end)


@pytest.mark.parametrize("new_goal", [[0.35, 0.28, -0.3], [0.55, 0.12, 0.5]], ids=["reverse", "sideways"])
def test_new_target_restarts_from_current_pose_and_velocity(new_goal: list[float]) -> None:
    arm = ArmController(CFG, WS, "left", np.array([0.35, 0.28, -0.3]))
    T = arm.set_target(np.array([0.55, 0.12, 0.5]), 0.0)
    _, _, vels_a, t = _run(arm, 0.0, int(0.4 * T * CFG.rate_hz))
    pose_before, vel_before = arm.pose.copy(), arm.velocity.copy()
    assert np.linalg.norm(vel_before[:2]) > 0.5 * CFG.nominal_speed_mps  # genuinely mid-motion

    old_traj = arm.trajectory
    arm.set_target(np.array(new_goal), t)
    p, v = arm.trajectory.sample(t)
    np.testing.assert_array_equal(p, pose_before)
    np.testing.assert_array_equal(v, vel_before)

    _, _, vels_b, t_end = _run(arm, t, int(round(arm.trajectory.duration_s * CFG.rate_hz)) + 25)
    jumps = np.abs(np.diff(np.vstack([vels_a, vels_b]), axis=0))
    # Continuity: no tick, the restart included, changes the velocity by more
    # than the trajectories' peak acceleration allows (25% for the PD's corrections).
    bound = 1.25 * np.maximum(_max_acceleration(old_traj), _max_acceleration(arm.trajectory)) * DT + 1e-5
    assert (jumps <= bound).all()
    # A restart from zero velocity would instead jump by the whole velocity.
    assert np.abs(vel_before[:2]).max() > 10 * bound[:2].max()
    np.testing.assert_allclose(arm.pose, new_goal, atol=1e-4)
    assert arm.motion_done(t_end)


def test_velocity_limits_hold_for_an_aggressive_target() -> None:
    for side, start, goal in (
        ("left", [0.3, 0.1, -0.78], [0.6, 0.3, 0.78]),
        ("right", [0.6, -0.3, 0.78], [0.3, -0.1, -0.78]),
    ):
        arm = ArmController(CFG, WS, side, np.array(start))
        arm.set_target(np.array(goal), 0.0, duration_s=0.2)  # far faster than the limits allow
        cmds, _, vels, t_end = _run(arm, 0.0, 300)
        speeds = np.linalg.norm(cmds[:, :2], axis=1)
        assert speeds.max() == pytest.approx(CFG.max_speed_mps)  # the limit is hit ...
        assert (speeds <= CFG.max_speed_mps * (1 + 1e-12)).all()  # ... and never exceeded
        assert (np.abs(cmds[:, 2]) <= CFG.max_yaw_rate_rps).all()
        assert (np.linalg.norm(vels[:, :2], axis=1) <= CFG.max_speed_mps * (1 + 1e-9)).all()
        assert (np.abs(vels[:, 2]) <= CFG.max_yaw_rate_rps * (1 + 1e-9)).all()
        np.testing.assert_allclose(arm.pose, goal, atol=1e-4)  # it still gets there


def test_targets_and_poses_are_clipped_to_the_workspace() -> None:
    for side, outside in (("left", [0.9, -0.2, 1.5]), ("right", [0.1, 0.2, -1.5])):
        lo, hi = WS.pose_bounds(side)
        arm = ArmController(CFG, WS, side, 0.5 * (lo + hi))
        arm.set_target(np.array(outside), 0.0)
        np.testing.assert_array_equal(arm.desired, np.clip(outside, lo, hi))
        _, poses, _, _ = _run(arm, 0.0, int(round(arm.trajectory.duration_s * CFG.rate_hz)) + 25)
        assert (poses >= lo - 1e-12).all() and (poses <= hi + 1e-12).all()
        np.testing.assert_allclose(arm.pose, arm.desired, atol=1e-6)


def test_integration_stops_at_the_workspace_boundary() -> None:
    lo, hi = WS.pose_bounds("left")
    arm = ArmController(CFG, WS, "left", hi.copy())
    pose = arm.integrate(np.array([0.1, 0.1, 0.5]))  # pushing out of W_k
    np.testing.assert_array_equal(pose, hi)
    np.testing.assert_array_equal(arm.velocity, 0.0)  # the measured velocity is what happened


def test_rig_runs_the_controller_on_the_physics_clock() -> None:
    """SimRig: 50 Hz ticks on the 200 Hz physics, grippers at the integrated poses,
    and a mid-motion retarget keeps the gripper velocity continuous."""
    rig = SimRig(SimConfig(), RigConfig(), "soft")
    assert rig.steps_per_tick == 4
    left0, right0 = rig.measured_poses()
    T = rig.send_desired(left0 + [-0.08, -0.1, 0.4], right0 + [0.05, 0.1, -0.3])
    trajectories = [rig.arms[s].trajectory for s in ("left", "right")]
    retarget = int(0.5 * T * CFG.rate_hz)
    track: list[np.ndarray] = []
    for k in range(int(1.5 * T * CFG.rate_hz)):
        if k == retarget:
            rig.send_desired(left0 + [0.02, -0.05, -0.2], right0 + [-0.05, 0.05, 0.2])
            trajectories += [rig.arms[s].trajectory for s in ("left", "right")]
        rig.advance(rig.steps_per_tick)
        assert rig.step_count == (k + 1) * rig.steps_per_tick
        for side in ("left", "right"):
            np.testing.assert_allclose(rig.sim.gripper_pose(side), rig.arms[side].pose, atol=1e-12)
        track.append(np.concatenate(rig.measured_poses()))
    vel = np.diff(np.array(track), axis=0) * CFG.rate_hz
    accel = np.abs(np.diff(vel, axis=0)) * CFG.rate_hz
    peak = np.max([_max_acceleration(tr) for tr in trajectories], axis=0)
    assert (accel[:, [0, 1]] <= 1.25 * peak[:2] + 1e-3).all()  # left x, y: no velocity step
    assert (accel[:, [3, 4]] <= 1.25 * peak[:2] + 1e-3).all()  # right x, y
    assert np.abs(vel[:, [0, 1, 3, 4]]).max() > 0.01
    assert rig.motion_done()


def test_rig_rejects_a_control_rate_off_the_physics_grid() -> None:
    rig_cfg = RigConfig(control=ControlConfig(rate_hz=30.0))
    with pytest.raises(ConfigError, match=r"^rig.control.rate_hz"):
        SimRig(SimConfig(), rig_cfg, "soft")
