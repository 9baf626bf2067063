"""pipeline.evaluation.servo: Berenson's diminishing-rigidity Jacobian and the damped
least-squares servo; the servo as a policy (pipeline.evaluation.policies) and
the baseline stage on the real rig."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.config import ConfigError, from_mapping
from pipeline.core.mdp import make_observation
from pipeline.edges.cli import run_stage
from pipeline.evaluation.policies import DiminishingRigidityPolicy
from pipeline.evaluation.servo import (
    BaselineConfig,
    diminishing_rigidity_jacobian,
    geodesic_distances,
    servo_step,
    servo_twists,
)
from tests.evalfixtures import TINY, arc, rope_arc, write_goal_folder, write_params

LEFT = np.array([0.5, 0.23, 0.0])
RIGHT = np.array([0.5, -0.23, 0.0])


def rigid_motion(points: np.ndarray, pivot: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
    """Points carried by a planar rigid motion (v_x, v_y, omega) about ``pivot`` for ``dt``."""
    c, s = np.cos(twist[2] * dt), np.sin(twist[2] * dt)
    rot = np.array([[c, -s], [s, c]])
    return (points - pivot) @ rot.T + pivot + twist[:2] * dt


def test_jacobian_is_the_rigid_motion_derivative_weighted_by_geodesic_distance() -> None:
    shape = arc(0.03)
    k = 1.0
    J = diminishing_rigidity_jacobian(shape, LEFT, RIGHT, k)
    assert J.shape == (36, 6)
    d_left, d_right = geodesic_distances(shape)
    assert d_left[0] == 0.0 and d_right[-1] == pytest.approx(0.0)
    assert d_left[-1] == pytest.approx(d_right[0]) and d_left[-1] == pytest.approx(
        np.sum(np.linalg.norm(np.diff(shape, axis=0), axis=1))
    )
    rigid = diminishing_rigidity_jacobian(shape, LEFT, RIGHT, 0.0)
    dt = 1e-6
    for g, pivot in ((0, LEFT), (1, RIGHT)):
        for axis in range(3):
            twist = np.zeros(3)
            twist[axis] = 1.0
            numeric = (rigid_motion(shape, pivot[:2], twist, dt) - shape).ravel() / dt
            np.testing.assert_allclose(rigid[:, 3 * g + axis], numeric, atol=1e-5)
    # exp(-k d): the held end moves fully with its gripper, the far end by exp(-k L)
    np.testing.assert_allclose(J[0::2, 0], np.exp(-k * d_left))
    np.testing.assert_allclose(J[1::2, 4], np.exp(-k * d_right))
    assert J[0, 0] == pytest.approx(1.0) and J[-1, 4] == pytest.approx(1.0)


def test_servo_reduces_the_error_of_its_own_linear_model() -> None:
    cfg = BaselineConfig(max_speed_mps=10.0, max_yaw_rate_rps=10.0)
    shape, goal = arc(0.0), arc(0.03)
    u = servo_twists(goal, shape, LEFT, RIGHT, cfg)
    J = diminishing_rigidity_jacobian(shape, LEFT, RIGHT, cfg.k)
    e = (goal - shape).ravel()
    predicted = e - J @ u * 0.5
    assert np.linalg.norm(predicted) < np.linalg.norm(e)
    assert np.allclose(servo_twists(shape, shape, LEFT, RIGHT, cfg), 0.0)


def test_uniform_shift_moves_both_grippers_and_respects_the_speed_limits() -> None:
    cfg = BaselineConfig()
    shape = arc(0.0)
    u = servo_twists(shape + np.array([0.05, 0.0]), shape, LEFT, RIGHT, cfg)
    assert u[0] > 0 and u[3] > 0  # both move +x
    assert abs(u[1]) < 1e-9 + 1e-3 * abs(u[0]) and abs(u[4]) < 1e-9 + 1e-3 * abs(u[3])
    assert u[0] == pytest.approx(u[3], rel=1e-6)  # symmetric problem, symmetric answer
    for g in (0, 3):
        assert np.linalg.norm(u[g : g + 2]) <= cfg.max_speed_mps + 1e-12
        assert abs(u[g + 2]) <= cfg.max_yaw_rate_rps + 1e-12


def test_policy_has_the_rl_signature_and_leaves_the_limits_to_the_command_layer() -> None:
    policy = DiminishingRigidityPolicy(BaselineConfig(), 0.5)
    shape = arc(0.0)
    obs = np.stack(
        [
            make_observation(shape, shape, LEFT, RIGHT),  # at the goal: stay
            make_observation(arc(0.05), shape, LEFT, RIGHT),
            make_observation(shape + np.array([0.5, 0.0]), shape, LEFT, RIGHT),  # far off: a speed-limited step
        ]
    )
    act = policy(obs)
    assert act.shape == (3, 6)
    np.testing.assert_allclose(act[0], [0.5, 0.23, 0.5, -0.23, 0.0, 0.0], atol=1e-12)
    assert act[2, 0] == pytest.approx(0.5 + BaselineConfig().max_speed_mps * 0.5)  # speed-limited step in +x
    with pytest.raises(ValueError, match=r"expected \(batch, 78\)"):
        policy(obs[:, :70])


def test_servo_step_integrates_the_twists_over_one_period() -> None:
    cfg = BaselineConfig()
    shape, goal = arc(0.0), arc(0.03)
    u = servo_twists(goal, shape, LEFT, RIGHT, cfg)
    left, right = servo_step(goal, shape, LEFT, RIGHT, cfg, 0.5)
    np.testing.assert_allclose(left, LEFT + 0.5 * u[:3])
    np.testing.assert_allclose(right, RIGHT + 0.5 * u[3:])


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"baseline.damping: must be >= 0.0"):
        from_mapping(BaselineConfig, {"damping": -1.0}, "baseline")
    with pytest.raises(ConfigError, match=r"baseline.gian: unknown key"):
        from_mapping(BaselineConfig, {"gian": 1.0}, "baseline")


@pytest.mark.slow
def test_stage_baseline_sim_runs_the_protocol(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.edges import mlflow_runs
    from pipeline.edges.rerun_viz import rrd_entities
    from stages import baseline

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    tracked = write_goal_folder(tmp_path / "soft" / "tracked")
    params = write_params(tmp_path, {"evaluate": {**TINY, "n_random_sequences": 0}, "baseline": {"k": 1.0, "gain": 1.0}})
    out = tmp_path / "reports" / "eval" / "sim" / "baseline-soft.json"
    rrd = tmp_path / "reports" / "rerun" / "sim" / "baseline-soft.rrd"
    argv = ["--params", str(params), "--material", "soft", "--mode", "sim", "--tracked", str(tracked)]
    argv += ["--out", str(out), "--rrd", str(rrd), "--log-dir", str(tmp_path / "logs")]
    assert run_stage(baseline.main, argv) == 0
    m = json.loads(out.read_text())
    assert (m["policy"], m["mode"], m["material"]) == ("baseline-soft", "sim", "soft")
    assert m["baseline"]["k"] == 1.0 and "selection" not in m
    per = np.array(m["rmse_per_shape"])
    assert per.shape == (8,) and np.isfinite(per).all() and (per < 0.2).all()
    assert list(m["protocols"]) == ["paper", "inversion", "single"]
    assert rrd_entities(rrd)["/paper/current"] == 8 * 20 + 1
    client = mlflow_runs.make_client()
    runs = client.search_runs([client.get_experiment_by_name("baselines").experiment_id])
    assert runs[0].info.run_name == "baseline-soft-sim"
    assert runs[0].data.metrics["eval_sim/rmse_mean"] == pytest.approx(m["rmse_mean"])


@pytest.mark.slow
def test_stage_baseline_runs_the_reference_policies_through_the_same_evaluation(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--policy baseline,do_nothing,end_pose_replay``: one invocation per mode, ``{policy}`` in the paths."""
    from pipeline.edges import mlflow_runs
    from stages import baseline

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    # goals of the rope's own length (reachable), one bow each way at two chords
    shapes = [rope_arc(chord, sign) for chord in (0.5, 0.45) for sign in (1.0, -1.0)]
    tracked = write_goal_folder(tmp_path / "soft" / "tracked", shapes=shapes, ids=(20, 21, 22, 23))
    evaluate = {"n_shapes": 2, "sequence_pattern": ["convex", "concave"], "single_hold_s": 4.0, "n_single_goals": 4}
    evaluate_section = {**TINY, **evaluate, "n_random_sequences": 0, "protocols": ["paper", "single"]}
    params = write_params(tmp_path, {"evaluate": evaluate_section, "baseline": {"k": 10.0}})  # k of the tuned range
    out = tmp_path / "reports" / "eval" / "sim" / "{policy}-soft.json"
    argv = ["--params", str(params), "--material", "soft", "--mode", "sim", "--tracked", str(tracked)]
    argv += ["--out", str(out), "--log-dir", str(tmp_path / "logs" / "{policy}-soft")]
    assert run_stage(baseline.main, [*argv, "--policy", "baseline,do_nothing,end_pose_replay"]) == 0
    folder = out.parent
    assert sorted(p.name for p in folder.iterdir()) == ["baseline-soft.json", "do_nothing-soft.json", "end_pose_replay-soft.json"]
    m = {name: json.loads((folder / f"{name}-soft.json").read_text()) for name in ("baseline", "do_nothing", "end_pose_replay")}
    for name, metrics in m.items():
        assert (metrics["policy"], metrics["mode"], list(metrics["protocols"])) == (f"{name}-soft", "sim", ["paper", "single"])
        assert [g["episode"] for g in metrics["protocols"]["paper"]["goals"]] == [20, 21]
        assert (tmp_path / "logs" / f"{name}-soft" / "paper.mcap").exists()
    assert m["do_nothing"]["reference"] == "do_nothing" and "baseline" not in m["do_nothing"]
    reach = m["end_pose_replay"]["reachability"]
    assert reach["protocol"] == "single" and [g["episode"] for g in reach["goals"]] == [20, 21, 22, 23]
    assert all(g["reachable"] == (g["rmse_m"] <= reach["tol_m"]) for g in reach["goals"])
    # do-nothing holds the start, so its error is each goal's distance from there; the servo removes part of it
    single = {name: np.array([g["rmse_m"] for g in m[name]["protocols"]["single"]["goals"]]) for name in m}
    assert single["baseline"].mean() < single["do_nothing"].mean()
    client = mlflow_runs.make_client()
    runs = client.search_runs([client.get_experiment_by_name("baselines").experiment_id])
    assert {r.info.run_name for r in runs} == {"baseline-soft-sim", "do_nothing-soft-sim", "end_pose_replay-soft-sim"}

    # several policies need {policy} in every output path; unknown names are refused
    flat = [a.replace("{policy}-soft", "all") for a in argv]
    assert run_stage(baseline.main, [*flat, "--policy", "baseline,do_nothing"]) == 2
    assert run_stage(baseline.main, [*argv, "--policy", "baseline,oracle"]) == 2
