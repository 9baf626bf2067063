"""track@<material> on real collected and ingested episodes (two sessions), and on broken ones."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import mlflow
import numpy as np
import pyarrow as pa
import pytest

from pipeline.collect.collection import CollectConfig, collect
from pipeline.core.errors import DataError
from pipeline.dataset.episodes import (
    RAW_EPISODE_SCHEMA,
    TRACKED_EPISODE_SCHEMA,
    column_array,
    list_episodes,
    read_table,
    write_table,
)
from pipeline.edges.cli import run_stage
from pipeline.ingest.config import IngestConfig
from pipeline.ingest.ingestion import ingest_logs
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig
from pipeline.tracking import OnlineTracker, TrackConfig, TrackerConfig, track_dataset
from pipeline.tracking.episodes import plan_blocks
from stages import track as track_stage

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ingested(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("track")
    cfg = CollectConfig(n_episodes=4, sessions=2, workers=2, progress=False)  # sessions 0: episodes 0-1, 1: 2-3
    collect(SimConfig(), RigConfig(), LogConfig(), cfg, "soft", root / "raw")
    ingest_logs(root / "raw", root / "processed", LogConfig(), IngestConfig(n_test_episodes=1, n_val_episodes=0), "soft")
    return root / "processed"


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.slow
def test_camera_tracking_matches_ground_truth(ingested: Path, tmp_path: Path, workers: int) -> None:
    out = tmp_path / "tracked"
    result = track_dataset(ingested / "episodes", out, TrackConfig(workers=workers), TrackerConfig(), "soft")
    m = result["metrics"]
    assert m["mean_mm"] < 3.0 and m["p95_mm"] < 10.0, m
    assert "fps" not in m and result["timings"]["fps"] > 0  # speed goes to MLflow, not into the tracked file
    assert m["n_frames"] == sum(read_table(p, TRACKED_EPISODE_SCHEMA).num_rows for p in list_episodes(out))
    assert result["kept"] == [0, 1, 2, 3]
    table = read_table(out / "episode_000002.parquet", TRACKED_EPISODE_SCHEMA)
    shape, goal = column_array(table, "shape"), column_array(table, "goal")
    assert np.allclose(goal, shape[-1])  # the goal is the episode's final tracked shape
    info = json.loads((out / "meta/info.json").read_text())
    assert info["split"] == {"train": [0, 1, 2], "test": [3]}
    quality = json.loads((out / "quality.json").read_text())
    assert sum(quality["frame_quality"].values()) == m["n_frames"]


SESSIONS = [{"session": 0, "episodes": [0, 1]}, {"session": 1, "episodes": [2, 3]}]


@pytest.mark.slow
def test_every_session_starts_from_the_straight_init(ingested: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    info = json.loads((ingested / "meta/info.json").read_text())
    assert info["sessions"] == SESSIONS and [e["session"] for e in info["episodes"]] == [0, 0, 1, 1]
    calls: list[str] = []
    reset, reinit = OnlineTracker.reset, OnlineTracker.request_reinit

    def spy_reset(self: OnlineTracker, left: np.ndarray, right: np.ndarray) -> None:
        calls.append("straight")
        reset(self, left, right)

    def spy_reinit(self: OnlineTracker) -> None:
        calls.append("reinit")
        reinit(self)

    monkeypatch.setattr(OnlineTracker, "reset", spy_reset)
    monkeypatch.setattr(OnlineTracker, "request_reinit", spy_reinit)
    out = tmp_path / "tracked"
    result = track_dataset(ingested / "episodes", out, TrackConfig(workers=1), TrackerConfig(), "soft")
    assert calls == ["straight", "straight"]  # one process, two sessions: each starts straight, none re-initialises
    assert result["metrics"]["frame_quality"]["reinit"] == 0 and result["metrics"]["mean_mm"] < 3.0
    tracked = json.loads((out / "meta/info.json").read_text())
    assert tracked["sessions"] == SESSIONS and [e["session"] for e in tracked["episodes"]] == [0, 0, 1, 1]


def test_blocks_never_span_a_session_start() -> None:
    # (positions, starts_session): a session's first block starts straight, a sub-block re-initialises.
    assert plan_blocks([0, 0, 0, 0], 1) == [([0, 1, 2, 3], True)]
    assert plan_blocks([0, 0, 0, 0], 2) == [([0, 1], True), ([2, 3], False)]
    assert plan_blocks([0, 0, 1, 1], 1) == [([0, 1], True), ([2, 3], True)]
    assert plan_blocks([0, 0, 1, 1], 2) == [([0, 1], True), ([2, 3], True)]
    assert plan_blocks([0, 0, 0, 0, 1, 1], 3) == [([0, 1], True), ([2, 3], False), ([4, 5], True)]
    assert plan_blocks([0, 1, 1, 1, 1, 1], 4) == [([0], True), ([1, 2], True), ([3, 4], False), ([5], False)]
    assert plan_blocks([0, 1], 8) == [([0], True), ([1], True)]
    assert plan_blocks([0, 0, 1, 1, 0, 0], 2) == [([0, 1], True), ([2, 3], True), ([4, 5], True)]  # runs, not ids


@pytest.mark.slow
def test_ground_truth_source_copies_the_sim_shape(ingested: Path, tmp_path: Path) -> None:
    out = tmp_path / "gt"
    track_dataset(ingested / "episodes", out, TrackConfig(source="ground_truth"), TrackerConfig(), "soft")
    raw = read_table(ingested / "episodes/episode_000001.parquet", RAW_EPISODE_SCHEMA)
    tracked = read_table(out / "episode_000001.parquet", TRACKED_EPISODE_SCHEMA)
    assert np.array_equal(column_array(tracked, "shape"), column_array(raw, "gt_shape"))


def _blank_out(episodes: Path, episode: int) -> None:
    """Replace an episode's colour frames by an empty table (the DLO out of view)."""
    path = episodes / f"episode_{episode:06d}.parquet"
    table = read_table(path, RAW_EPISODE_SCHEMA)
    first = cv2.imdecode(np.frombuffer(table.column("color_jpeg")[0].as_py(), np.uint8), cv2.IMREAD_COLOR)
    blank = np.empty_like(first)
    blank[:] = np.median(first.reshape(-1, 3), axis=0).astype(np.uint8)
    jpeg = cv2.imencode(".jpg", blank)[1].tobytes()
    col = pa.array([jpeg] * table.num_rows, type=pa.binary())
    write_table(path, table.set_column(table.schema.get_field_index("color_jpeg"), "color_jpeg", col), RAW_EPISODE_SCHEMA)


