"""Scripted data collection (paper §III-C, "Data Collection") into raw MCAP logs.

Per episode, with probability ``p_left``/``p_right``/``p_both`` (0.25, 0.25,
0.15) a new pose is sampled for the left, right or both grippers inside the
safe workspace; with ``p_inversion`` (0.2; the paper's 0.1 left test pools of one bow sign) a predetermined semi-random
sequence inverts the DLO's curvature; with ``p_stretch`` (0.15) both grippers
go to the stretch limit (``rig.max_gripper_distance_m``, at most 3 mm less)
with small yaws, which ends as straight as the rig can make the rope (the
balanced test classes need straight goals; a 0.55 m rope at 0.545 m still
sags >= 3 cm). An episode's later targets are sent on the ``target_period_s``
grid from its start (the policy period), so that its recorded commands replay
exactly at the policy rate (the ``replay`` reference); so does its end. Every target passes the command layer
(:mod:`pipeline.rig.command`), as every evaluated action does, and the rig's
rate-limited motion law (:mod:`pipeline.rig.control`). Targets are rejected
unless the grippers stay between ``min_gripper_distance_m`` and the stretch
limit apart and the DLO's largest possible bow stays inside the camera's field
of view. The episode ends ``settle_s`` after the motion completes, on the
``target_period_s`` grid (the next point at or after): its final shape is the
goal, and the from_source protocol holds it exactly the episode's duration.
(The soft rope keeps creeping about 1 mm per 0.5 s on the table after a
motion, MuJoCo's soft contacts: docs/rig.md.)

Sessions. The episodes 0..n-1 are split into ``sessions`` contiguous blocks
(``np.array_split`` sizes), like days at a real rig. Each session starts
from the rig's start (:meth:`pipeline.rig.robot.SimRig.reset_start`: the
DLO straight, the grippers at the stretch limit, settled; clock at 0), the
same start the test protocols use; inside a session there is no reset between episodes: episode k+1 starts
where k ended. Episode k's RNG is ``default_rng([seed, k])`` whatever the
session split or the number of processes, and the sessions are recorded in
up to ``workers`` processes (:mod:`pipeline.collect.sessions`; ``spawn``: a
MuJoCo/OSMesa context is never forked); the files do not depend on
``workers``. With ``sessions: 1`` the whole collection is one chain. Every
episode's start event carries ``"session": s`` and the file's ``rig``
metadata ``"session": "s"`` (:mod:`pipeline.rawlog.contract`): that is how ingest,
tracking and augmentation know where a chain starts.

Camera. Every ``logs.camera_rate_hz`` tick an episode renders and logs the
camera topics; rendering is about 3/4 of collection's time. ``camera:
false`` logs everything else (poses, commands, the ground-truth centreline,
events) and no camera topic: for ``track.source: ground_truth`` with
``ingest.require_camera: false`` (the data-scale profile,
``profiles/data_curve.yaml``). The physics and the sampled targets do not
depend on it.

Output: ``<out>/episode_XXXXXX.mcap`` (one episode per file, the topic
contract of :mod:`pipeline.rawlog.contract`), ``episode_XXXXXX.state.npz`` (the rig's snapshot at the
episode's end, :func:`pipeline.rig.robot.save_snapshot`: for resuming, and the recorded start
of episode k + 1 that the ``from_source`` protocol holds its goal from) and ``collect.json`` (summary,
with ``sessions``: each session's first and last episode, and each episode's
``session``). Only the calling process writes ``collect.json``; workers
report every finished episode through a queue, as it finishes. A rerun with
the same config resumes each session after its own last finished episode
(episode and state file present) if that episode is still in the same
session with the same first episode (more episodes, or another number of
sessions, move the boundaries); any other changed config restarts cleanly. A
failing session stops the others after their current episode and is one
:class:`CollectError` naming the material, session and episode; what
finished is kept in ``collect.json``.
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.collect.sessions import CollectError, Session, failure_message, plan_sessions, record_in_workers
from pipeline.core.config import MAX_SEED, check, check_range, to_dict
from pipeline.core.digests import config_and_code_digest
from pipeline.core.errors import DataError
from pipeline.core.files import atomic_write_json
from pipeline.core.progress import progress_bar
from pipeline.core.shape import signed_bow
from pipeline.rawlog.contract import LogConfig, LogWriter
from pipeline.rig.robot import RigConfig, SimRig, load_snapshot, save_snapshot
from pipeline.rig.sim import SimConfig

MODES = ("left", "right", "both", "inversion", "stretch")
STRETCH_SLACK_M = 0.003  # a stretch episode ends this much below the stretch limit at most


@dataclass(frozen=True)
class CollectConfig:
    n_episodes: int = 170  # 90 train + 40 validation + 40 held-out test (paper preset: 1080)
    seed: int = 0
    sessions: int = 2  # independent chains, each from a fresh (straight) rig, episodes split in contiguous blocks
    workers: int = 2  # processes recording sessions in parallel; the output does not depend on it
    p_left: float = 0.25
    p_right: float = 0.25
    p_both: float = 0.15
    p_inversion: float = 0.2
    p_stretch: float = 0.15
    settle_s: float = 1.0  # after the last motion, up to the next target_period_s grid point
    target_period_s: float = 0.5  # an episode's later targets and its end lie on this grid (the policy period: replayable)
    max_motion_s: float = 30.0
    min_gripper_distance_m: float = 0.25
    fov_margin_m: float = 0.03
    camera: bool = True  # render and log the camera topics; false: ground truth only (track.source: ground_truth)
    progress: bool = True

    def validate(self, prefix: str) -> None:
        # Upper bounds: a count sizes arrays and processes (n_episodes 1e12 asked numpy for 7.28 TiB).
        check_range(self.n_episodes, f"{prefix}.n_episodes", lo=0, hi=100_000)  # paper: 1080
        check_range(self.seed, f"{prefix}.seed", lo=0, hi=MAX_SEED)
        check_range(self.sessions, f"{prefix}.sessions", lo=1, hi=10_000)
        check_range(self.workers, f"{prefix}.workers", lo=1, hi=256)
        names = [f"p_{m}" for m in MODES]
        for name in names:
            check_range(getattr(self, name), f"{prefix}.{name}", lo=0.0, hi=1.0)
        total = sum(getattr(self, n) for n in names)
        terms = " + ".join(f"{getattr(self, n):g}" for n in names)
        check(
            abs(total - 1.0) < 1e-6,
            f"{prefix}.{'/'.join(names)}",
            f"mode probabilities must sum to 1, got {terms} = {total:g}",
        )
        check_range(self.settle_s, f"{prefix}.settle_s", lo=0.0, hi=600.0)
        check_range(self.target_period_s, f"{prefix}.target_period_s", lo=0.0, hi=60.0)
        check_range(self.max_motion_s, f"{prefix}.max_motion_s", lo=0.5, hi=3600.0)
        check_range(self.min_gripper_distance_m, f"{prefix}.min_gripper_distance_m", lo=0.0)
        check_range(self.fov_margin_m, f"{prefix}.fov_margin_m", lo=0.0)


def check_against_sim(cfg: CollectConfig, sim_cfg: SimConfig, rig_cfg: RigConfig, log_cfg: LogConfig) -> None:
    """Cross-section checks that need more than one params section."""
    check(
        rig_cfg.max_gripper_distance_m <= sim_cfg.length_m,
        "rig.max_gripper_distance_m",
        f"{rig_cfg.max_gripper_distance_m} m would overstretch the {sim_cfg.length_m} m DLO",
    )
    check(
        cfg.min_gripper_distance_m < rig_cfg.max_gripper_distance_m - STRETCH_SLACK_M,
        "collect.min_gripper_distance_m",
        f"{cfg.min_gripper_distance_m} m leaves no room below rig.max_gripper_distance_m {rig_cfg.max_gripper_distance_m} m",
    )
    # SimRig checks this too, but only once the output folder has been prepared.
    steps = 1.0 / (rig_cfg.control.rate_hz * sim_cfg.timestep_s)
    check(abs(steps - round(steps)) < 1e-6, "rig.control.rate_hz", f"not a whole number of {sim_cfg.timestep_s} s physics steps")
    steps = 1.0 / (log_cfg.rate_hz * sim_cfg.timestep_s)
    check(abs(steps - round(steps)) < 1e-6, "logs.rate_hz", f"not a whole number of {sim_cfg.timestep_s} s physics steps")
    ticks = cfg.target_period_s * log_cfg.rate_hz
    check(abs(ticks - round(ticks)) < 1e-6, "collect.target_period_s", f"not a whole number of {log_cfg.rate_hz} Hz log ticks")
    ratio = log_cfg.rate_hz / log_cfg.camera_rate_hz
    check(abs(ratio - round(ratio)) < 1e-6, "logs.camera_rate_hz", "must divide logs.rate_hz")


def fov_bounds(sim_cfg: SimConfig) -> tuple[tuple[float, float], tuple[float, float]]:
    """Table-plane x and y ranges seen by the camera."""
    cam = sim_cfg.camera
    half_v = cam.position[2] * math.tan(math.radians(cam.fovy_deg) / 2)
    half_h = half_v * cam.width / cam.height
    # Image vertical is world x, horizontal is world y.
    return (cam.position[0] - half_v, cam.position[0] + half_v), (cam.position[1] - half_h, cam.position[1] + half_h)


def max_bow_m(chord_m: float, length_m: float) -> float:
    """Bow height of a parabolic arc of arc length L over chord c: L ~ c + 8h^2/(3c)."""
    return math.sqrt(max(0.0, 3.0 * chord_m * (length_m - chord_m) / 8.0))


def feasible(left: np.ndarray, right: np.ndarray, cfg: CollectConfig, sim_cfg: SimConfig, rig_cfg: RigConfig) -> bool:
    d = float(np.linalg.norm(left[:2] - right[:2]))
    if not cfg.min_gripper_distance_m <= d <= rig_cfg.max_gripper_distance_m:
        return False
    (x0, x1), (y0, y1) = fov_bounds(sim_cfg)
    m = cfg.fov_margin_m
    h = max_bow_m(d, sim_cfg.length_m)
    mid = 0.5 * (left[:2] + right[:2])
    if mid[0] - h < x0 + m or mid[0] + h > x1 - m:
        return False
    return all(y0 + m <= p[1] <= y1 - m for p in (left, right))


def sample_mode(rng: np.random.Generator, cfg: CollectConfig) -> str:
    p = np.array([getattr(cfg, f"p_{m}") for m in MODES])
    return str(MODES[int(rng.choice(len(MODES), p=p / p.sum()))])


def sample_targets(
    rng: np.random.Generator,
    mode: str,
    left: np.ndarray,
    right: np.ndarray,
    bow_m: float,
    cfg: CollectConfig,
    sim_cfg: SimConfig,
    rig_cfg: RigConfig,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Waypoints (left, right) of one episode."""
    ws = rig_cfg.workspace
    if mode == "inversion":
        return inversion_sequence(rng, bow_m, cfg, sim_cfg, rig_cfg)
    if mode == "stretch":
        return stretch_targets(rng, cfg, sim_cfg, rig_cfg)
    for _ in range(1000):
        new_l = rng.uniform(*ws.pose_bounds("left")) if mode in ("left", "both") else left
        new_r = rng.uniform(*ws.pose_bounds("right")) if mode in ("right", "both") else right
        if feasible(new_l, new_r, cfg, sim_cfg, rig_cfg):
            return [(np.asarray(new_l), np.asarray(new_r))]
    # The fixed gripper can leave no feasible pose for the other: move both.
    return sample_targets(rng, "both", left, right, bow_m, cfg, sim_cfg, rig_cfg)


