"""pipeline.evaluate + stages.evaluate_sim/robot: the paper's test protocol on the
real MuJoCo rig with tiny budgets (1 s holds, 2 random sequences), scored from
real MCAP logs, with real broken inputs (policy files, goals, an unstable sim)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import torch
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from pipeline.config import ConfigError, from_mapping
from pipeline.episodes import SHAPE, TRACKED_EPISODE_SCHEMA, atomic_write_json, episode_path, fixed_list, write_table
from pipeline.evaluate import (
    CLASSES,
    EvaluateConfig,
    EvaluationError,
    EvaluationPaths,
    PolicyError,
    evaluate_policy,
    load_goal_pool,
    load_policy,
    make_paper_sequence,
    make_random_sequences,
    make_sequences,
    read_sequence_log,
    rescore_logs,
)
from pipeline.logs import LogConfig, LogWriter
from pipeline.rig import RigConfig, SimRig
from pipeline.shape import N_POINTS, resample_polyline, rmse
from pipeline.sim import MaterialPreset, SimConfig
from pipeline.stage import run_stage
from pipeline.viz import rrd_entities, write_evaluation_rrd

# Ten test goals: 2 straight, 4 convex, 4 concave (mean signed bow, m); ids 20..29.
BOWS = (0.0, 0.03, -0.03, 0.004, 0.04, -0.04, 0.05, -0.05, 0.02, -0.02)
TEST_IDS = tuple(range(20, 30))
TINY = {"hold_s": 1.0, "n_random_sequences": 2, "n_random_sequences_robot": 2, "orders_per_set": 2}
REPO = Path(__file__).resolve().parents[1]


def write_params(folder: Path, sections: dict[str, dict[str, Any]]) -> Path:
    """The repository's params.yaml with the given sections merged in, written to ``folder``."""
    data = yaml.safe_load((REPO / "params.yaml").read_text())
    for name, values in sections.items():
        data[name] = {**(data.get(name) or {}), **values}
    path = folder / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def arc(bow_m: float, chord_m: float = 0.46, x_m: float = 0.5) -> np.ndarray:
    """(18, 2) arc from the left (+y) to the right (-y) gripper; mean bow ~ 0.64 * amplitude."""
    s = np.linspace(0.0, 1.0, N_POINTS)
    amp = bow_m / np.mean(np.sin(np.pi * s))
    return np.stack([x_m + amp * np.sin(np.pi * s), 0.5 * chord_m - chord_m * s], axis=1)


def episode_table(k: int, goal: np.ndarray, n: int = 3, goal_width: int = 36) -> pa.Table:
    left = np.repeat([[0.5, 0.23, 0.0]], n, axis=0)
    right = np.repeat([[0.5, -0.23, 0.0]], n, axis=0)
    flat = np.repeat(np.ravel(goal)[None], n, axis=0)
    return pa.table(
        {
            "episode_index": pa.array(np.full(n, k), pa.int64()),
            "frame_index": pa.array(np.arange(n), pa.int64()),
            "timestamp": pa.array(np.arange(n) / 10.0),
            "pose_left": fixed_list(left, 3),
            "pose_right": fixed_list(right, 3),
            "cmd_left": fixed_list(left, 3),
            "cmd_right": fixed_list(right, 3),
            "shape": fixed_list(np.repeat(arc(0.0).ravel()[None], n, axis=0), 36),
            "goal": fixed_list(flat[:, :goal_width] if goal_width <= 36 else flat, goal_width),
            "track_quality": pa.array(np.zeros(n, np.int8), pa.int8()),
            "gt_shape": pa.nulls(n, SHAPE),
        }
    )


def write_goal_folder(folder: Path, bows: tuple[float, ...] = BOWS, ids: tuple[int, ...] = TEST_IDS) -> Path:
    """A tracked folder whose split.test episodes end in the given arcs (two train episodes too)."""
    for k in (0, 1):
        write_table(episode_path(folder, k), episode_table(k, arc(0.01)), TRACKED_EPISODE_SCHEMA)
    for k, bow in zip(ids, bows, strict=True):
        write_table(episode_path(folder, k), episode_table(k, arc(bow)), TRACKED_EPISODE_SCHEMA)
    atomic_write_json(folder / "meta" / "info.json", {"fps": 10, "split": {"train": [0, 1], "test": list(ids)}})
    return folder


