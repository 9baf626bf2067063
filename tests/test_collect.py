"""pipeline.collect.collection + stages/collect.py (paper §III-C) on real MuJoCo into tmp_path.

* the scripted episodes follow the mode probabilities and stay inside the
  workspace and the feasibility bounds (sampling only, no physics);
* a short real collection writes the MCAP topic contract of pipeline.rawlog.contract,
  checked with an independent decoder (rosbags + its standard ROS 2 Humble
  type store, not the mcap-ros2 package that wrote the files);
* collections are deterministic in the seed, survive SIGTERM mid-episode and
  resume to the identical messages, and restart cleanly on a config change;
* sessions: each starts from the straight rig and chains inside; recorded in
  two processes they are byte-identical to one process; each resumes on its
  own; a failing session is an error naming it, and nothing finished is lost;
* bad params fail the stage CLI with exit status 2 and the key's name before
  anything is simulated or written.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from conftest import REPO_ROOT
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from pipeline.collect.collection import (
    MODES,
    STRETCH_SLACK_M,
    CollectConfig,
    CollectError,
    collect,
    feasible,
    fov_bounds,
    max_bow_m,
    sample_mode,
    sample_targets,
)
from pipeline.core.config import load_section
from pipeline.core.errors import DataError
from pipeline.edges.cli import run_stage
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
MCAP_MAGIC = b"\x89MCAP0\r\n"
SEED = 6  # its first episodes are right, right, inversion: three modes, one and two targets
N_EPISODES = 3
# Short episodes (motions cut at 4 s, so the next episode starts from a
# moving rope and a restarting trajectory), one session (a single chain, as
# before sessions existed); everything else is params.yaml.
SMALL = {
    "collect.n_episodes": N_EPISODES,
    "collect.seed": SEED,
    "collect.sessions": 1,
    "collect.progress": False,
    "collect.max_motion_s": 4.0,
    "collect.settle_s": 0.5,
}


@dataclasses.dataclass(frozen=True)
class Configs:
    sim: SimConfig
    rig: RigConfig
    logs: LogConfig
    collect: CollectConfig


def _load(params: Path) -> Configs:
    return Configs(
        load_section(SimConfig, "sim", params),
        load_section(RigConfig, "rig", params),
        load_section(LogConfig, "logs", params),
        load_section(CollectConfig, "collect", params),
    )


def _collect(cfg: Configs, out: Path, **changes: Any) -> dict:
    return collect(cfg.sim, cfg.rig, cfg.logs, dataclasses.replace(cfg.collect, **changes), "soft", out)


@pytest.fixture(scope="module")
def small_params(tmp_path_factory: pytest.TempPathFactory, write_params: Callable[..., Path]) -> Path:
    return write_params(tmp_path_factory.mktemp("params"), SMALL)


@pytest.fixture(scope="module")
def cfg(small_params: Path) -> Configs:
    return _load(small_params)


@pytest.fixture(scope="module")
def collection(tmp_path_factory: pytest.TempPathFactory, cfg: Configs) -> tuple[Path, dict]:
    """The reference: an uninterrupted collection of N_EPISODES with SEED."""
    out = tmp_path_factory.mktemp("collection")
    return out, _collect(cfg, out)


@pytest.fixture(scope="module")
def other_seed(tmp_path_factory: pytest.TempPathFactory, cfg: Configs) -> Path:
    out = tmp_path_factory.mktemp("other_seed")
    _collect(cfg, out, seed=SEED + 4, n_episodes=1)
    return out


# -- decoding with rosbags ---------------------------------------------------------------


def _plain(obj: Any) -> Any:
    """A decoded rosbags message as comparable plain data."""
    if isinstance(obj, np.ndarray):
        return (obj.dtype.str, obj.shape, obj.tobytes())
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    return obj


def _read(path: Path) -> tuple[dict[str, str], list[tuple[str, int, Any]]]:
    """(topic -> type, [(topic, log_time_ns, message)]) of one MCAP file."""
    with Reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        msgs = [(c.topic, t, TYPESTORE.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()]
    return types, msgs


def _decoded_folder(folder: Path) -> dict[str, list[tuple[str, int, Any]]]:
    return {p.name: [(topic, t, _plain(m)) for topic, t, m in _read(p)[1]] for p in sorted(folder.glob("episode_*.mcap"))}


def _stamp_ns(header: Any) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _has_footer(path: Path) -> bool:
    data = path.read_bytes()
    if not (data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC)):
        return False
    with path.open("rb") as f:
        return make_reader(f).get_summary() is not None


def _yaw(q: Any) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


# -- sampling statistics (no physics) -------------------------------------------------------


def test_mode_frequencies_follow_the_probabilities(cfg: Configs) -> None:
    n = 4000
    # The stream each episode uses (run_episode): one generator per (seed, episode).
    counts = Counter(sample_mode(np.random.default_rng([cfg.collect.seed, k]), cfg.collect) for k in range(n))
    probs = {m: getattr(cfg.collect, f"p_{m}") for m in MODES}
    assert set(counts) == set(MODES)
    chi2 = sum((counts[m] - n * p) ** 2 / (n * p) for m, p in probs.items())
    assert chi2 < 18.47  # chi-square, 4 dof, p = 0.001
    for mode, p in probs.items():
        assert abs(counts[mode] / n - p) < 4 * math.sqrt(p * (1 - p) / n), mode


def test_sampled_targets_are_inside_the_workspace_and_feasible(cfg: Configs) -> None:
    ws, cc, sim = cfg.rig.workspace, cfg.collect, cfg.sim
    (x0, x1), (y0, y1) = fov_bounds(sim)
    rng = np.random.default_rng(0)
    half = sim.length_m / 2
    left, right = np.array([0.5, half, 0.0]), np.array([0.5, -half, 0.0])  # the straight start
    seen = Counter()
    for k in range(1500):
        ep_rng = np.random.default_rng([cc.seed, k])
        mode = sample_mode(ep_rng, cc)
        bow = float(rng.uniform(-0.06, 0.06))
        targets = sample_targets(ep_rng, mode, left, right, bow, cc, sim, cfg.rig)
        assert len(targets) == (2 if mode == "inversion" else 1)
        for tl, tr in targets:
            for side, pose in (("left", tl), ("right", tr)):
                lo, hi = ws.pose_bounds(side)
                assert (pose >= lo - 1e-12).all() and (pose <= hi + 1e-12).all(), (k, mode, side, pose)
            assert feasible(tl, tr, cc, sim, cfg.rig), (k, mode, tl, tr)
            d = float(np.linalg.norm(tl[:2] - tr[:2]))
            assert cc.min_gripper_distance_m <= d <= cfg.rig.max_gripper_distance_m < sim.length_m
            # Independently of feasible(): the grippers and the largest bow the
            # DLO can make between them stay inside the camera's view.
            h = max_bow_m(d, sim.length_m)
            mid = 0.5 * (tl[:2] + tr[:2])
            assert x0 + cc.fov_margin_m <= mid[0] - h and mid[0] + h <= x1 - cc.fov_margin_m
            assert all(y0 + cc.fov_margin_m <= p[1] <= y1 - cc.fov_margin_m for p in (tl, tr))
        tl, tr = targets[-1]
        if mode == "left" and not np.array_equal(tr, right):
            seen["fallback"] += 1  # no feasible left pose: both move (documented fallback)
        elif mode == "left":
            assert not np.array_equal(tl, left)
        if mode == "right" and not np.array_equal(tl, left):
            seen["fallback"] += 1
        if mode == "inversion":
            (sl, sr), (cl, cr) = targets
            # Stretched with both grippers yawed towards the new side ...
            assert sl[2] == -sr[2] and 0.55 <= abs(sl[2]) <= 0.78
            assert (cl[2], cr[2]) == (sl[2], sr[2])
            assert np.linalg.norm(sl[:2] - sr[:2]) > cfg.rig.max_gripper_distance_m - 0.021
            assert np.linalg.norm(cl[:2] - cr[:2]) < np.linalg.norm(sl[:2] - sr[:2])  # ... then compressed
            if abs(bow) > 0.01:
                assert np.sign(cl[2]) == -np.sign(bow) and np.sign(cr[2]) == np.sign(bow)
        if mode == "stretch":  # at the stretch limit, small yaws: the straight goals
            assert cfg.rig.max_gripper_distance_m - STRETCH_SLACK_M <= d <= cfg.rig.max_gripper_distance_m
            assert abs(tl[2]) <= 0.15 and abs(tr[2]) <= 0.15
        seen[mode] += 1
        left, right = tl, tr
    assert seen["fallback"] < 0.05 * (seen["left"] + seen["right"])


# -- a real collection ------------------------------------------------------------------------


@pytest.mark.slow
def test_collect_summary(collection: tuple[Path, dict], cfg: Configs) -> None:
    out, summary = collection
    manifest = json.loads((out / "collect.json").read_text())
    assert summary["resumed_from"] == 0 and summary["wall_s"] > 0
    assert manifest["material"] == "soft" and manifest["n_episodes"] == N_EPISODES
    assert manifest["sessions"] == [{"session": 0, "first_episode": 0, "last_episode": N_EPISODES - 1}]
    episodes = manifest["episodes"]
    assert [e["episode"] for e in episodes] == list(range(N_EPISODES))
    expected = [sample_mode(np.random.default_rng([SEED, k]), cfg.collect) for k in range(N_EPISODES)]
    assert [e["mode"] for e in episodes] == expected == ["both", "both", "stretch"]
    assert manifest["mode_counts"] == {m: expected.count(m) for m in MODES}
    durations = np.array([e["duration_s"] for e in episodes])
    stats = manifest["episode_duration_s"]
    assert stats["mean"] == pytest.approx(durations.mean()) and stats["std"] == pytest.approx(durations.std())
    assert stats["min"] == pytest.approx(durations.min()) and stats["max"] == pytest.approx(durations.max())
    for e in episodes:
        assert e["session"] == 0
        assert e["n_targets"] == (2 if e["mode"] == "inversion" else 1)
        period = cfg.collect.target_period_s
        budget = e["n_targets"] * (cfg.collect.max_motion_s + period) + cfg.collect.settle_s
        assert cfg.collect.settle_s < e["duration_s"] <= budget + 1e-9
        assert e["duration_s"] / period == pytest.approx(round(e["duration_s"] / period), abs=1e-9)  # ends on the grid
    for a, b in zip(episodes, episodes[1:], strict=False):
        assert b["bow_start_m"] == a["bow_end_m"]  # no reset between episodes
    inv = [e for e in episodes if e["mode"] == "inversion"]
    assert manifest["inversion_success"] is None if not inv else manifest["inversion_success"] in (0.0, 1.0 / len(inv), 1.0)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["collect.json"] + [f"episode_{k:06d}.{ext}" for k in range(N_EPISODES) for ext in ("mcap", "state.npz")]


@pytest.mark.slow
def test_mcap_contract_read_back_with_rosbags(collection: tuple[Path, dict], cfg: Configs) -> None:
    out, summary = collection
    topics = cfg.logs.topics
    cam = cfg.sim.camera
    pose_period_ns = round(1e9 / cfg.logs.rate_hz)
    camera_period_ns = round(1e9 / cfg.logs.camera_rate_hz)
    rot_expected, trans_expected = cam.optical_pose()
    previous_end: dict[str, Any] | None = None
    for record in summary["episodes"]:
        k = record["episode"]
        path = out / f"episode_{k:06d}.mcap"
        assert _has_footer(path)
        with path.open("rb") as f:
            reader = make_reader(f)
            chunks = reader.get_summary().chunk_indexes
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert chunks and {c.compression for c in chunks} == {"zstd"}
        assert meta["rig"] == {"source": "sim", "material": "soft", "episode": str(k), "session": "0"}

        types, msgs = _read(path)
        assert types == topics.types()
        by_topic: dict[str, list[tuple[int, Any]]] = {}
        for topic, t, msg in msgs:
            by_topic.setdefault(topic, []).append((t, msg))
            assert msg.__msgtype__ == types[topic]
            # log_time is sim time, and equals the header stamp.
            stamped = msg.transforms[0] if topic == topics.tf_static else msg
            if hasattr(stamped, "header"):
                assert _stamp_ns(stamped.header) == t, topic

        events = [(t, json.loads(m.data)) for t, m in by_topic[topics.events]]
        assert [e["type"] for _, e in events] == ["start"] + ["target"] * record["n_targets"] + ["end"]
        assert all(e["episode"] == k for _, e in events) and events[0][1]["mode"] == record["mode"]
        assert events[0][1]["session"] == record["session"] == 0
        t_start, t_end = events[0][0], events[-1][0]
        assert (t_end - t_start) / 1e9 == pytest.approx(record["duration_s"], abs=1e-9)
        for _, e in events[1:-1]:
            for side in ("left", "right"):
                lo, hi = cfg.rig.workspace.pose_bounds(side)
                assert (np.array(e[side]) >= lo - 1e-12).all() and (np.array(e[side]) <= hi + 1e-12).all()
        assert all(t_start <= t <= t_end for _, t, _ in msgs)

        for name in ("left_pose", "right_pose", "left_cmd", "right_cmd", "ground_truth"):
            stamps = np.array([t for t, _ in by_topic[getattr(topics, name)]])
            assert np.median(np.diff(stamps)) == pose_period_ns, name
            assert (np.diff(stamps) == pose_period_ns).all(), name  # sim time: exactly 20 Hz
            assert stamps[0] == t_start and stamps[-1] == t_end
        for name in ("color", "depth", "camera_info"):
            stamps = np.array([t for t, _ in by_topic[getattr(topics, name)]])
            assert np.median(np.diff(stamps)) == camera_period_ns, name

        ((_, tf_msg),) = by_topic[topics.tf_static]
        tf = tf_msg.transforms[0]
        assert (tf.header.frame_id, tf.child_frame_id) == ("table", "camera_color_optical_frame")
        tr, q = tf.transform.translation, tf.transform.rotation
        np.testing.assert_allclose([tr.x, tr.y, tr.z], trans_expected, atol=1e-12)
        w, x, y, z = q.w, q.x, q.y, q.z
        rot = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        np.testing.assert_allclose(rot, rot_expected, atol=1e-12)

        for _, info in by_topic[topics.camera_info]:
            assert (info.width, info.height) == (cam.width, cam.height)
            np.testing.assert_allclose(info.k.reshape(3, 3), cam.intrinsics(), rtol=1e-12)
            assert info.header.frame_id == "camera_color_optical_frame"
        _, jpeg = by_topic[topics.color][0]
        assert jpeg.format == "jpeg"
        rgb = cv2.imdecode(jpeg.data, cv2.IMREAD_COLOR)
        assert rgb.shape == (cam.height, cam.width, 3)
        _, depth = by_topic[topics.depth][0]
        assert (depth.encoding, depth.width, depth.height, depth.step) == ("16UC1", cam.width, cam.height, 2 * cam.width)
        depth_mm = depth.data.view("<u2").reshape(cam.height, cam.width)
        assert abs(float(np.median(depth_mm)) - 1000 * cam.position[2]) <= 2  # the table

        # Ground truth: n_segments + 1 centreline points whose ends are at the grippers.
        for (_, gt), (_, lp), (_, rp) in zip(
            by_topic[topics.ground_truth], by_topic[topics.left_pose], by_topic[topics.right_pose], strict=True
        ):
            pts = np.array([[p.position.x, p.position.y, p.position.z] for p in gt.poses])
            assert pts.shape == (cfg.sim.n_segments + 1, 3)
            assert np.linalg.norm(pts[0, :2] - [lp.pose.position.x, lp.pose.position.y]) < 2e-3
            assert np.linalg.norm(pts[-1, :2] - [rp.pose.position.x, rp.pose.position.y]) < 2e-3
        # Commanded poses are the episode's target once it is sent.
        _, last_target = events[-2]
        _, last_cmd = by_topic[topics.left_cmd][-1]
        np.testing.assert_allclose(
            [last_cmd.pose.position.x, last_cmd.pose.position.y, _yaw(last_cmd.pose.orientation)], last_target["left"], atol=1e-12
        )
        # Episodes chain without a reset: this one starts where the last one ended.
        first_pose = by_topic[topics.left_pose][0]
        if previous_end is not None:
            assert first_pose[0] == previous_end["t"]
            assert _plain(first_pose[1].pose) == _plain(previous_end["pose"])
        previous_end = {"t": by_topic[topics.left_pose][-1][0], "pose": by_topic[topics.left_pose][-1][1].pose}


def test_targets_and_the_end_lie_on_the_policy_grid_and_their_frame_carries_them(cfg: Configs, tmp_path: Path) -> None:
    """An inversion episode (two targets, no camera): its second target and its end lie on the
    ``target_period_s`` grid from its start, and the command logged at each target's instant is
    that target, so that a replay at the policy rate sends every recorded command on time."""
    seed = next(s for s in range(1000) if sample_mode(np.random.default_rng([s, 0]), cfg.collect) == "inversion")
    _collect(cfg, tmp_path, seed=seed, n_episodes=1, camera=False, max_motion_s=30.0)
    _, msgs = _read(tmp_path / "episode_000000.mcap")
    events = [(t, json.loads(m.data)) for topic, t, m in msgs if topic == cfg.logs.topics.events]
    assert [e["type"] for _, e in events] == ["start", "target", "target", "end"]
    period_ns = round(cfg.collect.target_period_s * 1e9)
    t0 = events[0][0]
    assert [(t - t0) % period_ns for t, _ in events] == [0, 0, 0, 0]
    assert events[2][0] > events[1][0] and events[3][0] - events[2][0] >= cfg.collect.settle_s * 1e9
    cmd = {t: m for topic, t, m in msgs if topic == cfg.logs.topics.left_cmd}
    for t, e in events[1:3]:
        pose = cmd[t].pose
        np.testing.assert_allclose([pose.position.x, pose.position.y, _yaw(pose.orientation)], e["left"], atol=1e-12)
        before = cmd.get(t - round(1e9 / cfg.logs.rate_hz))
        if before is not None:  # the tick before still carries the previous command
            assert [before.pose.position.x, before.pose.position.y] != [pose.position.x, pose.position.y]


@pytest.mark.slow
def test_same_seed_same_messages_other_seed_differs(
    collection: tuple[Path, dict], other_seed: Path, cfg: Configs, tmp_path: Path
) -> None:
    reference = _decoded_folder(collection[0])
    _collect(cfg, tmp_path / "again", n_episodes=2)  # the episodes' streams do not depend on n_episodes
    again = _decoded_folder(tmp_path / "again")
    assert list(again) == ["episode_000000.mcap", "episode_000001.mcap"]
    for name, msgs in again.items():
        assert msgs == reference[name], name
    other = _decoded_folder(other_seed)["episode_000000.mcap"]
    assert other != reference["episode_000000.mcap"]
    event = [m for topic, _, m in other if topic == cfg.logs.topics.events][0]
    assert json.loads(event["data"])["mode"] != "right"  # the other seed starts with another mode


@pytest.mark.slow
def test_without_camera_the_same_episodes_minus_the_camera_topics(
    collection: tuple[Path, dict], cfg: Configs, tmp_path: Path
) -> None:
    """collect.camera false: no camera message, every other message as with the camera (same physics, same targets)."""
    _collect(cfg, tmp_path / "nocam", n_episodes=2, camera=False)
    camera_topics = {cfg.logs.topics.color, cfg.logs.topics.depth, cfg.logs.topics.camera_info}
    reference = _decoded_folder(collection[0])
    without = _decoded_folder(tmp_path / "nocam")
    assert list(without) == ["episode_000000.mcap", "episode_000001.mcap"]
    for name, msgs in without.items():
        assert not {topic for topic, _, _ in msgs} & camera_topics, name
        assert {topic for topic, _, _ in reference[name]} & camera_topics == camera_topics  # the reference has them
        assert msgs == [m for m in reference[name] if m[0] not in camera_topics], name


def _run_stage(params: Path, out: Path, env: dict[str, str], material: str = "soft") -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stages.collect", "--params", str(params), "--material", material, "--out", str(out)],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.slow
def test_sigterm_mid_episode_then_resume_gives_identical_messages(
    collection: tuple[Path, dict], other_seed: Path, small_params: Path, cfg: Configs, stage_env: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "raw"
    cmd = [sys.executable, "-m", "stages.collect", "--params", str(small_params), "--material", "soft", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, env=stage_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        # Wait until episode 0 is finished and episode 1 is being written.
        while not (out / "episode_000001.mcap.partial").exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr

    finished = sorted(out.glob("episode_*.mcap"))
    manifest = json.loads((out / "collect.json").read_text())
    assert [p.name for p in finished] == [f"episode_{k:06d}.mcap" for k in range(manifest["n_episodes"])]
    assert 1 <= manifest["n_episodes"] < N_EPISODES
    for path in finished:
        assert _has_footer(path)
        _read(path)  # rosbags reads every finished file
    # The interrupted episode never got its final name.
    assert not (out / f"episode_{manifest['n_episodes']:06d}.mcap").exists()

    rerun = _run_stage(small_params, out, stage_env)
    assert rerun.returncode == 0, rerun.stderr
    assert f"collected {N_EPISODES} soft episodes ({manifest['n_episodes']} resumed)" in rerun.stdout
    assert not list(out.glob("*.partial")) and not list(out.glob("*.tmp*"))
    assert _decoded_folder(out) == _decoded_folder(collection[0])
    resumed = json.loads((out / "collect.json").read_text())
    reference = json.loads((collection[0] / "collect.json").read_text())
    assert resumed["episodes"] == reference["episodes"]
    assert resumed["config_digest"] == reference["config_digest"]

    # A changed config (another seed) restarts from scratch in the same folder.
    summary = _collect(cfg, out, seed=SEED + 4, n_episodes=1)
    assert summary["resumed_from"] == 0 and summary["n_episodes"] == 1
    assert sorted(p.name for p in out.iterdir()) == ["collect.json", "episode_000000.mcap", "episode_000000.state.npz"]
    assert _decoded_folder(out) == _decoded_folder(other_seed)


# -- sessions: independent chains, recorded in parallel ---------------------------------------

N_SESSION_EPISODES = 4  # two sessions of two episodes


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _ground_truth(path: Path, cfg: Configs) -> list[Any]:
    """The ground-truth centrelines of one episode file, as comparable data."""
    return [_plain(m.poses) for topic, _, m in _read(path)[1] if topic == cfg.logs.topics.ground_truth]


@pytest.fixture(scope="module")
def two_sessions(tmp_path_factory: pytest.TempPathFactory, cfg: Configs) -> Path:
    """The reference: N_SESSION_EPISODES in 2 sessions, recorded in 2 worker processes."""
    out = tmp_path_factory.mktemp("two_sessions")
    summary = _collect(cfg, out, n_episodes=N_SESSION_EPISODES, sessions=2, workers=2)
    assert summary["resumed_from"] == 0 and summary["n_episodes"] == N_SESSION_EPISODES
    return out


@pytest.mark.slow
def test_two_workers_write_the_same_bytes_as_one(two_sessions: Path, cfg: Configs, tmp_path: Path) -> None:
    seen: list[tuple[int, int]] = []
    summary = collect(
        cfg.sim,
        cfg.rig,
        cfg.logs,
        dataclasses.replace(cfg.collect, n_episodes=N_SESSION_EPISODES, sessions=2, workers=1),
        "soft",
        tmp_path,
        on_episode=lambda rec: seen.append((rec.session, rec.episode)),
    )
    assert seen == [(0, 0), (0, 1), (1, 2), (1, 3)]  # one process: the sessions one after the other
    reference = _files(two_sessions)
    assert sorted(reference) == ["collect.json"] + [
        f"episode_{k:06d}.{ext}" for k in range(N_SESSION_EPISODES) for ext in ("mcap", "state.npz")
    ]
    assert _files(tmp_path) == reference  # MCAP, state files and collect.json, byte for byte
    manifest = json.loads((two_sessions / "collect.json").read_text())
    assert manifest["sessions"] == [
        {"session": 0, "first_episode": 0, "last_episode": 1},
        {"session": 1, "first_episode": 2, "last_episode": 3},
    ]
    assert [(e["episode"], e["session"]) for e in manifest["episodes"]] == [(0, 0), (1, 0), (2, 1), (3, 1)]
    assert summary["episodes"] == manifest["episodes"]


@pytest.mark.slow
def test_a_session_starts_straight_and_chains_inside(two_sessions: Path, collection: tuple[Path, dict], cfg: Configs) -> None:
    topics = cfg.logs.topics
    episodes = {}
    for k in range(N_SESSION_EPISODES):
        path = two_sessions / f"episode_{k:06d}.mcap"
        with path.open("rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        msgs = _read(path)[1]
        start = json.loads(next(m for topic, _, m in msgs if topic == topics.events).data)
        gt = [(t, _plain(m.poses)) for topic, t, m in msgs if topic == topics.ground_truth]
        poses = [(t, _plain(m.pose)) for topic, t, m in msgs if topic == topics.left_pose]
        episodes[k] = {"meta": meta["rig"], "start": start, "gt": gt, "pose": poses}
    session_of = {0: 0, 1: 0, 2: 1, 3: 1}
    for k, ep in episodes.items():
        assert ep["start"] == {"type": "start", "episode": k, "mode": ep["start"]["mode"], "session": session_of[k]}
        assert ep["meta"]["session"] == str(session_of[k])
    # Session 1 starts from a fresh rig: the straight rope, at time 0, as episode 0 does ...
    assert episodes[2]["gt"][0] == episodes[0]["gt"][0] and episodes[2]["pose"][0] == episodes[0]["pose"][0]
    assert episodes[2]["gt"][0][1] != episodes[1]["gt"][-1][1]
    # ... and inside a session an episode starts where the previous one ended.
    for a, b in ((0, 1), (2, 3)):
        assert episodes[b]["gt"][0] == episodes[a]["gt"][-1] and episodes[b]["pose"][0] == episodes[a]["pose"][-1]
    # Session 0 is the single chain's start: its episodes are those of the one-session collection.
    single = _decoded_folder(collection[0])
    decoded = _decoded_folder(two_sessions)
    for name in ("episode_000000.mcap", "episode_000001.mcap"):
        assert decoded[name] == single[name]


@pytest.mark.slow
def test_each_session_resumes_after_its_own_last_finished_episode(two_sessions: Path, cfg: Configs, tmp_path: Path) -> None:
    out = tmp_path / "raw"
    shutil.copytree(two_sessions, out)
    kept = {name: out.joinpath(name).stat().st_mtime_ns for name in ("episode_000000.mcap", "episode_000002.mcap")}
    for k in (1, 3):  # the last episode of each session
        (out / f"episode_{k:06d}.mcap").unlink()
    seen: list[int] = []
    summary = collect(
        cfg.sim,
        cfg.rig,
        cfg.logs,
        dataclasses.replace(cfg.collect, n_episodes=N_SESSION_EPISODES, sessions=2, workers=2),
        "soft",
        out,
        on_episode=lambda rec: seen.append(rec.episode),
    )
    assert summary["resumed_from"] == 2 and sorted(seen) == [1, 3]
    assert {name: out.joinpath(name).stat().st_mtime_ns for name in kept} == kept  # not recorded again
    assert _files(out) == _files(two_sessions)

    # One more episode moves the session boundary: session 0 grows by episode 2 (from episode 1's
    # end), session 1 now starts at episode 3 and is recorded again from the straight rope.
    summary = _collect(cfg, out, n_episodes=N_SESSION_EPISODES + 1, sessions=2, workers=2)
    assert summary["resumed_from"] == 2
    assert summary["sessions"] == [
        {"session": 0, "first_episode": 0, "last_episode": 2},
        {"session": 1, "first_episode": 3, "last_episode": 4},
    ]
    assert [(e["episode"], e["session"]) for e in summary["episodes"]] == [(0, 0), (1, 0), (2, 0), (3, 1), (4, 1)]
    for name in ("episode_000000.mcap", "episode_000001.mcap"):
        assert out.joinpath(name).read_bytes() == two_sessions.joinpath(name).read_bytes()
    gt = {k: _ground_truth(out / f"episode_{k:06d}.mcap", cfg) for k in range(N_SESSION_EPISODES + 1)}
    assert gt[2][0] == gt[1][-1] and gt[4][0] == gt[3][-1]  # episode 2 now continues session 0 ...
    assert gt[2][0] != _ground_truth(two_sessions / "episode_000002.mcap", cfg)[0]  # ... instead of starting straight
    assert gt[3][0] == gt[0][0]  # session 1 starts straight at episode 3


@pytest.mark.slow
def test_fewer_sessions_keep_what_is_still_valid(
    two_sessions: Path, collection: tuple[Path, dict], cfg: Configs, tmp_path: Path
) -> None:
    # Sessions 0-1 | 2-3 -> one session 0-2: episodes 0 and 1 are kept, episode 2 continues from 1's end ...
    out = tmp_path / "raw"
    shutil.copytree(two_sessions, out)
    summary = _collect(cfg, out, sessions=1)
    assert summary["resumed_from"] == 2 and summary["n_episodes"] == N_EPISODES
    # ... and the folder is the one-session collection's, byte for byte.
    assert _files(out) == _files(collection[0])


@pytest.mark.slow
def test_a_failing_session_is_an_error_naming_it_and_loses_nothing(two_sessions: Path, cfg: Configs, tmp_path: Path) -> None:
    out = tmp_path / "raw"
    shutil.copytree(two_sessions, out)
    (out / "episode_000001.mcap").unlink()  # session 0 resumes at episode 1 ...
    (out / "episode_000000.state.npz").write_bytes(b"not a numpy file")  # ... from a damaged state file
    (out / "episode_000003.mcap").unlink()  # session 1 records episode 3 in the other worker meanwhile
    with pytest.raises(CollectError) as raised:
        _collect(cfg, out, n_episodes=N_SESSION_EPISODES, sessions=2, workers=2)
    message = str(raised.value)
    assert isinstance(raised.value, DataError)  # the stages' one-line "error: ..." with exit status 2
    assert message.startswith("collect soft: session 0, episode 1: DataError: cannot resume from ")
    assert str(out / "episode_000000.state.npz") in message and "rerun to resume" in message
    # Nothing finished is lost: collect.json lists every episode whose files are there.
    manifest = json.loads((out / "collect.json").read_text())
    listed = [e["episode"] for e in manifest["episodes"]]
    assert {0, 2} <= set(listed) <= {0, 2, 3}
    assert sorted(p.name for p in out.glob("episode_*.mcap")) == [f"episode_{k:06d}.mcap" for k in listed]
    # Removing the damaged file is enough: session 0 is recorded again, the output is the reference.
    (out / "episode_000000.state.npz").unlink()
    summary = _collect(cfg, out, n_episodes=N_SESSION_EPISODES, sessions=2, workers=2)
    assert summary["resumed_from"] == len(listed) - 1
    assert _files(out) == _files(two_sessions)


@pytest.mark.parametrize(
    ("overrides", "material", "key"),
    [
        ({"collect.n_episodes": -3}, "soft", "collect.n_episodes"),
        ({"rig.workspace.x": [0.6, 0.3]}, "soft", "rig.workspace.x"),
        ({}, "rubber", "--material"),
        ({"collect.n_episode": 5}, "soft", "collect.n_episode"),
        ({"collect.seed": "zero"}, "soft", "collect.seed"),
        ({"sim.materials.elastic.bend_pa": "stiff"}, "elastic", "sim.materials.elastic.bend_pa"),
        ({"rig.max_gripper_distance_m": 0.6}, "soft", "rig.max_gripper_distance_m"),
        ({"collect.min_gripper_distance_m": 0.544}, "soft", "collect.min_gripper_distance_m"),
        ({"logs.camera_rate_hz": 7.0}, "soft", "logs.camera_rate_hz"),
        ({"rig.control.rate_hz": 30.0}, "soft", "rig.control.rate_hz"),
    ],
    ids=[
        "negative_count",
        "inverted_bounds",
        "unknown_material",
        "unknown_key",
        "wrong_type",
        "nested_type",
        "overstretch",
        "no_distance_range",
        "camera_rate",
        "control_rate",
    ],
)
def test_bad_params_fail_before_any_simulation(
    overrides: dict[str, Any],
    material: str,
    key: str,
    tmp_path: Path,
    write_params: Callable[..., Path],
    stage_env: dict[str, str],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """In-process, as ``python -m stages.collect`` runs it (``run_stage``): the one error line, exit 2."""
    from stages import collect as collect_stage

    monkeypatch.setenv("MLFLOW_TRACKING_URI", stage_env["MLFLOW_TRACKING_URI"])
    params = write_params(tmp_path, {**SMALL, **overrides})
    out = tmp_path / "raw"
    code = run_stage(collect_stage.main, ["--params", str(params), "--material", material, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert lines[-1].startswith(f"error: {key}: "), err
    assert "Traceback" not in err
    assert not out.exists()  # nothing written
    assert not (tmp_path / "mlruns").exists()  # and no MLflow run started


@pytest.mark.parametrize("material", ["soft", "elastic"])
@pytest.mark.slow
def test_inversion_sequence_inverts_the_curvature(material: str) -> None:
    """The predetermined semi-random sequence flips the sign of the bow (paper §III-C)."""
    from pipeline.collect.collection import inversion_sequence
    from pipeline.core.shape import signed_bow
    from pipeline.rig.robot import SimRig

    sim, rig_cfg, cc = SimConfig(), RigConfig(), CollectConfig()
    rig = SimRig(sim, rig_cfg, material)
    rng = np.random.default_rng(7)
    flips = 0
    for start_side in (1.0, -1.0, 1.0):
        d = rig.send_desired(np.array([0.45, 0.17, start_side * 0.6]), np.array([0.45, -0.17, -start_side * 0.6]))
        rig.wait(d + 0.5)
        before = signed_bow(rig.sim.shape())
        for tl, tr in inversion_sequence(rng, before, cc, sim, rig_cfg):
            rig.wait(rig.send_desired(tl, tr) + 0.3)
        rig.wait(1.0)
        after = signed_bow(rig.sim.shape())
        flips += int(np.sign(after) != np.sign(before) and abs(after) > 0.01)
    # 3 of 3 under the cubic timing law; under the rate-limited law the default collections invert
    # 85% (soft) and 96% (elastic) of their inversion episodes (docs/benchmarks.md, issue 25)
    assert flips >= 2


@pytest.mark.slow
def test_fresh_stage_runs_with_one_and_two_workers_are_identical(
    write_params: Callable[..., Path], stage_env: dict[str, str], tmp_path: Path
) -> None:
    """Issue 27's done-when: the tiny preset's collect@soft, run twice by ``python -m stages.collect``
    into two fresh folders, once with 1 worker and once with 2, gives identical md5s for every file.
    Two sessions of one episode each: the fewest that give the second worker a session."""
    import hashlib

    import yaml

    tiny = yaml.safe_load((REPO_ROOT / "profiles" / "tiny.yaml").read_text())
    base = {f"collect.{k}": v for k, v in tiny["collect"].items()} | {"collect.n_episodes": 2, "collect.sessions": 2}
    md5s = []
    for workers in (1, 2):
        params = write_params(tmp_path / f"w{workers}", {**base, "collect.workers": workers})
        out = tmp_path / f"w{workers}" / "raw"
        proc = _run_stage(params, out, stage_env)
        assert proc.returncode == 0, proc.stderr
        md5s.append({p.name: hashlib.md5(p.read_bytes()).hexdigest() for p in sorted(out.iterdir())})
    assert sorted(md5s[0]) == ["collect.json"] + [f"episode_{k:06d}.{ext}" for k in range(2) for ext in ("mcap", "state.npz")]
    assert md5s[0] == md5s[1]
