"""Ingest: real MCAP files (good and broken) -> Parquet episodes + quality report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer

from pipeline.episodes import RAW_EPISODE_SCHEMA, column_array, list_episodes, read_table
from pipeline.ingest import IngestConfig, ingest_logs
from pipeline.logs import LogConfig
from pipeline.stage import DataError
from tests.logfixtures import write_log

REPO = Path(__file__).resolve().parents[1]
LOGS = LogConfig()
CFG = IngestConfig(n_test_episodes=1, min_episode_frames=5)


def ingest(src: Path, out: Path, cfg: IngestConfig = CFG) -> dict:
    return ingest_logs(src, out, LOGS, cfg, "soft")


def quality(out: Path) -> dict:
    return json.loads((out / "quality.json").read_text())


def test_ingest_aligns_20hz_to_10hz(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    write_log(src / "a.mcap", [0, 1, 2])
    result = ingest(src, tmp_path / "out")
    files = list_episodes(tmp_path / "out" / "episodes")
    assert [f.name for f in files] == ["episode_000000.parquet", "episode_000001.parquet", "episode_000002.parquet"]
    table = read_table(files[1], RAW_EPISODE_SCHEMA)
    # 40 samples at 20 Hz span 1.95 s -> 20 frames on the 10 Hz grid.
    assert table.num_rows == 20
    assert np.allclose(np.diff(table.column("timestamp").to_numpy()), 0.1)
    left = column_array(table, "pose_left")
    # Every other 20 Hz sample is picked exactly (x ramps 0.4 -> 0.45 over 40 samples).
    assert np.allclose(left[:, 0], 0.4 + 0.05 * np.arange(0, 40, 2) / 40)
    assert not table.column("state_interpolated").to_numpy().any()
    assert table.column("color_jpeg").null_count == 0
    gt = column_array(table, "gt_shape")
    assert gt.shape == (20, 36) and np.allclose(gt[:, 0], 0.5)
    info = result["info"]
    assert info["fps"] == 10.0 and info["source_rate_hz"] == pytest.approx(20.0)
    assert info["split"] == {"train": [0, 1], "test": [2]}
    assert info["camera"]["K"][0][0] == pytest.approx(300.02, abs=0.01)
    assert set(info["features"]) == set(RAW_EPISODE_SCHEMA.names)
    assert len(next(iter(info["sources"].values()))) == 64
    q = quality(tmp_path / "out")
    assert q["episodes_kept"] == [0, 1, 2] and q["episodes_skipped"] == []


def test_truncated_file_keeps_complete_episodes(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    path = write_log(src / "a.mcap", [0, 1, 2, 3], chunk_size=32 * 1024)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    last = chunks[-1]
    data = path.read_bytes()
    # Cut in the middle of the last chunk: footer, summary and part of the data are gone.
    path.write_bytes(data[: last.chunk_start_offset + last.chunk_length // 2])
    ingest(src, tmp_path / "out")
    q = quality(tmp_path / "out")
    assert q["episodes_kept"] == [0, 1, 2]
    assert len(q["episodes_skipped"]) == 1 and q["episodes_skipped"][0]["episode"] == 3
    assert "truncated" in q["episodes_skipped"][0]["reason"]


def test_corrupted_chunk_skips_overlapping_episodes(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    path = write_log(src / "a.mcap", [0, 1, 2, 3], chunk_size=64 * 1024)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    bad = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    mid = bad.chunk_start_offset + bad.chunk_length // 2
    data[mid : mid + 16] = bytes(16)
    path.write_bytes(bytes(data))
    ingest(src, tmp_path / "out")
    q = quality(tmp_path / "out")
    skipped = {s["episode"]: s["reason"] for s in q["episodes_skipped"]}
    assert skipped and all("corrupted chunk" in r for r in skipped.values())
    assert set(q["episodes_kept"]) | set(skipped) == {0, 1, 2, 3}
    assert len(q["episodes_kept"]) >= 2
    # The kept episodes are complete and intact.
    for f in list_episodes(tmp_path / "out" / "episodes"):
        assert read_table(f, RAW_EPISODE_SCHEMA).num_rows == 20


def test_not_mcap_alone_is_an_error_and_beside_good_files_a_counted_skip(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    src.mkdir()
    (src / "notes.mcap").write_text("this is not an MCAP file\n")
    with pytest.raises(DataError, match="not an MCAP file"):
        ingest(src, tmp_path / "out")
    write_log(src / "b.mcap", [0, 1])
    ingest(src, tmp_path / "out2")
    q = quality(tmp_path / "out2")
    assert q["episodes_kept"] == [0, 1]
    assert q["files_failed"][0]["file"].endswith("notes.mcap")


def test_missing_required_topic_names_it(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    write_log(src / "a.mcap", [0], skip_topics=(LOGS.topics.left_pose,))
    with pytest.raises(DataError, match="missing required topic /yumi/left/pose"):
        ingest(src, tmp_path / "out")


def test_unknown_schema_on_contract_topic_is_an_error(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    src.mkdir()
    with open(src / "a.mcap", "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("acme_msgs/msg/GripperPose", "float64 x\nfloat64 y\n")
        w.write_message("/yumi/left/pose", schema, {"x": 1.0, "y": 2.0}, log_time=1)
        w.finish()
    with pytest.raises(DataError, match="topic /yumi/left/pose has schema 'acme_msgs/msg/GripperPose'"):
        ingest(src, tmp_path / "out")
    assert not list((tmp_path / "out" / "episodes").glob("*.tmp"))


def test_nonfinite_and_disordered_samples_are_dropped_and_counted(tmp_path: Path) -> None:
    def tamper(ep: int, k: int, sample: dict) -> dict:
        if k in (5, 6):
            sample["left"] = np.array([np.inf, 0.2, np.nan])
        if k == 12:
            sample["t_ns"] -= 50_000_000  # duplicates the previous stamp
        if k == 20:
            sample["t_ns"] -= 125_000_000  # out of order
        return sample

    src = tmp_path / "raw"
    write_log(src / "a.mcap", [0, 1], tamper=tamper)
    ingest(src, tmp_path / "out")
    q = quality(tmp_path / "out")
    assert q["episodes_kept"] == [0, 1]
    assert q["samples_dropped"]["nonfinite"] == 4
    assert q["samples_dropped"]["duplicate_stamp"] >= 2
    assert q["samples_dropped"]["out_of_order"] >= 2
    assert q["frames_interpolated"] >= 2
    table = read_table(tmp_path / "out" / "episodes" / "episode_000000.parquet", RAW_EPISODE_SCHEMA)
    left = column_array(table, "pose_left")
    assert np.isfinite(left).all()
    assert table.column("state_interpolated").to_numpy()[3]  # frame 3 = sample 6 was NaN


def test_state_gap_and_short_episode_are_skipped_with_reasons(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    write_log(src / "a.mcap", [0, 1, 2], gap_episode=1)
    write_log(src / "b.mcap", [3], frames_per_episode=6)
    ingest(src, tmp_path / "out")
    q = quality(tmp_path / "out")
    reasons = {s["episode"]: s["reason"] for s in q["episodes_skipped"]}
    assert "robot-state gap of 0.85 s" in reasons[1]
    assert "too few frames" in reasons[3]
    assert q["episodes_kept"] == [0, 2]


def test_rosbags_written_bag_ingests_to_the_same_episodes(tmp_path: Path) -> None:
    """An independent writer (rosbags' rosbag2 MCAP writer) gives identical episodes."""
    ours = tmp_path / "ours"
    write_log(ours / "a.mcap", [0, 1])
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    write_log(theirs / "unused.mcap", [0, 1], rosbags_dir=theirs / "bag")
    assert (theirs / "bag" / "metadata.yaml").exists()
    ingest(ours, tmp_path / "o1")
    ingest(theirs, tmp_path / "o2")
    a = list_episodes(tmp_path / "o1" / "episodes")
    b = list_episodes(tmp_path / "o2" / "episodes")
    assert [p.name for p in a] == [p.name for p in b] == ["episode_000000.parquet", "episode_000001.parquet"]
    for pa_, pb_ in zip(a, b, strict=False):
        assert pq.read_table(pa_).equals(pq.read_table(pb_))


def test_stage_cli_reports_one_line_error_and_leaves_no_partial_output(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    src.mkdir()
    (src / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 10)
    env = {"MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/mlflow.db", "PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO)}
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "stages.ingest",
            "--params",
            str(REPO / "params.yaml"),
            "--material",
            "soft",
            "--source",
            str(src),
            "--out",
            str(out),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    err = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "no usable episode" in err[0] and str(src) in err[0]
    assert not list(out.rglob("*.parquet")) and not list(out.rglob("*.tmp"))


def test_fast_cdr_decoders_match_the_generic_decoder(tmp_path: Path) -> None:
    from mcap_ros2.decoder import DecoderFactory

    from pipeline.logs import FAST_DECODERS

    path = write_log(tmp_path / "a.mcap", [0], frames_per_episode=4)
    factory = DecoderFactory()
    seen = set()
    with open(path, "rb") as f:
        for schema, _channel, message in make_reader(f).iter_messages():
            fast = FAST_DECODERS.get(schema.name)
            if fast is None:
                continue
            seen.add(schema.name)
            ref = factory.decoder_for("cdr", schema)(message.data)
            got = fast(message.data)
            assert (got.header.stamp.sec, got.header.stamp.nanosec) == (ref.header.stamp.sec, ref.header.stamp.nanosec)
            if schema.name.endswith("PoseStamped"):
                for a in ("x", "y", "z"):
                    assert getattr(got.pose.position, a) == getattr(ref.pose.position, a)
                for a in ("x", "y", "z", "w"):
                    assert getattr(got.pose.orientation, a) == getattr(ref.pose.orientation, a)
            else:
                want = np.array([[p.position.x, p.position.y, p.position.z] for p in ref.poses])
                assert np.array_equal(got.positions, want)
    assert seen == set(FAST_DECODERS)