def stretch_targets(
    rng: np.random.Generator, cfg: CollectConfig, sim_cfg: SimConfig, rig_cfg: RigConfig
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Both grippers to the stretch limit (within ``STRETCH_SLACK_M``), small yaws, a random place."""
    ws, limit = rig_cfg.workspace, rig_cfg.max_gripper_distance_m
    for _ in range(1000):
        d = limit - rng.uniform(0.0, STRETCH_SLACK_M)
        mid = np.array([rng.uniform(0.38, 0.55), rng.uniform(-0.02, 0.02)])
        angle = rng.uniform(-0.1, 0.1)  # of the chord from the y axis
        half = 0.5 * d * np.array([-np.sin(angle), np.cos(angle)])
        new_l = np.array([*(mid + half), rng.uniform(-0.15, 0.15)])
        new_r = np.array([*(mid - half), rng.uniform(-0.15, 0.15)])
        if np.array_equal(ws.clip_pose(new_l, "left"), new_l) and np.array_equal(ws.clip_pose(new_r, "right"), new_r):
            if feasible(new_l, new_r, cfg, sim_cfg, rig_cfg):
                return [(new_l, new_r)]
    raise CollectError("stretch episode: no feasible pose at the stretch limit (workspace, field of view)")


def inversion_sequence(
    rng: np.random.Generator, bow_m: float, cfg: CollectConfig, sim_cfg: SimConfig, rig_cfg: RigConfig
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The predetermined semi-random curvature inversion.

    1. Stretch the DLO almost straight (grippers ``max_gripper_distance_m``
       apart) with both grippers yawed towards the *opposite* side of the
       current bow: the clamped end tangents now prefer the new side;
    2. compress it with the same yaw, so that it buckles to the new side.

    Amplitudes (x, compression, yaw) are random. Sweeping the grippers across
    the bow instead works for a soft rope but not for a stiff cord; stretching
    first works for both (measured with ``inversion_success`` in collect.json).
    """
    ws = rig_cfg.workspace
    side = -np.sign(bow_m) if abs(bow_m) > 0.01 else rng.choice([-1.0, 1.0])
    xm = rng.uniform(0.42, 0.5)
    half = 0.5 * min(rig_cfg.max_gripper_distance_m, sim_cfg.length_m) - rng.uniform(0.0, 0.002)
    yaw = rng.uniform(0.55, 0.78)
    stretch_l = ws.clip_pose(np.array([xm, half, side * yaw]), "left")
    stretch_r = ws.clip_pose(np.array([xm, -half, -side * yaw]), "right")
    comp_l, comp_r = stretch_l, stretch_r
    for _ in range(1000):
        y = rng.uniform(0.13, 0.2)
        x = xm + rng.uniform(-0.02, 0.02)
        comp_l = ws.clip_pose(np.array([x, y, side * yaw]), "left")
        comp_r = ws.clip_pose(np.array([x, -y, -side * yaw]), "right")
        if feasible(comp_l, comp_r, cfg, sim_cfg, rig_cfg):
            break
    return [(stretch_l, stretch_r), (comp_l, comp_r)]


# Modules whose code shapes the recorded messages: a resume after any of them
# changed would mix two versions of the data, so the digest covers them too.
_RECORDING_MODULES = (
    "rig/sim.py",
    "rig/control.py",
    "rig/robot.py",
    "rig/command.py",
    "collect/collection.py",
    "collect/sessions.py",
    "rawlog/contract.py",
    "rawlog/ros2_msgdefs.json",
)


def recording_code() -> list[Path]:
    """The files of :data:`_RECORDING_MODULES`: with the configs, what ``collect.json``'s ``config_digest`` covers."""
    here = Path(__file__).parents[1]  # pipeline/
    return [here / name for name in _RECORDING_MODULES]


def episode_file(out_dir: Path, k: int) -> Path:
    return Path(out_dir) / f"episode_{k:06d}.mcap"


def _state_file(out_dir: Path, k: int) -> Path:
    return Path(out_dir) / f"episode_{k:06d}.state.npz"


_EPISODE_NAME = re.compile(r"episode_(\d{6})\.")


@dataclass
class EpisodeRecord:
    episode: int
    session: int
    mode: str
    duration_s: float
    n_targets: int
    bow_start_m: float
    bow_end_m: float


class EpisodeRecorder:
    """Runs one episode on the rig, logging the topic contract at fixed rates."""

    def __init__(
        self, rig: SimRig, sim_cfg: SimConfig, log_cfg: LogConfig, rng: np.random.Generator, camera: bool = True
    ) -> None:
        self.rig, self.sim_cfg, self.log_cfg, self.rng, self.camera = rig, sim_cfg, log_cfg, rng, camera
        self.steps_per_log = int(round(1.0 / (log_cfg.rate_hz * sim_cfg.timestep_s)))
        self.logs_per_camera = int(round(log_cfg.rate_hz / log_cfg.camera_rate_hz))
        self.K = sim_cfg.camera.intrinsics()
        self.tick = 0

    def log_tick(self, writer: LogWriter) -> None:
        rig, topics = self.rig, self.log_cfg.topics
        t_ns = rig.time_ns()
        left, right = rig.measured_poses()
        dl, dr = rig.desired_poses()
        z = self.sim_cfg.diameter_m / 2
        writer.write_pose(topics.left_pose, t_ns, left, z)
        writer.write_pose(topics.right_pose, t_ns, right, z)
        writer.write_pose(topics.left_cmd, t_ns, dl, z)
        writer.write_pose(topics.right_cmd, t_ns, dr, z)
        writer.write_centreline(t_ns, rig.sim.centreline())
        # Camera ticks are counted from the episode's start, so that every frame
        # of the 10 Hz episode grid has an image taken at its own instant.
        tick, self.tick = self.tick, self.tick + 1
        if self.camera and tick % self.logs_per_camera == 0:
            rgb, depth = rig.sim.render_rgbd()
            noise = self.sim_cfg.camera.depth_noise_m
            if noise > 0:
                depth = depth + self.rng.normal(0.0, noise, depth.shape).astype(np.float32)
            depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
            ok, jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.sim_cfg.camera.jpeg_quality])
            assert ok
            writer.write_camera(t_ns, jpeg.tobytes(), depth_mm, self.K)

    @property
    def tick_s(self) -> float:
        return self.steps_per_log * self.sim_cfg.timestep_s

    def run_motion(self, writer: LogWriter, max_s: float, t0_ns: int, period_s: float, min_s: float = 0.0) -> None:
        """Log ticks until the motion is done, at least ``min_s`` has passed and the tick lies on the
        ``period_s`` grid from ``t0_ns`` (any tick when 0), or ``max_s`` has passed. The tick it
        stops on is not logged: the caller sends the next target first, so that the frame at a
        command's instant carries it (as the first frame does), the rule a replay of the recorded
        commands at the policy rate follows."""
        period = max(1, int(round(period_s / self.tick_s)))
        n_min = int(math.ceil(min_s / self.tick_s - 1e-9))
        for j in range(1, max(1, int(math.ceil(max_s / self.tick_s - 1e-9))) + 1):
            self.rig.advance(self.steps_per_log)
            on_grid = round((self.rig.time_ns() - t0_ns) / (self.tick_s * 1e9)) % period == 0
            if (j >= n_min and self.rig.motion_done() and on_grid) or j * self.tick_s >= max_s - 1e-9:
                return
            self.log_tick(writer)


