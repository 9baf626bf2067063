"""pipeline.evaluation.evaluate + stages.evaluate_sim/robot: the four test protocols
on the real MuJoCo rig with tiny budgets (1 s holds, 2 random sequences, 2 single
goals), scored from real MCAP logs, with real broken inputs (a missing policy, an
unstable sim, a non-finite action)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.config import Params
from pipeline.core.files import atomic_write_json
from pipeline.core.shape import N_POINTS, resample_polyline, rmse
from pipeline.edges.cli import run_stage
from pipeline.edges.rerun_viz import rrd_entities, write_evaluation_rrd
from pipeline.evaluation.config import EvaluationError, PolicyError
from pipeline.evaluation.evaluate import EvaluationConfigs, EvaluationPaths, evaluate_policy, rescore_logs
from pipeline.evaluation.policies import PolicySource, load_policy, policy_source
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import CameraConfig, MaterialPreset, SimConfig
from tests.evalfixtures import (
    REPO,
    TINY,
    decode,
    out_paths,
    save_policy,
    tiny_cfg,
    tiny_configs,
    write_params,
)


@pytest.fixture
def model(tmp_path: Path) -> Path:
    return save_policy(tmp_path / "models" / "soft-aug8-s0")


def trained(model: Path, name: str = "soft-aug8-s0") -> PolicySource:
    return policy_source(name, "soft", load_policy(model))


# --------------------------------------------------------------------------- sim mode end to end


@pytest.mark.slow
def test_sim_evaluation_scores_its_logs_and_writes_metrics_and_rrd(tmp_path: Path, tracked: Path, model: Path) -> None:
    cfg = tiny_cfg()
    paths = out_paths(tmp_path, tracked)
    m = evaluate_policy(
        trained(model),
        "sim",
        paths,
        EvaluationConfigs(SimConfig(), RigConfig(), LogConfig(), cfg),
        write_rrd=write_evaluation_rrd,
    )
    written = json.loads(paths.out_json.read_text())
    assert written["rmse_per_shape"] == m["rmse_per_shape"]
    assert (written["material"], written["policy"], written["mode"], written["shape_source"]) == (
        "soft",
        "soft-aug8-s0",
        "sim",
        "ground_truth",
    )
    per = np.array(written["rmse_per_shape"])
    assert per.shape == (8,) and np.isfinite(per).all() and (per > 0).all() and (per < 0.2).all()
    assert written["rmse_mean"] == pytest.approx(per.mean()) and written["rmse_std"] == pytest.approx(per.std())
    assert written["rmse_min"] == pytest.approx(per.min()) and written["rmse_max"] == pytest.approx(per.max())
    assert 0.0 <= written["inversion_success"] <= 1.0
    assert [s["episode"] for s in written["paper_sequence"]] == [20, 21, 22, 23, 24, 25, 26, 27]
    finals = written["final_shapes"]
    assert len(finals) == 8 and np.array(finals[0]["goal"]).shape == (18, 2) and np.array(finals[0]["reached"]).shape == (18, 2)
    rand = written["random"]
    assert rand["n_sequences"] == 2 and rand["n_sets"] == 1 and len(rand["sequence_rmse_mean"]) == 2
    for key in ("rmse_mean", "rmse_std", "rmse_min", "rmse_max", "order_sensitivity", "order_sensitivity_sequence"):
        assert math.isfinite(rand[key]) and rand[key] >= 0.0
    assert written["sim_time_s"] == pytest.approx(4 * 8 * 1.0 + 2 * 2.0)
    assert written["config"]["evaluate"]["hold_s"] == 1.0

    # Every protocol, per goal: the test episode, its class, where it was scored and its RMSE.
    protocols = written["protocols"]
    assert list(protocols) == ["paper", "inversion", "random", "single"]
    assert [(g["episode"], g["sequence"], g["position"]) for g in protocols["paper"]["goals"]] == [
        (k, "paper", j) for j, k in enumerate(range(20, 28))
    ]
    assert [g["rmse_m"] for g in protocols["paper"]["goals"]] == written["rmse_per_shape"]
    assert [g["episode"] for g in protocols["inversion"]["goals"]] == [21, 22, 20, 24, 25, 23, 26, 27]
    assert [g["class"] for g in protocols["inversion"]["goals"]] == list(cfg.sequence_pattern)
    assert protocols["random"]["n_goals"] == 16 and protocols["random"]["n_sequences"] == 2
    assert protocols["random"]["mean"] == pytest.approx(rand["rmse_mean"])
    assert [(g["episode"], g["sequence"], g["position"]) for g in protocols["single"]["goals"]] == [
        (20, "single_000", 0),
        (21, "single_001", 0),
    ]
    for entry in protocols.values():
        values = [g["rmse_m"] for g in entry["goals"]]
        assert entry["mean"] == pytest.approx(np.mean(values)) and entry["std"] == pytest.approx(np.std(values))
    assert written["selection_rmse_m"] == pytest.approx(np.mean([e["mean"] for e in protocols.values()]))
    assert written["goal_episodes"] == list(range(20, 30)) and written["stand_ins"] == []

    # The log decodes with the stock mcap readers, follows the topic contract and carries the goals.
    logs = sorted(paths.log_dir.glob("*.mcap"))
    names = ["inversion.mcap", "paper.mcap", "random_000.mcap", "random_001.mcap", "single_000.mcap", "single_001.mcap"]
    assert [p.name for p in logs] == names
    single = [json.loads(m.data) for _, m in decode(paths.log_dir / "single_001.mcap")[LogConfig().topics.events]]
    assert single[0]["sequence"] == "single" and single[0]["hold_s"] == 2.0
    assert sum(e["type"] == "target" for e in single) == 2 * 2 and [
        e["source_episode"] for e in single if e["type"] == "goal"
    ] == [21]
    msgs = decode(paths.log_dir / "paper.mcap")
    topics = LogConfig().topics
    for topic in (topics.left_pose, topics.right_pose, topics.left_cmd, topics.right_cmd, topics.ground_truth, topics.tf_static):
        assert topic in msgs
    assert topics.color not in msgs  # sim mode renders no camera by default
    assert len(msgs[topics.left_pose]) == 8 * 20 + 1  # 20 Hz over 8 x 1 s, plus the start
    events = [(t, json.loads(m.data)) for t, m in msgs[topics.events]]
    goals = [(t, e) for t, e in events if e["type"] == "goal"]
    assert [e["source_episode"] for _, e in goals] == [20, 21, 22, 23, 24, 25, 26, 27]
    assert len(goals[0][1]["shape"]) == 36
    assert sum(e["type"] == "target" for _, e in events) == 8 * 2  # 2 Hz policy queries
    assert events[0][1]["type"] == "start" and events[-1][1]["type"] == "end"

    # Re-scoring independently: the ground truth at each window's end vs the goal.
    gt = [
        (t, resample_polyline(np.array([[p.position.x, p.position.y] for p in msg.poses]), N_POINTS))
        for t, msg in msgs[topics.ground_truth]
    ]
    ends = [t for t, _ in goals[1:]] + [events[-1][0]]
    for (_, goal), end, value in zip(goals, ends, written["rmse_per_shape"], strict=True):
        reached = [s for t, s in gt if t <= end][-1]
        assert float(rmse(np.array(goal["shape"]).reshape(18, 2), reached)) == pytest.approx(value, abs=1e-12)
    np.testing.assert_allclose(finals[-1]["reached"], reached, atol=1e-12)

    # --score-logs path: the same numbers from the same logs.
    again = rescore_logs(EvaluationPaths(None, tmp_path / "rescored.json", None, paths.log_dir), LogConfig(), cfg)
    assert again["rmse_per_shape"] == written["rmse_per_shape"]
    assert again["random"] == written["random"] and again["protocols"] == written["protocols"]
    assert (again["policy"], again["material"], again["mode"]) == ("soft-aug8-s0", "soft", "sim")

    # The Rerun recording loads and has every stream of every sequence.
    rows = rrd_entities(paths.rrd)
    for seq in ("paper", "inversion", "random_000", "random_001"):
        assert rows[f"/{seq}/goal"] == 8
        assert rows[f"/{seq}/current"] == 8 * 20 + 1
        assert rows[f"/{seq}/grippers"] == 8 * 20 + 1
        assert rows[f"/{seq}/rmse"] >= 8 * 20
        assert rows[f"/{seq}/rmse_window_end"] == 8
    assert "/summary" in rows


@pytest.mark.slow
def test_robot_mode_tracks_camera_frames_and_scores_the_tracked_shape(tmp_path: Path, tracked: Path, model: Path) -> None:
    """Fig. 2 loop plumbing with an injected tracker (the simulator's state, offset 2 mm in x)."""
    cfg = tiny_cfg(protocols=["paper"])
    sim_cfg, rig_cfg = SimConfig(), RigConfig()
    rig = SimRig(sim_cfg, rig_cfg, "soft")
    calls = {"reset": 0, "update": 0}

    class OffsetTracker:
        def reset(self, left_pose: np.ndarray, right_pose: np.ndarray) -> None:
            calls["reset"] += 1

        def update(self, rgb: np.ndarray, depth_m: np.ndarray, left_pose: np.ndarray, right_pose: np.ndarray) -> np.ndarray:
            assert rgb.shape == (sim_cfg.camera.height, sim_cfg.camera.width, 3) and depth_m.shape == rgb.shape[:2]
            calls["update"] += 1
            return rig.sim.shape() + np.array([0.002, 0.0])

    paths = out_paths(tmp_path, tracked, "robot")
    try:
        m = evaluate_policy(
            trained(model), "robot", paths, EvaluationConfigs(sim_cfg, rig_cfg, LogConfig(), cfg),
            tracker=OffsetTracker(), rig=rig, write_rrd=write_evaluation_rrd,
        )  # fmt: skip
    finally:
        rig.sim.close()
    assert calls == {"reset": 1, "update": 1 + 8 * 10}  # the start frame, then 10 Hz
    assert m["shape_source"] == "tracked" and m["random"]["n_sequences"] == 0
    gt = m["ground_truth"]
    assert np.allclose(gt["tracking_rmse_at_window_end_m"], 0.002, atol=2e-4)
    assert abs(m["rmse_mean"] - gt["rmse_mean"]) <= 0.0021
    msgs = decode(paths.log_dir / "paper.mcap")
    topics = LogConfig().topics
    assert len(msgs[topics.color]) == 1 + 8 * 10 and len(msgs[topics.depth]) == 1 + 8 * 10
    shapes = [json.loads(msg.data) for _, msg in msgs[topics.events] if json.loads(msg.data)["type"] == "shape"]
    assert len(shapes) == 1 + 8 * 10 and len(shapes[0]["shape"]) == 36
    rows = rrd_entities(paths.rrd)
    assert rows["/paper/camera"] == 1 + 8 * 10 and rows["/paper/ground_truth"] == 8 * 20 + 1
    assert rows["/paper/current"] == 1 + 8 * 10


def _tracking_available() -> bool:
    try:
        import pipeline.tracking  # noqa: F401
    except Exception:  # noqa: BLE001 - a half-written or missing module
        return False
    return True


@pytest.mark.skipif(not _tracking_available(), reason="pipeline.tracking not importable")
@pytest.mark.slow
def test_robot_mode_with_the_project_tracker(tmp_path: Path, tracked: Path, model: Path) -> None:
    from pipeline.evaluation.rollout import load_online_tracker

    sim_cfg = SimConfig()
    tracker = load_online_tracker(Params.read(REPO / "params.yaml"), "soft", sim_cfg.camera)
    paths = out_paths(tmp_path, tracked, "robot")
    m = evaluate_policy(trained(model), "robot", paths, tiny_configs(sim_cfg, protocols=["paper"]), tracker=tracker)
    assert m["shape_source"] == "tracked"
    assert max(m["ground_truth"]["tracking_rmse_at_window_end_m"]) < 0.01  # tracking error at the scored instants
    assert np.isfinite(m["rmse_per_shape"]).all()


# --------------------------------------------------------------------------- stage CLI + MLflow


@pytest.mark.slow
def test_stage_evaluate_sim_writes_outputs_and_logs_to_mlflow(
    tmp_path: Path, tracked: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pipeline.core import config
    from pipeline.edges import mlflow_runs
    from stages import evaluate_sim

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    with mlflow_runs.stage_run("train", "aug_sweep", "soft-aug8-s0", {"material": "soft"}) as train_run:
        pass
    spec = {
        "run": "soft-aug8-s0",
        "material": "soft",
        "ratio": 8.0,
        "alpha": 2.5,
        "seed": 0,
        "strategy": "intra",
        "study": "aug_sweep",
    }
    model = save_policy(tmp_path / "models" / "soft-aug8-s0", {"run": spec, "mlflow_run_id": train_run.run_id})
    params = write_params(tmp_path, {"evaluate": {**TINY, "n_random_sequences": 0, "protocols": ["paper", "single"]}})
    paths = out_paths(tmp_path, tracked)
    argv = ["--params", str(params), "--run", "soft-aug8-s0", "--model", str(model), "--tracked", str(tracked)]
    argv += ["--out", str(paths.out_json), "--rrd", str(paths.rrd), "--log-dir", str(paths.log_dir)]
    reads: list[Path] = []
    read_params = config.read_params
    monkeypatch.setattr(config, "read_params", lambda path="params.yaml": reads.append(Path(path)) or read_params(path))
    assert run_stage(evaluate_sim.main, argv) == 0
    assert reads == [params]  # params.yaml is read once per evaluation
    m = json.loads(paths.out_json.read_text())
    assert m["run"] == "soft-aug8-s0" and m["train"]["alpha"] == 2.5 and m["train"]["study"] == "aug_sweep"
    assert paths.rrd.stat().st_size > 0

    client = mlflow_runs.make_client()
    exp = client.get_experiment_by_name("aug_sweep")
    runs = {r.info.run_name: r for r in client.search_runs([exp.experiment_id])}
    # Named after the model's values (an -S edit of alpha renames it), its experiments key a tag.
    own = runs["evaluate_sim-soft-8x-a2p5-s0"]
    assert own.data.tags["run_key"] == "soft-aug8-s0"
    assert own.data.metrics["eval_sim/rmse_mean"] == pytest.approx(m["rmse_mean"])
    assert own.data.tags["stage"] == "evaluate_sim" and own.data.params["evaluate.hold_s"] == "1.0"
    train = client.get_run(train_run.run_id)
    assert train.data.metrics["eval_sim/rmse_mean"] == pytest.approx(m["rmse_mean"])
    assert train.data.metrics["eval_sim/rmse_shape_7"] == pytest.approx(m["rmse_per_shape"][7])

    rescored = tmp_path / "rescored.json"
    argv = ["--params", str(params), "--run", "soft-aug8-s0", "--model", str(model), "--out", str(rescored)]
    assert run_stage(evaluate_sim.main, argv + ["--score-logs", str(paths.log_dir)]) == 0
    assert json.loads(rescored.read_text())["rmse_per_shape"] == m["rmse_per_shape"]


# --------------------------------------------------------------------------- bad inputs


@pytest.mark.slow
def test_stage_with_a_missing_policy_fails_cleanly(tmp_path: Path, tracked: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stages import evaluate_sim

    params = write_params(tmp_path, {"evaluate": TINY})
    model = tmp_path / "models" / "gone"
    model.mkdir(parents=True)
    atomic_write_json(model / "config.json", {"run": {"material": "soft", "study": "s"}})
    out = tmp_path / "out.json"
    argv = ["--params", str(params), "--run", "gone", "--model", str(model), "--tracked", str(tracked), "--out", str(out)]
    assert run_stage(evaluate_sim.main, argv + ["--log-dir", str(tmp_path / "logs")]) == 2
    assert f"{model / 'policy_weights.npz'}: policy weights not found" in capsys.readouterr().err
    assert not out.exists()


def test_unstable_sim_stops_with_the_step_and_writes_no_metrics(
    tmp_path: Path, tracked: Path, model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    brittle = MaterialPreset(bend_pa=1e12, twist_pa=1e12, damping=0.0, rgba=(1.0, 0.0, 0.0, 1.0))
    sim_cfg = SimConfig(timestep_s=0.01, materials={"soft": brittle})
    paths = out_paths(tmp_path, tracked)
    paths.log_dir.mkdir(parents=True)
    (paths.log_dir / "paper.mcap").write_bytes(b"the previous evaluation's log")
    with pytest.raises(EvaluationError, match=r"paper sequence, at its start: simulation became unstable"):
        evaluate_policy(trained(model, "p"), "sim", paths, tiny_configs(sim_cfg), write_rrd=write_evaluation_rrd)
    assert not paths.out_json.exists() and not paths.rrd.exists()
    # The failed rollout was recorded aside: the previous logs are intact, and no staging folder is left.
    assert [p.name for p in paths.log_dir.iterdir()] == ["paper.mcap"]
    assert (paths.log_dir / "paper.mcap").read_bytes() == b"the previous evaluation's log"
    assert [p.name for p in paths.log_dir.parent.iterdir()] == [paths.log_dir.name]


def test_non_finite_action_names_the_policy_step(tmp_path: Path, tracked: Path) -> None:
    class NanAfterTwo:
        def __init__(self) -> None:
            self.n = 0

        def __call__(self, obs: np.ndarray) -> np.ndarray:
            self.n += 1
            out = np.array([[0.5, 0.2, 0.5, -0.2, 0.0, 0.0]])
            return out * np.nan if self.n > 2 else out

    paths = out_paths(tmp_path, tracked)
    with pytest.raises(
        PolicyError, match=r"policy step 2 \(goal 1, test episode 21, t=1.00 s\): policy returned a non-finite action"
    ):
        evaluate_policy(policy_source("p", "soft", NanAfterTwo()), "sim", paths, tiny_configs())
    assert not paths.out_json.exists()


# --------------------------------------------------------------------------- worker processes


def _log_bytes(log_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(log_dir.glob("*.mcap"))}


@pytest.mark.slow
def test_workers_change_wall_time_only_sim(tmp_path: Path, tracked: Path, model: Path) -> None:
    """The same sequences in 1 and 2 worker processes: byte-identical logs and the same metrics file."""
    from pipeline.evaluation.policies import trained_source

    source = trained_source("soft-aug8-s0", model, "soft", {})
    outs = {}
    for workers in (1, 2):
        paths = out_paths(tmp_path / f"w{workers}", tracked)
        evaluate_policy(source, "sim", paths, tiny_configs(workers=workers))
        metrics = json.loads(paths.out_json.read_text())
        metrics["logs"] = [Path(p).name for p in metrics["logs"]]  # the only difference: the two output folders
        outs[workers] = (_log_bytes(paths.log_dir), metrics)
    logs1, metrics1 = outs[1]
    logs2, metrics2 = outs[2]
    assert sorted(logs1) == [
        "inversion.mcap",
        "paper.mcap",
        "random_000.mcap",
        "random_001.mcap",
        "single_000.mcap",
        "single_001.mcap",
    ]
    assert logs1 == logs2
    assert metrics1 == metrics2 and "workers" not in metrics1["config"]["evaluate"]


@pytest.mark.slow
def test_workers_change_wall_time_only_robot(tmp_path: Path, tracked: Path, model: Path) -> None:
    """Robot mode (rendering, depth noise, the project's online tracker) in 1 and 2 workers."""
    from pipeline.evaluation.policies import trained_source
    from pipeline.evaluation.rollout import load_online_tracker

    sim_cfg = SimConfig(camera=CameraConfig(depth_noise_m=0.002))  # the per-sequence noise seeding is exercised
    source = trained_source("soft-aug8-s0", model, "soft", {})
    logs = {}
    for workers in (1, 2):
        tracker = load_online_tracker(Params.read(REPO / "params.yaml"), "soft", sim_cfg.camera)
        paths = out_paths(tmp_path / f"w{workers}", tracked, "robot")
        cfgs = tiny_configs(sim_cfg, protocols=["paper", "single"], workers=workers)
        evaluate_policy(source, "robot", paths, cfgs, tracker=tracker)
        logs[workers] = _log_bytes(paths.log_dir)
    assert sorted(logs[1]) == ["paper.mcap", "single_000.mcap"]
    assert logs[1] == logs[2]


@pytest.mark.slow
def test_a_failing_worker_stops_the_evaluation_with_its_error(tmp_path: Path, tracked: Path) -> None:
    """A weights file that is not one: the workers' error reaches the caller; nothing is written."""
    from pipeline.evaluation.policies import trained_source

    bad = save_policy(tmp_path / "models" / "bad")
    (bad / "policy_weights.npz").write_bytes(b"not an npz archive")
    paths = out_paths(tmp_path, tracked)
    with pytest.raises(PolicyError, match=r"policy_weights.npz: sha256 differs"):
        evaluate_policy(trained_source("bad", bad, "soft", {}), "sim", paths, tiny_configs(workers=2))
    assert not paths.out_json.exists() and not paths.log_dir.exists()
    assert [p.name for p in paths.log_dir.parent.iterdir()] == []  # no staging folder left
