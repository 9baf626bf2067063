"""The command layer every policy passes (pipeline/rig/command.py) and the motion law after it
(pipeline/rig/control.py): limits hold, and aiming near buys no speed."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.workspace import Workspace
from pipeline.rig.command import CommandLayer
from pipeline.rig.control import ArmController, ControlConfig

WS = Workspace()
LAYER = CommandLayer(WS, 0.545)


def test_stretch_limit_keeps_the_midpoint_and_the_yaws() -> None:
    left, right = LAYER.apply(np.array([0.5, 0.3, 0.1]), np.array([0.3, -0.3, -0.1]))  # 0.63 m apart
    assert LAYER.distance_m(left, right) == pytest.approx(0.545, abs=1e-9)
    np.testing.assert_allclose(0.5 * (left[:2] + right[:2]), [0.4, 0.0], atol=1e-12)
    assert (left[2], right[2]) == (0.1, -0.1)


def test_limits_hold_for_any_command_and_apply_is_idempotent() -> None:
    rng = np.random.default_rng(0)
    for _ in range(2000):
        left = rng.uniform([-0.5, -0.5, -3.0], [1.5, 1.0, 3.0])
        right = rng.uniform([-0.5, -1.0, -3.0], [1.5, 0.5, 3.0])
        new_l, new_r = LAYER.apply(left, right)
        assert LAYER.distance_m(new_l, new_r) <= 0.545 + 1e-12
        np.testing.assert_array_equal(WS.clip_pose(new_l, "left"), new_l)
        np.testing.assert_array_equal(WS.clip_pose(new_r, "right"), new_r)
        again = LAYER.apply(new_l, new_r)
        np.testing.assert_array_equal(again[0], new_l)
        np.testing.assert_array_equal(again[1], new_r)


def test_a_command_within_the_limits_is_unchanged() -> None:
    left, right = np.array([0.45, 0.2, 0.3]), np.array([0.5, -0.2, -0.2])
    out = LAYER.apply(left, right)
    np.testing.assert_array_equal(out[0], left)
    np.testing.assert_array_equal(out[1], right)


def test_a_limit_below_what_the_workspace_allows_is_an_error() -> None:
    with pytest.raises(ValueError, match="max_gripper_distance_m"):
        CommandLayer(WS, 0.1).apply(np.array([0.5, 0.3, 0.0]), np.array([0.5, -0.3, 0.0]))


def _arrival_s(cfg: ControlConfig, start: np.ndarray, targets: list[np.ndarray], period_s: float, tol_m: float = 1e-3) -> float:
    """Time until the gripper is within ``tol_m`` of the last target, sending ``targets[i]`` at i * period."""
    arm = ArmController(cfg, WS, "left", start)
    dt = 1.0 / cfg.rate_hz
    ticks_per_query = int(round(period_s / dt))
    final = targets[-1]
    for tick in range(int(120 / dt)):
        if tick % ticks_per_query == 0:
            arm.set_target(targets[min(tick // ticks_per_query, len(targets) - 1)])
        arm.integrate(arm.update())
        if np.linalg.norm(arm.pose[:2] - final[:2]) < tol_m and abs(arm.pose[2] - final[2]) < 1e-2:
            return (tick + 1) * dt
    raise AssertionError("never arrived")


@pytest.mark.parametrize("move_m", [0.05, 0.15, 0.2])
def test_one_command_and_small_steps_arrive_within_ten_percent(move_m: float) -> None:
    cfg = ControlConfig()
    start = np.array([0.35, 0.12, 0.0])
    goal = start + np.array([move_m * 0.8, move_m * 0.6, 0.0])
    once = _arrival_s(cfg, start, [goal], 0.5)
    # the servo's way: 2.5 cm per 0.5 s query along the line (more than the law's 1 cm per query)
    n = int(np.ceil(move_m / 0.025))
    steps = [start + (goal - start) * min(1.0, (i + 1) / n) for i in range(n)]
    stepped = _arrival_s(cfg, start, steps, 0.5)
    assert stepped == pytest.approx(once, rel=0.10)
    assert once == pytest.approx(move_m / cfg.nominal_speed_mps, rel=0.10)  # the law's speed, not the distance's


def test_resending_the_same_target_changes_nothing() -> None:
    cfg = ControlConfig()
    start, goal = np.array([0.35, 0.12, 0.0]), np.array([0.5, 0.25, 0.3])
    a, b = ArmController(cfg, WS, "left", start), ArmController(cfg, WS, "left", start)
    a.set_target(goal)
    b.set_target(goal)
    for tick in range(500):
        if tick % 25 == 0:
            b.set_target(goal)
        a.integrate(a.update())
        b.integrate(b.update())
    np.testing.assert_array_equal(a.state(), b.state())


def test_translation_and_yaw_arrive_together() -> None:
    cfg = ControlConfig()
    start, goal = np.array([0.35, 0.12, 0.0]), np.array([0.45, 0.12, 0.6])  # 5 s of yaw, 5 s of translation
    arm = ArmController(cfg, WS, "left", start)
    arm.set_target(goal)
    refs = []
    for _ in range(400):
        arm.integrate(arm.update())
        refs.append(arm.reference.copy())
    refs_arr = np.array(refs)
    done_xy = int(np.argmax(np.linalg.norm(refs_arr[:, :2] - goal[:2], axis=1) < 1e-12))
    done_yaw = int(np.argmax(np.abs(refs_arr[:, 2] - goal[2]) < 1e-12))
    assert abs(done_xy - done_yaw) <= 1
    assert arm.motion_done()