@dataclass(frozen=True)
class _SessionJob:
    """What a worker needs to record (the rest of) one session."""

    sim_cfg: SimConfig
    rig_cfg: RigConfig
    log_cfg: LogConfig
    cfg: CollectConfig
    material: str
    out_dir: Path
    session: Session
    start: int  # first episode to record; > session.first resumes from the state file of start - 1


def _restore(rig: SimRig, path: Path) -> None:
    """Put ``rig`` in the state saved at the end of an episode (its clock continues)."""
    try:
        rig.restore(load_snapshot(path), zero_clock=False)
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"cannot resume from {path} ({exc}); delete it to record that episode again") from exc


def _record_session(job: _SessionJob, report: Callable[[EpisodeRecord], None], stop: Callable[[], bool]) -> None:
    """Record episodes ``job.start``..``last`` of one session on its own rig; ``report`` gets each finished one.

    Any failure is a :class:`CollectError` naming the session and the episode being recorded.
    """
    s, k = job.session, job.start
    try:
        rig = SimRig(job.sim_cfg, job.rig_cfg, job.material)
        try:
            if job.start > s.first:
                _restore(rig, _state_file(job.out_dir, job.start - 1))
            else:
                rig.reset_start()
            for k in range(job.start, s.last + 1):
                if stop():
                    return
                report(run_episode(rig, job.sim_cfg, job.rig_cfg, job.log_cfg, job.cfg, job.material, k, job.out_dir, s.index))
        finally:
            rig.sim.close()
    except Exception as exc:
        raise CollectError(failure_message(job.material, s.index, k, f"{type(exc).__name__}: {exc}")) from exc


