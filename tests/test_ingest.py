"""Ingest: real MCAP files (good and broken) -> Parquet episodes + quality report."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer

from pipeline.core.config import ConfigError, from_mapping
from pipeline.core.digests import file_digest
from pipeline.core.errors import DataError
from pipeline.core.files import WriteError
from pipeline.dataset.episodes import RAW_EPISODE_SCHEMA, column_array, list_episodes, read_table
from pipeline.edges.cli import describe_os_error
from pipeline.ingest.config import IngestConfig
from pipeline.ingest.ingestion import MAX_INDEX_GAP, MAX_QUOTED, ingest_logs
from pipeline.ingest.output import STAGING_PREFIX
from pipeline.ingest.quality import summary_lines
from pipeline.rawlog.contract import LogConfig
from tests.logfixtures import write_log, write_wrong_schema_log

REPO = Path(__file__).resolve().parents[1]
LOGS = LogConfig()
CFG = IngestConfig(n_test_episodes=1, n_val_episodes=0, min_episode_frames=5, min_train_episodes=1)
DAY_NS = 86_400 * 10**9


def ingest(src: Path, out: Path, cfg: IngestConfig = CFG) -> dict:
    return ingest_logs(src, out, LOGS, cfg, "soft")


def quality(out: Path) -> dict:
    return json.loads((out / "quality.json").read_text())


def digests(folder: Path) -> dict[str, str]:
    """Every file under ``folder``, hidden ones included -> its sha256."""
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    return {p.relative_to(folder).as_posix(): file_digest(p) for p in files}


def assert_consistent(out: Path) -> None:
    """episodes/, meta/info.json and quality.json describe the same episodes."""
    info = json.loads((out / "meta" / "info.json").read_text())
    files = [int(p.stem.split("_")[1]) for p in list_episodes(out / "episodes")]
    assert [e["episode_index"] for e in info["episodes"]] == files
    assert sorted(quality(out)["episodes_kept"]) == files
    assert sorted(info["split"]["train"] + info["split"]["test"]) == files


def plant_neighbours(out: Path) -> None:
    """What shares ingest's folder: the track stage's outputs and DVC's .gitignore."""
    (out / "tracked").mkdir()
    (out / "tracked" / "episode_000000.parquet").write_bytes(b"tracked by the track stage")
    (out / "tracking_metrics.json").write_text("{}\n")
    (out / ".gitignore").write_text("/episodes\n/meta\n/quality.json\n")