@pytest.mark.slow
def test_dlo_not_found_is_a_counted_skip_and_all_missing_is_an_error(ingested: Path, tmp_path: Path) -> None:
    shutil.copytree(ingested, tmp_path / "p")
    _blank_out(tmp_path / "p/episodes", 1)
    result = track_dataset(tmp_path / "p/episodes", tmp_path / "t", TrackConfig(workers=1), TrackerConfig(), "soft")
    skipped = {s["episode"]: s["reason"] for s in result["skipped"]}
    assert list(skipped) == [1] and "DLO not found in 100% of frames" in skipped[1]
    assert result["kept"] == [0, 2, 3]
    assert (
        result["metrics"]["frame_quality"]["lost"]
        >= read_table(tmp_path / "p/episodes/episode_000001.parquet", RAW_EPISODE_SCHEMA).num_rows
    )
    assert not (tmp_path / "t/episode_000001.parquet").exists()
    q = json.loads((tmp_path / "t/quality.json").read_text())
    assert q["episodes_skipped"][0]["episode"] == 1
    # The tracker recovers on the next episode (re-initialised from the cloud).
    assert result["metrics"]["mean_mm"] < 5.0

    for ep in (0, 2, 3):
        _blank_out(tmp_path / "p/episodes", ep)
    with pytest.raises(DataError, match="no episode could be tracked.*DLO not found"):
        track_dataset(tmp_path / "p/episodes", tmp_path / "t2", TrackConfig(workers=1), TrackerConfig(), "soft")
    # A failed re-track into the first output leaves it as it was: same files, same bytes, no staging left.
    before = {f.relative_to(tmp_path / "t"): f.read_bytes() for f in (tmp_path / "t").rglob("*") if f.is_file()}
    with pytest.raises(DataError, match="no episode could be tracked"):
        track_dataset(tmp_path / "p/episodes", tmp_path / "t", TrackConfig(workers=1), TrackerConfig(), "soft")
    after = {f.relative_to(tmp_path / "t"): f.read_bytes() for f in (tmp_path / "t").rglob("*") if f.is_file()}
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p", "t"]


@pytest.mark.slow
def test_track_stage_writes_tracked_episodes_metrics_and_mlflow_run(
    ingested: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, write_params: Callable[..., Path]
) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    params = write_params(tmp_path, {"track.source": "ground_truth"})
    out, metrics_file = tmp_path / "tracked", tmp_path / "metrics" / "track.json"
    argv = ["--params", str(params), "--material", "soft", "--episodes", str(ingested / "episodes")]
    assert run_stage(track_stage.main, [*argv, "--out", str(out), "--metrics", str(metrics_file)]) == 0
    metrics = json.loads(metrics_file.read_text())
    n_frames = sum(read_table(p, RAW_EPISODE_SCHEMA).num_rows for p in list_episodes(ingested / "episodes"))
    assert metrics == {
        "material": "soft",
        "n_frames": n_frames,
        "frame_quality": {"ok": n_frames, "filled": 0, "reinit": 0, "lost": 0},
        "source": "ground_truth",
    }
    assert [p.name for p in list_episodes(out)] == [f"episode_{k:06d}.parquet" for k in range(4)]
    assert json.loads((out / "meta/info.json").read_text())["tracking"] == {"source": "ground_truth", "material": "soft"}
    client = mlflow.MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("data").experiment_id])
    assert run.info.run_name == "track-soft" and run.data.params["track.source"] == "ground_truth"
    assert run.data.metrics["track/n_frames"] == n_frames and run.data.metrics["track/frames_ok"] == n_frames


@pytest.mark.slow
def test_track_cli_errors_name_the_problem(tmp_path: Path, ingested: Path) -> None:
    env = {"MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/mlflow.db", "PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO)}
    base = [sys.executable, "-m", "stages.track", "--params", str(REPO / "params.yaml")]
    base += ["--out", str(tmp_path / "o"), "--metrics", str(tmp_path / "m.json")]

    def track(material: str, episodes: Path) -> subprocess.CompletedProcess[str]:
        cmd = [*base, "--material", material, "--episodes", str(episodes)]
        return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)

    missing = track("soft", tmp_path / "nope")
    assert missing.returncode == 2 and "no episode_*.parquet files" in missing.stderr
    bad_material = track("rubber", ingested / "episodes")
    assert bad_material.returncode == 2 and "unknown material 'rubber'" in bad_material.stderr
    assert not (tmp_path / "o").exists()
