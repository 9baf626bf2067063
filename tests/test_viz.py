"""pipeline.edges.rerun_viz + pipeline.tools.view_episode: Rerun recordings of dataset episodes and
evaluation logs, written to real .rrd files and read back."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest

from pipeline.dataset.episodes import RAW_EPISODE_SCHEMA, SHAPE, TRACKED_EPISODE_SCHEMA, episode_path, fixed_list, write_table
from pipeline.edges.cli import run_stage
from pipeline.edges.rerun_viz import rrd_entities, rrd_views, table_view, write_episode_rrd, write_evaluation_rrd
from pipeline.evaluation.scoring import GoalWindow, SequenceLog, score_sequence
from tests.evalfixtures import arc, episode_table, write_goal_folder


def jpeg(k: int) -> bytes:
    img = np.full((48, 64, 3), 120, np.uint8)
    cv2.circle(img, (10 + k, 24), 5, (0, 0, 255), -1)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def raw_episode(k: int, n: int, with_camera: list[bool]) -> pa.Table:
    left = np.repeat([[0.5, 0.23, 0.0]], n, axis=0)
    right = np.repeat([[0.5, -0.23, 0.0]], n, axis=0)
    gt = np.repeat(arc(0.02).ravel()[None], n, axis=0)
    cols = {
        "episode_index": pa.array(np.full(n, k), pa.int64()),
        "frame_index": pa.array(np.arange(n), pa.int64()),
        "timestamp": pa.array(np.arange(n) / 10.0),
        "pose_left": fixed_list(left, 3),
        "pose_right": fixed_list(right, 3),
        "cmd_left": fixed_list(left, 3),
        "cmd_right": fixed_list(right, 3),
        "log_time_ns": pa.array(np.arange(n) * 100_000_000, pa.int64()),
        "state_interpolated": pa.array(np.zeros(n, bool)),
        "color_jpeg": pa.array([jpeg(i) if c else None for i, c in enumerate(with_camera)], pa.binary()),
        "gt_shape": fixed_list(gt, 36),
    }
    # the remaining (nullable) columns of the ingest schema, e.g. depth, stay empty
    return pa.table({f.name: cols.get(f.name, pa.nulls(n, f.type)) for f in RAW_EPISODE_SCHEMA})


@pytest.fixture
def material(tmp_path: Path) -> Path:
    """processed/<material>/ with a tracked folder and its ingested sibling (camera frames)."""
    root = tmp_path / "processed" / "soft"
    tracked = write_goal_folder(root / "tracked")
    table = episode_table(3, arc(0.03), n=5)
    gt = pa.array([None, arc(0.0).ravel().tolist(), None, arc(0.01).ravel().tolist(), arc(0.02).ravel().tolist()], SHAPE)
    table = table.set_column(table.schema.get_field_index("gt_shape"), "gt_shape", gt)
    write_table(episode_path(tracked, 3), table, TRACKED_EPISODE_SCHEMA)
    write_table(episode_path(root / "episodes", 3), raw_episode(3, 5, [True, True, False, True, True]), RAW_EPISODE_SCHEMA)
    return root


def test_table_view_matches_the_camera_image_orientation() -> None:
    # image right is world -y, image down is world -x
    np.testing.assert_allclose(table_view(np.array([[0.5, 0.2], [0.6, -0.1]])), [[-0.2, -0.5], [0.1, -0.6]])


def test_view_episode_writes_an_rrd_with_every_stream(material: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.tools import view_episode

    out = tmp_path / "ep3.rrd"
    assert run_stage(view_episode.main, [str(material / "tracked"), "--episode", "3", "--save", str(out)]) == 0
    assert "shape 5" in capsys.readouterr().out
    rows = rrd_entities(out)
    assert rows["/episode/shape"] == 5 and rows["/episode/goal"] == 5
    assert rows["/episode/gt_shape"] == 3  # only the non-null ground-truth rows
    assert rows["/episode/grippers"] == 5 and rows["/episode/commanded"] == 5
    assert rows["/episode/camera"] == 4  # frames from ../episodes, the null one skipped
    # an ingested folder works too (camera and ground truth, no tracked shape)
    counts = write_episode_rrd(material / "episodes", 3, tmp_path / "raw3.rrd")
    assert counts == {"gt_shape": 5, "grippers": 5, "commanded": 5, "camera": 4}
    assert rrd_entities(tmp_path / "raw3.rrd")["/episode/camera"] == 4
    assert sorted(p.name for p in tmp_path.glob("*.rrd*")) == ["ep3.rrd", "raw3.rrd"]  # renamed into place


def test_view_episode_missing_episode_is_a_clean_error(
    material: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from pipeline.tools import view_episode

    assert run_stage(view_episode.main, [str(material / "tracked"), "--episode", "99", "--save", str(tmp_path / "x.rrd")]) == 2
    assert "episode_000099.parquet: no episode 99" in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()


def test_evaluation_rrd_from_a_sequence_log(tmp_path: Path) -> None:
    t = np.arange(0, 41) * 50_000_000  # 2 s at 20 Hz
    shapes = np.stack([arc(0.03 * i / 40) for i in range(41)])
    log = SequenceLog(
        path=tmp_path / "paper.mcap",
        kind="paper",
        index=0,
        set_index=None,
        order_index=None,
        policy="p",
        material="soft",
        eval_mode="robot",
        start_ns=0,
        end_ns=int(t[-1]),
        goals=[
            GoalWindow(0, 21, "convex", arc(0.03), 0, 1_000_000_000),
            GoalWindow(1, 22, "concave", arc(-0.03), 1_000_000_000, int(t[-1])),
        ],
        pose_times_ns=t,
        left=np.repeat([[0.5, 0.23, 0.1]], 41, axis=0),
        right=np.repeat([[0.5, -0.23, -0.1]], 41, axis=0),
        gt_times_ns=t,
        gt_shapes=shapes,
        tracked_times_ns=t[::2],
        tracked_shapes=shapes[::2] + 0.001,
        camera_times_ns=t[::2],
        camera_jpegs=[jpeg(i) for i in range(21)],
    )
    score = score_sequence(log, 0.01)
    assert score.source == "tracked"
    path = write_evaluation_rrd([log], [score], tmp_path / "rr" / "eval.rrd")
    rows = rrd_entities(path)
    assert rows["/paper/goal"] == 2 and rows["/paper/current"] == 21 and rows["/paper/ground_truth"] == 41
    assert rows["/paper/camera"] == 21 and rows["/paper/grippers"] == 41 and rows["/paper/rmse_window_end"] == 2
    assert rows["/paper/rmse"] == 21
    assert [p.name for p in (tmp_path / "rr").iterdir()] == ["eval.rrd"]  # no temporary file left
    # The blueprint travels in the file: goal, reached shape and grippers in one top view, RMSE over time beside it.
    views = {v["class"]: v for v in rrd_views(path) if v.get("origin") == "paper"}
    assert views["2D"]["name"] == "paper: goal (red), reached (green), grippers"
    assert views["2D"]["contents"] == ["+ paper/**", "- paper/camera"]  # goal, current, ground_truth, grippers
    assert views["TimeSeries"]["contents"] == ["+ paper/rmse", "+ paper/rmse_window_end"]


def _listening(port: int) -> set[str]:
    """Local addresses in LISTEN state on ``port`` (from /proc/net/tcp, tcp6)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, hexport = local.rsplit(":", 1)
            if state == "0A" and int(hexport, 16) == port:
                if len(addr) == 8:
                    found.add(".".join(str(b) for b in reversed(bytes.fromhex(addr))))
                else:
                    found.add("::" if set(addr) == {"0"} else addr)
    return found


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize(("bind", "expected"), [("127.0.0.1", {"127.0.0.1"}), ("0.0.0.0", {"0.0.0.0"})])
def test_viewer_listens_only_where_asked(bind: str, expected: set[str]) -> None:
    """The viewer view_episode starts binds to 127.0.0.1 by default (Rerun's own default is 0.0.0.0);
    the second case shows the check sees an all-interfaces listener when one is asked for."""
    import inspect

    from pipeline.edges.rerun_viz import LOCALHOST, start_viewer, write_episode_rrd

    assert inspect.signature(write_episode_rrd).parameters["bind"].default == LOCALHOST == "127.0.0.1"
    port = _free_port()
    with start_viewer(bind, port, headless=True):
        assert _listening(port) == expected