@pytest.fixture(scope="module")
def mlflow_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """One MLflow store for every stage run of this module (created once)."""
    root = tmp_path_factory.mktemp("mlflow")
    return {"MLFLOW_TRACKING_URI": f"sqlite:///{root}/mlflow.db", "PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO)}


def write_params(path: Path, **ingest_keys: object) -> Path:
    ingest_section = {"n_test_episodes": 1, "n_val_episodes": 0, "min_episode_frames": 5, "min_train_episodes": 1, **ingest_keys}
    path.write_text(yaml.safe_dump({"materials": ["soft", "elastic"], "logs": {}, "ingest": ingest_section}))
    return path


def cli(src: Path, out: Path, params: Path, material: str = "soft") -> list[str]:
    args = ["-m", "stages.ingest", "--params", str(params), "--material", material]
    return [sys.executable, *args, "--source", str(src), "--out", str(out)]


def run_cli(
    env: dict[str, str], src: Path, out: Path, params: Path, material: str = "soft", prefix: Sequence[str] = ()
) -> subprocess.CompletedProcess[str]:
    command = [*prefix, *cli(src, out, params, material)]
    return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


def one_error_line(proc: subprocess.CompletedProcess[str]) -> str:
    assert "Traceback" not in proc.stderr, proc.stderr
    err = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1, proc.stderr
    return err[0]


@contextmanager
def read_only(folder: Path) -> Iterator[tuple[list[str], str]]:
    """Make ``folder`` read-only for a command; yields ``(command prefix, mechanism)``.

    As root, permissions do not stop writes: the command runs in a private
    mount namespace with ``folder`` bind-mounted read-only over itself (the
    mount dies with the command). Failing that, ``chattr +i``; as another user,
    plain permissions.
    """
    if os.geteuid() != 0:
        folder.chmod(0o555)
        try:
            yield [], "permissions"
        finally:
            folder.chmod(0o755)
        return
    wrap = ["unshare", "--mount", "sh", "-c", 'mount -o bind,ro "$0" "$0" && exec "$@"', str(folder)]
    probe = subprocess.run([*wrap, "touch", str(folder / ".probe")], capture_output=True, text=True)
    (folder / ".probe").unlink(missing_ok=True)
    if probe.returncode != 0 and "Read-only file system" in probe.stderr:
        yield wrap, "read-only bind mount"
        return
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0:
        try:
            yield [], "chattr +i"
        finally:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
        return
    pytest.skip("no read-only mount, immutable flag or unprivileged user available")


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


def test_unknown_schema_on_contract_topic_alone_is_an_error(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    src.mkdir()
    with open(src / "a.mcap", "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("acme_msgs/msg/GripperPose", "float64 x\nfloat64 y\n")
        w.write_message("/yumi/left/pose", schema, {"x": 1.0, "y": 2.0}, log_time=1)
        w.finish()
    with pytest.raises(DataError, match="no usable episode.*topic /yumi/left/pose has schema 'acme_msgs/msg/GripperPose'"):
        ingest(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()  # a failed first run leaves no output folder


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


@pytest.mark.slow
def test_stage_cli_reports_one_line_error_and_leaves_no_partial_output(tmp_path: Path, mlflow_env: dict) -> None:
    src = tmp_path / "raw"
    src.mkdir()
    (src / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 10)
    out = tmp_path / "out"
    proc = run_cli(mlflow_env, src, out, params=REPO / "params.yaml")
    assert proc.returncode == 2
    err = one_error_line(proc)
    assert "no usable episode" in err and str(src) in err
    assert not out.exists()


def test_fast_cdr_decoders_match_the_generic_decoder(tmp_path: Path) -> None:
    from mcap_ros2.decoder import DecoderFactory

    from pipeline.rawlog.contract import FAST_DECODERS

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


# -- item 4: staging; a failed or killed run leaves the old output intact ---------------------------


def test_failed_reingest_leaves_the_old_output_intact_and_consistent(tmp_path: Path) -> None:
    out = tmp_path / "out"
    write_log(tmp_path / "good" / "a.mcap", [0, 1, 2])
    ingest(tmp_path / "good", out)
    plant_neighbours(out)
    before = digests(out)
    # Every episode of the new source is too short: no usable episode.
    write_log(tmp_path / "bad" / "a.mcap", [0, 1], frames_per_episode=6)
    with pytest.raises(DataError, match="no usable episode"):
        ingest(tmp_path / "bad", out)
    assert digests(out) == before
    assert_consistent(out)


@pytest.mark.slow
def test_sigkilled_reingest_of_another_material_leaves_the_old_output_and_a_rerun_replaces_it_whole(
    tmp_path: Path, mlflow_env: dict[str, str]
) -> None:
    out = tmp_path / "out"
    write_log(tmp_path / "soft" / "a.mcap", [0, 1, 2, 3])
    ingest(tmp_path / "soft", out)
    plant_neighbours(out)
    # A temporary that an earlier version's killed run left among the episodes.
    (out / "episodes" / ".episode_000001.parquet.k1lled.tmp.parquet").write_bytes(b"half-written")
    before = digests(out)
    elastic = tmp_path / "elastic"
    write_log(elastic / "a.mcap", list(range(40)), frames_per_episode=24)
    params = write_params(tmp_path / "params.yaml")

    log = tmp_path / "killed_run.log"
    with open(log, "w") as log_file:
        proc = subprocess.Popen(cli(elastic, out, params, "elastic"), cwd=REPO, env=mlflow_env, stdout=log_file, stderr=log_file)
    deadline = time.monotonic() + 240
    while len(list(out.glob(f"{STAGING_PREFIX}*/pending/[0-9]*.parquet"))) < 3:
        assert proc.poll() is None, f"ingest ended before it could be killed: {log.read_text()}"
        assert time.monotonic() < deadline
        time.sleep(0.002)
    proc.kill()
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    after = digests(out)
    staged = {k for k in after if k.startswith(STAGING_PREFIX)}
    assert staged  # the killed run's half-built, hidden staging folder
    assert {k: v for k, v in after.items() if k not in staged} == before  # no elastic episode under the soft info.json

    done = run_cli(mlflow_env, elastic, out, params, "elastic")
    assert done.returncode == 0, done.stderr
    now = digests(out)
    neighbours = {"tracked/episode_000000.parquet", "tracking_metrics.json", ".gitignore"}
    episodes = {f"episodes/episode_{i:06d}.parquet" for i in range(40)}
    assert set(now) == episodes | {"meta/info.json", "quality.json"} | neighbours
    assert all(now[k] == before[k] for k in neighbours)
    assert not [p for p in out.iterdir() if p.name.startswith(".ingest")]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["material"] == "elastic" and info["total_episodes"] == 40
    assert_consistent(out)


def test_a_failure_part_way_through_the_swap_puts_the_old_outputs_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    write_log(tmp_path / "old" / "a.mcap", [0, 1, 2])
    ingest(tmp_path / "old", out)
    before = digests(out)
    write_log(tmp_path / "new" / "a.mcap", [0, 1, 2, 3, 4])
    real_replace = os.replace

    def replace(src: str | Path, dst: str | Path) -> None:
        # The new episodes going in (the new quality.json is in already, the old outputs are out).
        if Path(dst) == out / "episodes" and Path(src).parent.name.startswith(STAGING_PREFIX):
            raise OSError(errno.EIO, "Input/output error", str(dst))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(WriteError) as exc:  # a write error, never reported as bad input
        ingest(tmp_path / "new", out)
    monkeypatch.undo()
    assert describe_os_error(exc.value) == f"{out / 'episodes'}: cannot write (Input/output error)"
    assert digests(out) == before
    assert_consistent(out)


def test_a_killed_runs_staging_folder_is_removed_but_a_live_runs_is_not(tmp_path: Path) -> None:
    out = tmp_path / "out"
    dead, live = out / f"{STAGING_PREFIX}dead", out / f"{STAGING_PREFIX}live"
    for folder in (dead, live):
        (folder / "pending").mkdir(parents=True)
        (folder / "pending" / "000000.parquet").write_bytes(b"half")
    write_log(tmp_path / "raw" / "a.mcap", [0, 1])
    fd = os.open(live, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        ingest(tmp_path / "raw", out)
        assert not dead.exists() and live.exists()
    finally:
        os.close(fd)


# -- item 6: recordings with the same indices are all kept, renumbered -----------------------------


def test_recordings_with_the_same_indices_are_all_kept_and_renumbered_by_start_time(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    # Day 2 is a bare file that sorts first by name; day 1 a rosbag2 folder (rosbags' own writer).
    write_log(src / "a_day2.mcap", [0, 1, 2], start_ns=2 * DAY_NS)
    write_log(src / "unused.mcap", [0, 1, 2], rosbags_dir=src / "b_day1", start_ns=DAY_NS)
    result = ingest(src, out, IngestConfig(n_test_episodes=2, n_val_episodes=0, min_episode_frames=5))
    info = result["info"]
    bag, bare = str(src / "b_day1"), str(src / "a_day2.mcap")
    assert [(e["recording"], e["source_index"]) for e in info["episodes"]] == [(bag, i) for i in range(3)] + [
        (bare, i) for i in range(3)
    ]
    assert [e["episode_index"] for e in info["episodes"]] == list(range(6))
    assert info["split"] == {"train": [0, 1, 2, 3], "test": [4, 5]}  # the last recorded are held out
    paths = list_episodes(out / "episodes")
    assert [p.name for p in paths] == [f"episode_{i:06d}.parquet" for i in range(6)]
    for entry, path in zip(info["episodes"], paths, strict=True):
        table = read_table(path, RAW_EPISODE_SCHEMA)
        assert set(table.column("episode_index").to_pylist()) == {entry["episode_index"]}
        assert table.column("log_time_ns")[0].as_py() == entry["start_stamp_ns"]
    # Renumbering rewrote the index and nothing else: day 2's episode 0 is day 1's, a day later.
    same = ["episode_index", "log_time_ns"]
    assert pq.read_table(paths[3]).drop(same).equals(pq.read_table(paths[0]).drop(same))
    q = quality(out)
    assert q["episodes_skipped"] == [] and sorted(q["episodes_kept"]) == list(range(6))
    assert q["renumbered"] == info["renumbered"]
    assert q["renumbered"]["n_episodes"] == 6 and q["renumbered"]["n_repeated_indices"] == 3
    assert q["renumbered"]["recordings"] == [bag, bare]
    assert summary_lines(result["quality"], out) == [
        f"renumbered 6 episodes to 0..5: 3 recorded indices repeat in 2 recording(s) ({bag}, {bare}); ordered by start stamp, "
        f"then source file, then recorded index; each episode's recorded (recording, index) is in {out}/meta/info.json"
    ]


def test_recordings_on_the_same_clock_are_ordered_by_source_file_at_equal_stamps(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    write_log(src / "b.mcap", [0, 1])
    write_log(src / "a.mcap", [0, 1])
    info = ingest(src, tmp_path / "out")["info"]
    order = [(Path(e["source_file"]).name, e["source_index"]) for e in info["episodes"]]
    assert order == [("a.mcap", 0), ("b.mcap", 0), ("a.mcap", 1), ("b.mcap", 1)]


def test_each_episodes_session_comes_from_its_start_event(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    write_log(src / "a.mcap", [0, 1, 2], sessions={0: 0, 2: 1})  # episode 1's start event states none: session 0
    write_log(src / "b.mcap", [3], sessions={3: 1}, start_ns=DAY_NS)
    bad = write_log(src / "c.mcap", [4], sessions={4: "one"}, start_ns=2 * DAY_NS)
    info = ingest(src, out)["info"]
    assert [(e["episode_index"], e["session"], e["recording"]) for e in info["episodes"]] == [
        (0, 0, str(src / "a.mcap")),
        (1, 0, str(src / "a.mcap")),
        (2, 1, str(src / "a.mcap")),
        (3, 1, str(src / "b.mcap")),
    ]
    assert info["sessions"] == [{"session": 0, "episodes": [0, 1]}, {"session": 1, "episodes": [2, 3]}]
    (failed,) = quality(out)["files_failed"]
    assert failed["file"] == str(bad) and failed["reason"] == "malformed episode event"
    assert "session must be an integer >= 0, got 'one'" in failed["error"]
    # A log whose start events state no session (a real rig's) is one session, 0.
    write_log(tmp_path / "rig" / "day.mcap", [0, 1, 2])
    info = ingest(tmp_path / "rig", tmp_path / "out_rig")["info"]
    assert info["sessions"] == [{"session": 0, "episodes": [0, 2]}]
    assert {e["session"] for e in info["episodes"]} == {0}


# -- item 7: one bad file is skipped and counted, not fatal ----------------------------------------


def test_a_file_with_a_wrong_contract_schema_is_skipped_and_counted_beside_good_ones(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    write_log(src / "a.mcap", [0, 1, 2])
    bad = write_wrong_schema_log(src / "b.mcap", [3, 4])
    info = ingest(src, out)["info"]
    q = quality(out)
    assert q["episodes_kept"] == [0, 1, 2] and q["files_read"] == [str(src / "a.mcap")]
    assert list(info["sources"]) == [str(src / "a.mcap")]
    (failed,) = q["files_failed"]
    assert failed["file"] == str(bad) and failed["reason"] == "breaks the topic contract"
    assert "topic /yumi/left/pose has schema 'acme_msgs/msg/GripperPose'" in failed["error"]
    assert q["files_failed_by_reason"] == {"breaks the topic contract": 1}
    assert q["episodes_skipped"] == [
        {"episode": 3, "file": str(bad), "reason": f"has data in skipped file {bad} (breaks the topic contract)"}
    ]


def test_a_malformed_event_skips_its_whole_file_with_every_episode_that_has_data_in_it(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    write_log(src / "a.mcap", [0, 1])
    bad = write_log(src / "b.mcap", [2, 3, 4], bad_event_episode=4)  # 2 and 3 were complete before the bad event
    write_log(src / "c.mcap", [5, 6])
    ingest(src, out)
    q = quality(out)
    assert q["episodes_kept"] == [0, 1, 5, 6]
    assert [p.name for p in list_episodes(out / "episodes")] == [f"episode_{i:06d}.parquet" for i in (0, 1, 5, 6)]
    reasons = {s["episode"]: s["reason"] for s in q["episodes_skipped"]}
    assert reasons[2] == reasons[3] == f"has data in skipped file {bad} (malformed episode event)"
    assert reasons[4].startswith("episode events lost")
    assert q["files_failed_by_reason"] == {"malformed episode event": 1}
    assert "malformed event on /episode/event" in q["files_failed"][0]["error"]
    assert q["files_read"] == [str(src / "a.mcap"), str(src / "c.mcap")]
    assert_consistent(out)


def test_empty_and_non_mcap_files_are_counted_and_summarised_in_one_line(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    write_log(src / "a.mcap", [0, 1])
    (src / "empty.mcap").write_bytes(b"")
    (src / "notes.mcap").write_text("not a recording\n")
    result = ingest(src, out)
    q = quality(out)
    assert q["episodes_kept"] == [0, 1]
    assert q["files_failed_by_reason"] == {"empty (0 bytes)": 1, "not an MCAP file": 1}
    assert {Path(f["file"]).name: f["reason"] for f in q["files_failed"]} == {
        "empty.mcap": "empty (0 bytes)",
        "notes.mcap": "not an MCAP file",
    }
    assert summary_lines(result["quality"], out) == [
        f"skipped 2 of 3 files: 1 empty (0 bytes), 1 not an MCAP file; per-file errors in {out}/quality.json"
    ]


@pytest.mark.slow
def test_stage_cli_tells_what_was_skipped_and_renumbered(tmp_path: Path, mlflow_env: dict[str, str]) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    write_log(src / "day1.mcap", [0, 1], start_ns=DAY_NS)
    write_log(src / "day2.mcap", [0, 1], start_ns=2 * DAY_NS)
    (src / "empty.mcap").write_bytes(b"")
    (src / "notes.mcap").write_text("not a recording\n")
    proc = run_cli(mlflow_env, src, out, write_params(tmp_path / "params.yaml"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ingested 4 soft episodes")
    lines = proc.stderr.splitlines()
    assert f"skipped 2 of 4 files: 1 empty (0 bytes), 1 not an MCAP file; per-file errors in {out}/quality.json" in lines
    assert [
        line for line in lines if line.startswith("renumbered 4 episodes to 0..3: 2 recorded indices repeat in 2 recording(s)")
    ]


# -- item 8: input and environment problems are one line naming the path ---------------------------


def test_rosbag2_metadata_naming_a_missing_file_is_one_line_naming_it(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    write_log(src / "unused.mcap", [0, 1], rosbags_dir=src / "bag")
    meta = yaml.safe_load((src / "bag" / "metadata.yaml").read_text())
    (name,) = meta["rosbag2_bagfile_information"]["relative_file_paths"]
    (src / "bag" / name).unlink()
    with pytest.raises(DataError) as exc:
        ingest(src, out)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(f"{src / 'bag' / 'metadata.yaml'}: ")
    assert f"{src / 'bag' / name} is missing" in msg
    assert not out.exists()


@pytest.mark.parametrize("case", ["bag file missing", "output is a file", "output read-only"])
@pytest.mark.slow
def test_stage_cli_input_and_environment_problems_are_one_line_naming_the_path(
    tmp_path: Path, mlflow_env: dict[str, str], case: str
) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    params = write_params(tmp_path / "params.yaml")
    if case == "bag file missing":
        write_log(src / "unused.mcap", [0, 1], rosbags_dir=src / "bag")
        for mcap in (src / "bag").glob("*.mcap"):
            mcap.unlink()
        err = one_error_line(run_cli(mlflow_env, src, out, params))
        assert f"{src / 'bag' / 'metadata.yaml'}: relative_file_paths names" in err and "is missing" in err
        return
    write_log(src / "a.mcap", [0, 1, 2])
    if case == "output is a file":
        out.write_text("my notes\n")
        err = one_error_line(run_cli(mlflow_env, src, out, params))
        assert err == f"error: {out}: the output folder is an existing file"
        assert out.read_text() == "my notes\n"
        return
    ingest(src, out)
    before = digests(out)
    with read_only(out) as (prefix, mechanism):
        proc = run_cli(mlflow_env, src, out, params, prefix=prefix)
    strerror = {"read-only bind mount": "Read-only file system", "chattr +i": "Operation not permitted"}
    err = one_error_line(proc)
    assert err == f"error: {out}: cannot write ({strerror.get(mechanism, 'Permission denied')})"
    assert digests(out) == before


# -- item 11: a split that leaves too few training episodes is refused -----------------------------


def test_a_split_that_leaves_too_few_training_episodes_is_refused_naming_both_keys(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "out"
    write_log(src / "a.mcap", [0, 1, 2])
    ingest(src, out)
    before = digests(out)
    for n_test, n_train in ((2, 1), (40, 0)):
        cfg = IngestConfig(n_test_episodes=n_test, n_val_episodes=0, min_episode_frames=5, min_train_episodes=2)
        with pytest.raises(ConfigError) as exc:
            ingest(src, out, cfg)
        assert str(exc.value) == (
            f"ingest.n_test_episodes={n_test} leaves {n_train} of the 3 usable episodes for training, fewer than "
            "ingest.min_train_episodes=2; lower one of them or record more episodes"
        )
    assert digests(out) == before
    with pytest.raises(ConfigError) as exc:
        ingest(src, out, IngestConfig(n_test_episodes=1, n_val_episodes=1, min_episode_frames=5, min_train_episodes=2))
    assert str(exc.value) == (
        "ingest.n_test_episodes=1 and ingest.n_val_episodes=1 leave 1 of the 3 usable episodes for training, fewer than "
        "ingest.min_train_episodes=2; lower one of them or record more episodes"
    )
    assert digests(out) == before
    with pytest.raises(ConfigError, match=r"^ingest\.min_train_episodes: must be >= 1, got 0$"):
        from_mapping(IngestConfig, {"min_train_episodes": 0}, "ingest")
    with pytest.raises(ConfigError, match=r"^ingest\.n_val_episodes: must be >= 0, got -1$"):
        from_mapping(IngestConfig, {"n_val_episodes": -1}, "ingest")


def test_a_validation_split_sits_between_the_training_and_the_test_episodes(tmp_path: Path) -> None:
    """ingest.n_val_episodes: the episodes just before the test pool; without it, split.val is not written
    (so a split without validation is byte-identical to what it always was)."""
    src = tmp_path / "raw"
    write_log(src / "a.mcap", [0, 1, 2, 3, 4, 5])
    ingest(src, tmp_path / "plain", IngestConfig(n_test_episodes=2, n_val_episodes=0, min_episode_frames=5))
    assert json.loads((tmp_path / "plain" / "meta" / "info.json").read_text())["split"] == {"train": [0, 1, 2, 3], "test": [4, 5]}
    ingest(src, tmp_path / "val", IngestConfig(n_test_episodes=2, n_val_episodes=2, min_episode_frames=5))
    split = json.loads((tmp_path / "val" / "meta" / "info.json").read_text())["split"]
    assert split == {"train": [0, 1], "val": [2, 3], "test": [4, 5]}


# -- issue 28: bounded episode indices, links out of the input folder, no file content in messages --


def test_an_episode_index_far_past_the_previous_one_rejects_its_file_instead_of_listing_a_million_skips(
    tmp_path: Path,
) -> None:
    """A crafted start event with index 1,000,000 after episode 10 used to list 999,989 "skipped"
    episodes (a 155 MB quality.json, a million console lines); now its file is a counted skip."""
    src, out = tmp_path / "raw", tmp_path / "out"
    for k in range(11):  # the sim's layout: one file per episode
        write_log(src / f"episode_{k:06d}.mcap", [k], frames_per_episode=20, start_ns=(1 + 2 * k) * 10**9)
    crafted = write_log(src / "episode_000011.mcap", [1_000_000], frames_per_episode=20, start_ns=23 * 10**9)
    result = ingest(src, out)
    q = quality(out)
    assert q["episodes_kept"] == list(range(11)) and q["episodes_skipped"] == []
    (failed,) = q["files_failed"]
    assert failed["file"] == str(crafted) and failed["reason"] == "malformed episode event"
    assert failed["error"].endswith(
        f"start event of episode 1000000 at log_time {23 * 10**9} follows episode 10: "
        f"more than {MAX_INDEX_GAP} episodes cannot have been lost between them"
    )
    assert (out / "quality.json").stat().st_size < 5000
    assert summary_lines(result["quality"], out)[0].startswith("skipped 1 of 12 files: 1 malformed episode event")


def test_a_gap_up_to_the_bound_is_still_listed_episode_by_episode(tmp_path: Path) -> None:
    src = tmp_path / "raw"
    write_log(src / "a.mcap", [0, 1])
    write_log(src / "b.mcap", [2 + MAX_INDEX_GAP], start_ns=10 * 10**9)  # exactly MAX_INDEX_GAP lost: 2..1001
    write_log(src / "c.mcap", [3 + 2 * MAX_INDEX_GAP + 1], start_ns=20 * 10**9)  # one more than that after it
    ingest(src, tmp_path / "out")
    q = quality(tmp_path / "out")
    assert q["episodes_kept"] == [0, 1, 2 + MAX_INDEX_GAP]
    assert [s["episode"] for s in q["episodes_skipped"]] == list(range(2, 2 + MAX_INDEX_GAP))
    assert [f["file"] for f in q["files_failed"]] == [str(src / "c.mcap")]


def test_a_link_out_of_the_input_folder_is_refused_naming_the_link_and_nothing_of_its_target(
    tmp_path: Path, store: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """raw/sim/soft/evil.mcap -> a system file used to be read: its first bytes went into quality.json
    ("bad magic" and the bytes) and from there into MLflow's artifacts."""
    from pipeline.edges.cli import run_stage
    from stages import ingest as ingest_stage

    src, out = tmp_path / "raw" / "sim" / "soft", tmp_path / "out"
    write_log(src / "a.mcap", [0, 1, 2])
    secret = tmp_path / "elsewhere" / "passwd"
    secret.parent.mkdir()
    secret.write_text("root:SECRET:0:0::/root:/bin/sh\n")
    (src / "evil.mcap").symlink_to(secret)
    with pytest.raises(DataError) as exc:
        ingest(src, out)
    expected = f"{src / 'evil.mcap'}: a symbolic link to outside the input folder {src} (refused: copy or move the data in)"
    assert str(exc.value) == expected
    assert not out.exists()
    params = write_params(tmp_path / "params.yaml")
    argv = ["--params", str(params), "--material", "soft", "--source", str(src), "--out", str(out)]
    assert run_stage(ingest_stage.main, argv) == 2
    err = capsys.readouterr().err
    assert [line for line in err.splitlines() if line.startswith("error:")] == [f"error: {expected}"]
    assert "SECRET" not in err and not out.exists()
    # A linked folder (a rosbag2 folder elsewhere) is refused the same way; links inside the folder are read.
    (src / "evil.mcap").unlink()
    write_log(tmp_path / "unused.mcap", [0], rosbags_dir=tmp_path / "elsewhere" / "bag")
    (src / "bag").symlink_to(tmp_path / "elsewhere" / "bag")
    with pytest.raises(DataError, match=f"^{src / 'bag'}: a symbolic link to outside the input folder"):
        ingest(src, out)
    (src / "bag").unlink()
    (src / "again.mcap").symlink_to(src / "a.mcap")
    (tmp_path / "linked").symlink_to(src)  # the input folder itself may be a link
    ingest(tmp_path / "linked", out)
    assert quality(out)["files_read"] == [str(tmp_path / "linked" / "a.mcap"), str(tmp_path / "linked" / "again.mcap")]


def test_no_message_in_quality_json_quotes_a_files_content(tmp_path: Path) -> None:
    """Not the first bytes of a file that is not MCAP, and a recorded value only cut short."""
    src, out = tmp_path / "raw", tmp_path / "out"
    write_log(src / "a.mcap", [0, 1, 2])
    (src / "notes.mcap").write_text("SECRET notes, not a recording\n")
    write_log(src / "b.mcap", [3], sessions={3: "S" * 5000}, start_ns=DAY_NS)
    ingest(src, out)
    text = (out / "quality.json").read_text()
    assert "SECRET" not in text and "S" * (MAX_QUOTED + 1) not in text
    errors = {Path(f["file"]).name: f["error"] for f in quality(out)["files_failed"]}
    assert errors["notes.mcap"] == f"{src / 'notes.mcap'}: not an MCAP file (it does not start with the MCAP magic bytes)"
    assert errors["b.mcap"].endswith(f"(session must be an integer >= 0, got '{'S' * (MAX_QUOTED - 1)}... (5002 characters))")