def _done_episodes(out_dir: Path, manifest_path: Path, digest: str, plan: list[Session]) -> dict[int, dict]:
    """The finished episodes of a previous run that this one keeps: per session, the prefix of
    episodes recorded in the same session (same index, same first episode) with both files present."""
    if not manifest_path.exists():
        return {}
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("config_digest") != digest:
        return {}
    old = {r["episode"]: r for r in manifest.get("episodes", [])}
    old_first = {d["session"]: d["first_episode"] for d in manifest.get("sessions", [])}
    done: dict[int, dict] = {}
    for s in plan:
        if old_first.get(s.index) != s.first:
            continue
        for k in range(s.first, s.last + 1):
            rec = old.get(k)
            if rec is None or rec.get("session") != s.index:
                break
            if not (episode_file(out_dir, k).exists() and _state_file(out_dir, k).exists()):
                break
            done[k] = rec
    return done


def collect(
    sim_cfg: SimConfig,
    rig_cfg: RigConfig,
    log_cfg: LogConfig,
    cfg: CollectConfig,
    material: str,
    out_dir: Path,
    on_episode: Callable[[EpisodeRecord], None] | None = None,
) -> dict:
    """Collect ``cfg.n_episodes`` episodes in ``cfg.sessions`` sessions into ``out_dir``, resuming if possible.

    ``on_episode`` is called in this process for every episode as it finishes (sessions
    recorded in parallel report in the order they finish).
    """
    check_against_sim(cfg, sim_cfg, rig_cfg, log_cfg)
    sim_cfg.material(material)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # Not in the digest: progress and workers never change a file; n_episodes and sessions move the
    # session boundaries, which _done_episodes checks per episode (same session, same first episode).
    digest = config_and_code_digest(
        [
            sim_cfg,
            rig_cfg,
            log_cfg,
            {**to_dict(cfg), "n_episodes": None, "sessions": None, "progress": None, "workers": None},
            material,
        ],
        recording_code(),
    )
    manifest_path = out_dir / "collect.json"
    plan = plan_sessions(cfg.n_episodes, cfg.sessions)
    for partial in out_dir.glob("*.partial"):
        partial.unlink()  # an interrupted episode; it is recollected identically
    done = _done_episodes(out_dir, manifest_path, digest, plan)
    for old in out_dir.glob("episode_*"):
        m = _EPISODE_NAME.match(old.name)
        if m is None or int(m.group(1)) not in done or old.name.endswith(".tmp.npz"):
            old.unlink()
    records: dict[int, dict] = dict(done)

    def write_manifest() -> None:
        finished = [records[k] for k in sorted(records)]
        durations = np.array([r["duration_s"] for r in finished]) if finished else np.zeros(0)
        modes = {m: sum(r["mode"] == m for r in finished) for m in MODES}
        inv = [r for r in finished if r["mode"] == "inversion"]
        inverted = sum(np.sign(r["bow_start_m"]) != np.sign(r["bow_end_m"]) and abs(r["bow_end_m"]) > 0.01 for r in inv)
        atomic_write_json(
            manifest_path,
            {
                "material": material,
                "config_digest": digest,
                "n_episodes": len(finished),
                "episode_duration_s": {
                    "mean": float(durations.mean()) if finished else None,
                    "std": float(durations.std()) if finished else None,
                    "min": float(durations.min()) if finished else None,
                    "max": float(durations.max()) if finished else None,
                },
                "mode_counts": modes,
                "inversion_success": (inverted / len(inv)) if inv else None,
                "sessions": [s.as_dict() for s in plan],
                "episodes": finished,
            },
        )

    jobs = []
    for s in plan:
        start = s.first
        while start <= s.last and start in done:
            start += 1
        if start <= s.last:
            jobs.append(_SessionJob(sim_cfg, rig_cfg, log_cfg, cfg, material, out_dir, s, start))
    progress = progress_bar(
        cfg.n_episodes, f"collect {material}", "ep", initial=len(done), enabled=None if cfg.progress else False
    )

    def on_record(rec: EpisodeRecord) -> None:
        records[rec.episode] = rec.__dict__
        write_manifest()
        if on_episode is not None:
            on_episode(rec)
        progress.update(1)

    t_wall = time.perf_counter()
    n_workers = min(cfg.workers, len(jobs))
    try:
        write_manifest()
        if n_workers > 1:
            record_in_workers(_record_session, jobs, n_workers, material, on_record)
        else:
            for job in jobs:
                _record_session(job, on_record, lambda: False)
    finally:
        progress.close()
    write_manifest()
    summary = json.loads(manifest_path.read_text())
    summary["wall_s"] = time.perf_counter() - t_wall
    summary["resumed_from"] = len(done)
    return summary