def _group_members(pgid: int) -> dict[int, str]:
    """pid -> command name of every live process in process group ``pgid`` (from /proc/<pid>/stat)."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            head, _, rest = stat.read_text().rpartition(")")
        except OSError:
            continue
        fields = rest.split()
        if fields[0] not in ("Z", "X") and int(fields[3]) == pgid:
            found[int(stat.parent.name)] = head.partition("(")[2]
    return found


@pytest.mark.slow
def test_viewer_stop_ends_the_whole_process_group() -> None:
    """`rerun` is a launcher that runs the real viewer as its child: stopping the handle ends both,
    and the port is closed (before, killing the launcher left the viewer listening)."""
    from pipeline.edges.rerun_viz import start_viewer

    port = _free_port()
    viewer = start_viewer("127.0.0.1", port, headless=True)
    try:
        members = _group_members(viewer.pgid)
        assert viewer.proc.pid in members and len(members) >= 2, members  # the launcher and the viewer it started
        assert _listening(port) == {"127.0.0.1"}
        viewer.stop(grace_s=5.0)
        assert _group_members(viewer.pgid) == {}
        assert _listening(port) == set()
        assert viewer.proc.returncode is not None
        viewer.stop()  # a second stop is harmless
    finally:
        try:
            os.killpg(viewer.pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