class GoalSeekingPolicy(torch.nn.Module):
    """A real TorchScript policy: grippers follow the goal's end points, the x of the
    middle shifts towards the goal bow. Maps (B, 78) -> (B, 6) inside the workspace."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("lo", torch.tensor([0.3, 0.1, 0.3, -0.3, -0.785, -0.785]))
        self.register_buffer("hi", torch.tensor([0.6, 0.3, 0.6, -0.1, 0.785, 0.785]))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        goal = obs[:, :36].reshape(-1, 18, 2)
        bow = goal[:, :, 0].mean(dim=1) - 0.5 * (goal[:, 0, 0] + goal[:, 17, 0])
        yaw = 4.0 * bow
        out = torch.stack([goal[:, 0, 0], goal[:, 0, 1], goal[:, 17, 0], goal[:, 17, 1], yaw, -yaw], dim=1)
        return torch.maximum(torch.minimum(out, self.hi), self.lo)


class WrongInput(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(10, 6)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.lin(obs)


class WrongOutput(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(78, 5)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.lin(obs)


def save_policy(folder: Path, module: torch.nn.Module, info: dict[str, Any] | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    torch.jit.script(module).save(str(folder / "policy.pt"))
    if info is not None:
        atomic_write_json(folder / "config.json", info)
    return folder


@pytest.fixture
def tracked(tmp_path: Path) -> Path:
    return write_goal_folder(tmp_path / "soft" / "tracked")


@pytest.fixture
def model(tmp_path: Path) -> Path:
    return save_policy(tmp_path / "models" / "soft-aug8-s0", GoalSeekingPolicy())


def tiny_cfg(**over: Any) -> EvaluateConfig:
    return from_mapping(EvaluateConfig, {**TINY, **over}, "evaluate")


def out_paths(tmp_path: Path, tracked: Path | None, mode: str = "sim", run: str = "soft-aug8-s0") -> EvaluationPaths:
    return EvaluationPaths(
        tracked,
        tmp_path / "reports" / "eval" / mode / f"{run}.json",
        tmp_path / "reports" / "rerun" / mode / f"{run}.rrd",
        tmp_path / "eval_logs" / mode / run,
    )


def decode(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """All messages of an MCAP file via mcap + mcap_ros2 directly (not our reader)."""
    out: dict[str, list[tuple[int, Any]]] = {}
    with open(path, "rb") as f:
        for _, channel, message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, msg))
    return out


# --------------------------------------------------------------------------- config and sequences


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"hold_s": 1.3}, "evaluate.hold_s"),
        ({"n_shapes": 6}, "evaluate.sequence_pattern"),
        ({"sequence_pattern": ["convex"] * 7 + ["wavy"]}, "evaluate.sequence_pattern[7]"),
        ({"n_random_sequences": 3}, "evaluate.n_random_sequences"),
        ({"straight_tol_m": -0.1}, "evaluate.straight_tol_m"),
        ({"bogus": 1}, "evaluate.bogus"),
    ],
)
def test_config_errors_name_the_key(over: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        from_mapping(EvaluateConfig, {**TINY, **over}, "evaluate")


def test_paper_sequence_takes_the_first_goals_per_class_in_pattern_order(tracked: Path) -> None:
    cfg = EvaluateConfig()
    pool = load_goal_pool(tracked, cfg.straight_tol_m)
    assert [g.episode for g in pool] == list(TEST_IDS)
    assert {c: sum(g.curvature == c for g in pool) for c in CLASSES} == {"straight": 2, "convex": 4, "concave": 4}
    paper = make_paper_sequence(pool, cfg)
    assert tuple(g.curvature for g in paper.goals) == cfg.sequence_pattern
    # first 2 straight (20, 23), first 3 convex (21, 24, 26), first 3 concave (22, 25, 27) by id
    assert [g.episode for g in paper.goals] == [21, 22, 20, 24, 25, 23, 26, 27]
    assert paper.name == "paper" and paper.index == 0


def test_random_sequences_are_balanced_seeded_and_grouped_in_order_sets(tracked: Path) -> None:
    cfg = EvaluateConfig(n_random_sequences=6, orders_per_set=3)
    pool = load_goal_pool(tracked, cfg.straight_tol_m)
    seqs = make_random_sequences(pool, cfg, 6)
    assert [s.index for s in seqs] == [1, 2, 3, 4, 5, 6] and seqs[0].name == "random_000"
    for s in seqs:
        assert sorted(g.curvature for g in s.goals) == sorted(cfg.sequence_pattern)
        assert len({g.episode for g in s.goals}) == 8  # no goal twice in a sequence
    for set_index in (0, 1):
        members = [s for s in seqs if s.set_index == set_index]
        assert [s.order_index for s in members] == [0, 1, 2]
        assert len({tuple(sorted(g.episode for g in s.goals)) for s in members}) == 1  # same set
        assert len({tuple(g.episode for g in s.goals) for s in members}) > 1  # different orders
    again = make_random_sequences(pool, cfg, 6)
    assert [[g.episode for g in s.goals] for s in again] == [[g.episode for g in s.goals] for s in seqs]
    other = make_random_sequences(pool, EvaluateConfig(n_random_sequences=6, orders_per_set=3, seed=1), 6)
    assert [[g.episode for g in s.goals] for s in other] != [[g.episode for g in s.goals] for s in seqs]
    # robot mode runs a prefix of the very same sequences
    robot = make_sequences(pool, EvaluateConfig(n_random_sequences=6, n_random_sequences_robot=3, orders_per_set=3), "robot")
    assert [[g.episode for g in s.goals] for s in robot[1:]] == [[g.episode for g in s.goals] for s in seqs[:3]]


def test_train_goals_only_on_request(tracked: Path) -> None:
    assert [g.episode for g in load_goal_pool(tracked, 0.01, "train")] == [0, 1]
    with pytest.raises(ConfigError, match="--goal-split"):
        load_goal_pool(tracked, 0.01, "validation")


def test_too_few_goals_of_a_class_is_an_error_naming_the_class(tmp_path: Path) -> None:
    folder = write_goal_folder(tmp_path / "t", bows=(0.0, 0.03, 0.04, 0.05, -0.03, -0.04, -0.05), ids=tuple(range(7)))
    pool = load_goal_pool(folder, 0.01)
    with pytest.raises(EvaluationError, match=r"too few straight.*straight: 1/2"):
        make_paper_sequence(pool, EvaluateConfig())


# --------------------------------------------------------------------------- sim mode end to end


def test_sim_evaluation_scores_its_logs_and_writes_metrics_and_rrd(tmp_path: Path, tracked: Path, model: Path) -> None:
    cfg = tiny_cfg()
    paths = out_paths(tmp_path, tracked)
    m = evaluate_policy(
        load_policy(model),
        "soft-aug8-s0",
        "soft",
        "sim",
        paths,
        SimConfig(),
        RigConfig(),
        LogConfig(),
        cfg,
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
    assert [s["episode"] for s in written["paper_sequence"]] == [21, 22, 20, 24, 25, 23, 26, 27]
    finals = written["final_shapes"]
    assert len(finals) == 8 and np.array(finals[0]["goal"]).shape == (18, 2) and np.array(finals[0]["reached"]).shape == (18, 2)
    rand = written["random"]
    assert rand["n_sequences"] == 2 and rand["n_sets"] == 1 and len(rand["sequence_rmse_mean"]) == 2
    for key in ("rmse_mean", "rmse_std", "rmse_min", "rmse_max", "order_sensitivity", "order_sensitivity_sequence"):
        assert math.isfinite(rand[key]) and rand[key] >= 0.0
    assert written["sim_time_s"] == pytest.approx(3 * 8 * 1.0)
    assert written["config"]["evaluate"]["hold_s"] == 1.0

    # The log decodes with the stock mcap readers, follows the topic contract and carries the goals.
    logs = sorted(paths.log_dir.glob("*.mcap"))
    assert [p.name for p in logs] == ["paper.mcap", "random_000.mcap", "random_001.mcap"]
    msgs = decode(paths.log_dir / "paper.mcap")
    topics = LogConfig().topics
    for topic in (topics.left_pose, topics.right_pose, topics.left_cmd, topics.right_cmd, topics.ground_truth, topics.tf_static):
        assert topic in msgs
    assert topics.color not in msgs  # sim mode renders no camera by default
    assert len(msgs[topics.left_pose]) == 8 * 20 + 1  # 20 Hz over 8 x 1 s, plus the start
    events = [(t, json.loads(m.data)) for t, m in msgs[topics.events]]
    goals = [(t, e) for t, e in events if e["type"] == "goal"]
    assert [e["source_episode"] for _, e in goals] == [21, 22, 20, 24, 25, 23, 26, 27]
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
    again = rescore_logs(None, EvaluationPaths(None, tmp_path / "rescored.json", None, paths.log_dir), LogConfig(), cfg)
    assert again["rmse_per_shape"] == written["rmse_per_shape"]
    assert again["random"] == written["random"]
    assert (again["policy"], again["material"], again["mode"]) == ("soft-aug8-s0", "soft", "sim")

    # The Rerun recording loads and has every stream of every sequence.
    rows = rrd_entities(paths.rrd)
    for seq in ("paper", "random_000", "random_001"):
        assert rows[f"/{seq}/goal"] == 8
        assert rows[f"/{seq}/current"] == 8 * 20 + 1
        assert rows[f"/{seq}/grippers"] == 8 * 20 + 1
        assert rows[f"/{seq}/rmse"] >= 8 * 20
        assert rows[f"/{seq}/rmse_window_end"] == 8
    assert "/summary" in rows


def test_robot_mode_tracks_camera_frames_and_scores_the_tracked_shape(tmp_path: Path, tracked: Path, model: Path) -> None:
    """Fig. 2 loop plumbing with an injected tracker (the simulator's state, offset 2 mm in x)."""
    cfg = tiny_cfg(n_random_sequences_robot=0)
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
            load_policy(model), "soft-aug8-s0", "soft", "robot", paths, sim_cfg, rig_cfg, LogConfig(), cfg,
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
def test_robot_mode_with_the_project_tracker(tmp_path: Path, tracked: Path, model: Path) -> None:
    from pipeline.evaluate import load_online_tracker

    sim_cfg = SimConfig()
    tracker = load_online_tracker(REPO / "params.yaml", "soft", sim_cfg.camera)
    paths = out_paths(tmp_path, tracked, "robot")
    m = evaluate_policy(
        load_policy(model), "soft-aug8-s0", "soft", "robot", paths, sim_cfg, RigConfig(), LogConfig(),
        tiny_cfg(n_random_sequences_robot=0), tracker=tracker,
    )  # fmt: skip
    assert m["shape_source"] == "tracked"
    assert max(m["ground_truth"]["tracking_rmse_at_window_end_m"]) < 0.01  # tracking error at the scored instants
    assert np.isfinite(m["rmse_per_shape"]).all()


# --------------------------------------------------------------------------- stage CLI + MLflow


def test_stage_evaluate_sim_writes_outputs_and_logs_to_mlflow(
    tmp_path: Path, tracked: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pipeline import experiment
    from stages import evaluate_sim

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    with experiment.stage_run("train", "aug_sweep", "soft-aug8-s0", {"material": "soft"}) as train_run:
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
    model = save_policy(
        tmp_path / "models" / "soft-aug8-s0", GoalSeekingPolicy(), {"run": spec, "mlflow_run_id": train_run.run_id}
    )
    params = write_params(tmp_path, {"evaluate": {**TINY, "n_random_sequences": 0}})
    paths = out_paths(tmp_path, tracked)
    argv = ["--params", str(params), "--run", "soft-aug8-s0", "--model", str(model), "--tracked", str(tracked)]
    argv += ["--out", str(paths.out_json), "--rrd", str(paths.rrd), "--log-dir", str(paths.log_dir)]
    assert run_stage(evaluate_sim.main, argv) == 0
    m = json.loads(paths.out_json.read_text())
    assert m["run"] == "soft-aug8-s0" and m["train"]["alpha"] == 2.5 and m["train"]["study"] == "aug_sweep"
    assert paths.rrd.stat().st_size > 0

    client = experiment.make_client()
    exp = client.get_experiment_by_name("aug_sweep")
    runs = {r.info.run_name: r for r in client.search_runs([exp.experiment_id])}
    own = runs["evaluate_sim-soft-aug8-s0"]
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


def test_policy_file_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(PolicyError, match=r"missing[/\\]policy.pt: policy file not found"):
        load_policy(tmp_path / "missing")
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "policy.pt").write_bytes(b"not a torchscript archive")
    with pytest.raises(PolicyError, match=r"garbage[/\\]policy.pt: not a loadable TorchScript policy"):
        load_policy(garbage)
    with pytest.raises(PolicyError, match=r"wrong_in[/\\]policy.pt: policy does not accept a \(batch, 78\) observation"):
        load_policy(save_policy(tmp_path / "wrong_in", WrongInput()))
    with pytest.raises(PolicyError, match=r"wrong_out[/\\]policy.pt: .* to \(2, 5\), expected \(2, 6\)"):
        load_policy(save_policy(tmp_path / "wrong_out", WrongOutput()))


def test_stage_with_a_missing_policy_fails_cleanly(tmp_path: Path, tracked: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stages import evaluate_sim

    params = write_params(tmp_path, {"evaluate": TINY})
    model = tmp_path / "models" / "gone"
    model.mkdir(parents=True)
    atomic_write_json(model / "config.json", {"run": {"material": "soft", "study": "s"}})
    out = tmp_path / "out.json"
    argv = ["--params", str(params), "--run", "gone", "--model", str(model), "--tracked", str(tracked), "--out", str(out)]
    assert run_stage(evaluate_sim.main, argv + ["--log-dir", str(tmp_path / "logs")]) == 2
    assert f"{model / 'policy.pt'}: policy file not found" in capsys.readouterr().err
    assert not out.exists()


def test_malformed_goals_name_the_episode(tmp_path: Path) -> None:
    nan_folder = write_goal_folder(tmp_path / "nan")
    bad = arc(0.03)
    bad[4, 0] = np.nan
    write_table(episode_path(nan_folder, 23), episode_table(23, bad), TRACKED_EPISODE_SCHEMA)
    with pytest.raises(EvaluationError, match=r"episode_000023.parquet \(goal of test episode 23\): shape has non-finite"):
        load_goal_pool(nan_folder, 0.01)

    short = write_goal_folder(tmp_path / "short")
    table = episode_table(24, arc(0.03), goal_width=34)
    import pyarrow.parquet as pq

    pq.write_table(table, episode_path(short, 24))
    with pytest.raises(EvaluationError, match=r"goal of test episode 24: .*episode_000024.parquet: column 'goal' has type"):
        load_goal_pool(short, 0.01)

    # A goal event of the wrong size in an evaluation log names the log and the goal.
    log = tmp_path / "paper.mcap"
    with LogWriter(log, LogConfig()) as w:
        w.write_event(0, {"type": "start", "episode": 0, "sequence": "paper"})
        w.write_event(0, {"type": "goal", "episode": 0, "index": 0, "source_episode": 7, "shape": [0.5] * 35})
        w.write_event(10, {"type": "end", "episode": 0})
        w.commit()
    with pytest.raises(EvaluationError, match=r"paper.mcap: goal 0 \(test episode 7\): shape has 35 values, expected 36"):
        read_sequence_log(log, LogConfig())


def test_unstable_sim_stops_with_the_step_and_writes_no_metrics(
    tmp_path: Path, tracked: Path, model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    brittle = MaterialPreset(bend_pa=1e12, twist_pa=1e12, damping=0.0, rgba=(1.0, 0.0, 0.0, 1.0))
    sim_cfg = SimConfig(timestep_s=0.01, materials={"soft": brittle})
    paths = out_paths(tmp_path, tracked)
    with pytest.raises(
        EvaluationError, match=r"paper sequence, policy step 0 \(goal 0, test episode 21, t=0.00 s\): simulation became unstable"
    ):
        evaluate_policy(
            load_policy(model),
            "p",
            "soft",
            "sim",
            paths,
            sim_cfg,
            RigConfig(),
            LogConfig(),
            tiny_cfg(),
            write_rrd=write_evaluation_rrd,
        )
    assert not paths.out_json.exists() and not paths.rrd.exists()
    assert not (paths.log_dir / "paper.mcap").exists()  # only the .partial is left
    assert (paths.log_dir / "paper.mcap.partial").exists()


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
        PolicyError, match=r"policy step 2 \(goal 1, test episode 22, t=1.00 s\): policy returned a non-finite action"
    ):
        evaluate_policy(NanAfterTwo(), "p", "soft", "sim", paths, SimConfig(), RigConfig(), LogConfig(), tiny_cfg())
    assert not paths.out_json.exists()