def run_episode(
    rig: SimRig,
    sim_cfg: SimConfig,
    rig_cfg: RigConfig,
    log_cfg: LogConfig,
    cfg: CollectConfig,
    material: str,
    k: int,
    out_dir: Path,
    session: int = 0,
) -> EpisodeRecord:
    """One episode of ``session`` into its own MCAP file (``.partial`` until complete)."""
    rng = np.random.default_rng([cfg.seed, k])
    recorder = EpisodeRecorder(rig, sim_cfg, log_cfg, rng, cfg.camera)
    mode = sample_mode(rng, cfg)
    left, right = rig.measured_poses()
    bow_start = signed_bow(rig.sim.shape())
    targets = sample_targets(rng, mode, left, right, bow_start, cfg, sim_cfg, rig_cfg)
    path = episode_file(out_dir, k)
    t0, t0_ns = rig.time_s, rig.time_ns()
    with LogWriter(path, log_cfg) as writer:
        writer._writer.add_metadata("rig", {"source": "sim", "material": material, "episode": str(k), "session": str(session)})
        t_ns = rig.time_ns()
        rot, trans = sim_cfg.camera.optical_pose()
        writer.write_tf_static(t_ns, rot, trans)
        writer.write_event(t_ns, {"type": "start", "episode": k, "mode": mode, "session": session})
        for i, (tl, tr) in enumerate(targets):
            rig.send_desired(tl, tr)
            dl, dr = rig.desired_poses()
            writer.write_event(rig.time_ns(), {"type": "target", "episode": k, "left": dl.tolist(), "right": dr.tolist()})
            recorder.log_tick(writer)  # the frame at a command's instant carries it
            recorder.run_motion(writer, cfg.max_motion_s, t0_ns, cfg.target_period_s if i + 1 < len(targets) else 0.0)
        recorder.log_tick(writer)  # the motion's end
        recorder.run_motion(writer, cfg.settle_s + cfg.target_period_s, t0_ns, cfg.target_period_s, min_s=cfg.settle_s)
        recorder.log_tick(writer)  # the episode's end, on the grid
        writer.write_event(rig.time_ns(), {"type": "end", "episode": k})
        writer.commit()
    save_snapshot(_state_file(out_dir, k), rig.snapshot())
    return EpisodeRecord(k, session, mode, rig.time_s - t0, len(targets), bow_start, signed_bow(rig.sim.shape()))
