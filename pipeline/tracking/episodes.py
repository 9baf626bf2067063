"""Stage logic of ``track@<material>``: ingested episodes -> tracked episodes.

Reads ``processed/<material>/episodes`` (:data:`RAW_EPISODE_SCHEMA`), runs the
tracking chain (:class:`~pipeline.tracking.tracker.OnlineTracker`, then
:func:`~pipeline.tracking.postprocess.postprocess`) on every camera frame (or
takes the sim's ground truth with ``track.source: ground_truth``) and writes
``processed/<material>/tracked`` (:data:`TRACKED_EPISODE_SCHEMA`): the 18x2
state on every 10 Hz frame, the episode's goal (its final tracked shape) and a
per-frame quality flag, plus ``meta/info.json`` (split carried over) and
``quality.json`` (episodes skipped and why, frame quality counts).

Tracking is temporal across each session, as on the robot: the lattice is
initialised straight at the first frame of every session (a session starts
with the rope straight, :mod:`pipeline.rawlog.contract`) and carried from episode to
episode inside it, since there is no reset between them. The episodes are
first split by session (``session`` of each episode in ``meta/info.json``;
none there: one session), so that no block spans a session's start; with
``track.workers`` > the number of sessions, sessions are split further into
contiguous sub-blocks. Blocks run in up to ``track.workers`` processes; a
sub-block that does not start its session starts with a re-initialisation
from the observed cloud (flagged REINIT), exactly the tracker's loss-recovery
path. The tracked ``meta/info.json`` keeps each kept episode's entry
(session included) and the ``sessions`` runs of the kept episodes.

Params: ``track`` (:class:`~pipeline.tracking.config.TrackConfig`) and
``tracker`` (:class:`~pipeline.tracking.config.TrackerConfig`).
"""

from __future__ import annotations

import multiprocessing
import queue
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.core.errors import DataError
from pipeline.core.files import atomic_write_json, staged_dir
from pipeline.core.progress import progress_bar
from pipeline.core.shape import N_POINTS
from pipeline.dataset.episodes import (
    RAW_EPISODE_SCHEMA,
    TRACK_FILLED,
    TRACK_LOST,
    TRACK_OK,
    TRACK_REINIT,
    TRACKED_EPISODE_SCHEMA,
    SchemaError,
    column_array,
    episode_path,
    episode_sessions,
    fixed_list,
    list_episodes,
    read_info,
    read_table,
    session_runs,
    write_table,
)
from pipeline.tracking.config import CameraModel, TrackConfig, TrackerConfig
from pipeline.tracking.perception import Frame, decode_frame
from pipeline.tracking.postprocess import postprocess, tracking_errors
from pipeline.tracking.tracker import OnlineTracker, track_frames

QUALITY_NAMES = {TRACK_OK: "ok", TRACK_FILLED: "filled", TRACK_REINIT: "reinit", TRACK_LOST: "lost"}


def camera_from_info(info: dict[str, Any], source: Path) -> tuple[CameraModel, int, int]:
    """(camera model, width, height) from an ingested ``meta/info.json``; errors name what the logs lack."""
    cam = info.get("camera") or {}
    missing = [k for k in ("K", "R", "t", "width", "height") if cam.get(k) is None]
    if missing:
        what = "camera_info" if "K" in missing else "tf_static (camera pose)"
        raise DataError(f"{source}/meta/info.json: camera calibration missing ({', '.join(missing)}); the logs lack {what}")
    model = CameraModel(
        np.array(cam["K"], dtype=np.float64), np.array(cam["R"], dtype=np.float64), np.array(cam["t"], dtype=np.float64)
    )
    return model, int(cam["width"]), int(cam["height"])


def episode_frames(table: pa.Table, width: int, height: int, where: str) -> Iterator[Frame | None]:
    """Decoded frames of a raw episode table, one at a time; None where the recording has no image."""
    colors = table.column("color_jpeg").to_pylist()
    depths = table.column("depth_mm").to_pylist()
    for k, (color, depth) in enumerate(zip(colors, depths, strict=True)):
        yield None if color is None or depth is None else decode_frame(color, depth, width, height, f"{where} frame {k}")


def track_episode(
    tracker: OnlineTracker, frames: Iterable[Frame | None], left_poses: np.ndarray, right_poses: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Track one episode and post-process it: (shapes (T, n_points, 2), quality (T,) int8)."""
    results = track_frames(tracker, frames, left_poses, right_poses)
    if not results:
        return np.zeros((0, tracker.cfg.n_points, 2)), np.zeros(0, np.int8)
    shapes = np.stack([r.shape for r in results])
    return postprocess(shapes, np.array([r.status for r in results], np.int8), tracker.cfg)


@dataclass
class EpisodeTrack:
    episode: int
    shapes: np.ndarray  # (T, 18, 2)
    quality: np.ndarray  # (T,) int8
    seconds: float  # tracking wall time


def _track_block(args: tuple[list[str], dict[str, Any], TrackerConfig, str, bool, Any]) -> list[EpisodeTrack]:
    """Track a contiguous block of episodes of one session with one carried tracker.

    ``starts_session``: the block's first frame is the session's straight start (else the
    tracker re-initialises from the cloud); ``done`` (a queue or None) gets one item per
    finished episode, for the progress bar.
    """
    paths, info, cfg, material, starts_session, done = args
    camera, width, height = camera_from_info(info, Path(paths[0]).parent.parent)
    tracker = OnlineTracker(cfg, material, camera)
    out: list[EpisodeTrack] = []
    for i, p in enumerate(paths):
        table = read_table(Path(p), RAW_EPISODE_SCHEMA)
        left = column_array(table, "pose_left")
        right = column_array(table, "pose_right")
        ep = int(table.column("episode_index")[0].as_py())
        if i == 0:
            tracker.reset(left[0], right[0])
            if not starts_session:
                tracker.request_reinit()
        t0 = time.perf_counter()
        shapes, quality = track_episode(tracker, episode_frames(table, width, height, p), left, right)
        out.append(EpisodeTrack(ep, shapes, quality, time.perf_counter() - t0))
        if done is not None:
            done.put(1)
    return out


def _ground_truth(paths: list[Path]) -> list[EpisodeTrack]:
    out = []
    for p in paths:
        table = read_table(p, RAW_EPISODE_SCHEMA)
        if table.column("gt_shape").null_count:
            raise DataError(
                f"{p}: track.source is ground_truth but gt_shape has {table.column('gt_shape').null_count} null frames (not a sim log?)"
            )
        gt = column_array(table, "gt_shape").reshape(-1, N_POINTS, 2)
        out.append(EpisodeTrack(int(table.column("episode_index")[0].as_py()), gt, np.zeros(len(gt), np.int8), 0.0))
    return out


def _track_all(
    paths: list[Path], info: dict[str, Any], cfg: TrackConfig, tracker_cfg: TrackerConfig, material: str
) -> list[EpisodeTrack]:
    """Every episode's track, in episode order: copied ground truth, or camera tracking in worker blocks."""
    if cfg.source == "ground_truth":
        return _ground_truth(paths)
    tracker_cfg.hsv_for(material)
    sessions = episode_sessions(info)
    blocks = plan_blocks([sessions.get(_index_of(p), 0) for p in paths], cfg.workers)
    jobs = [([str(paths[i]) for i in b], starts) for b, starts in blocks]
    with progress_bar(len(paths), f"track {material}", "ep") as bar:
        n_workers = min(cfg.workers, len(jobs))
        if n_workers == 1:
            sink = _BarSink(bar)
            return [r for b, starts in jobs for r in _track_block((b, info, tracker_cfg, material, starts, sink))]
        return _track_blocks_in_workers(jobs, info, tracker_cfg, material, bar, n_workers)


def _index_of(path: Path) -> int:
    return int(Path(path).stem.split("_")[1])


def plan_blocks(sessions: list[int], workers: int) -> list[tuple[list[int], bool]]:
    """Tracking blocks of the episodes 0..n-1 (positions in episode order) whose sessions are ``sessions``.

    Each block is ``(positions, starts_session)``: blocks never span a session boundary (a
    change of session between consecutive episodes); while there are fewer blocks than
    ``workers`` (and episodes to split), the block with the most episodes per piece is split
    into contiguous sub-blocks. Only a session's first block starts from the straight rope.
    """
    runs: list[list[int]] = []
    for i, s in enumerate(sessions):
        if runs and sessions[runs[-1][-1]] == s:
            runs[-1].append(i)
        else:
            runs.append([i])
    pieces = [1] * len(runs)
    while sum(pieces) < min(workers, len(sessions)):
        j = max(range(len(runs)), key=lambda r: (len(runs[r]) / pieces[r], -r))
        pieces[j] += 1
    return [
        ([int(i) for i in sub], k == 0)
        for run, n in zip(runs, pieces, strict=True)
        for k, sub in enumerate(np.array_split(np.array(run), n))
    ]


class _BarSink:
    """Queue-like ``put`` that advances a bar: the in-process block's progress sink."""

    def __init__(self, bar: Any):
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def _track_blocks_in_workers(
    blocks: list[tuple[list[str], bool]],
    info: dict[str, Any],
    tracker_cfg: TrackerConfig,
    material: str,
    bar: Any,
    n_workers: int,
) -> list[EpisodeTrack]:
    """The blocks in ``n_workers`` processes; the workers report each finished episode through a queue."""
    with multiprocessing.Manager() as manager:
        done = manager.Queue()
        jobs = [(b, info, tracker_cfg, material, starts, done) for b, starts in blocks]
        with ProcessPoolExecutor(n_workers) as pool:
            futures = [pool.submit(_track_block, job) for job in jobs]
            while not all(f.done() for f in futures):
                try:
                    done.get(timeout=0.2)
                    bar.update(1)
                except queue.Empty:
                    pass
            while not done.empty():  # the last episodes' reports can arrive after their block returned
                bar.update(done.get())
            return [r for f in futures for r in f.result()]


def tracked_table(raw: pa.Table, shapes: np.ndarray, quality: np.ndarray) -> pa.Table:
    """The :data:`TRACKED_EPISODE_SCHEMA` table of a raw episode and its tracked shapes."""
    n = raw.num_rows
    flat = shapes.reshape(n, -1)
    goal = np.repeat(flat[-1:], n, axis=0)
    return pa.table(
        {
            **{
                name: raw.column(name)
                for name in ("episode_index", "frame_index", "timestamp", "pose_left", "pose_right", "cmd_left", "cmd_right")
            },
            "shape": fixed_list(flat, flat.shape[1]),
            "goal": fixed_list(goal, flat.shape[1]),
            "track_quality": pa.array(quality.astype(np.int8), type=pa.int8()),
            "gt_shape": raw.column("gt_shape"),
        },
        schema=TRACKED_EPISODE_SCHEMA,
    )


def _skip_reason(quality: np.ndarray, cfg: TrackConfig) -> str | None:
    """Why an episode's track cannot be kept, or None."""
    if len(quality) == 0:
        return "episode has no frames"
    lost = float(np.mean(quality == TRACK_LOST))
    if lost > cfg.max_lost_fraction:
        return f"DLO not found in {lost:.0%} of frames (> track.max_lost_fraction={cfg.max_lost_fraction})"
    if quality[-1] == TRACK_LOST:
        return "DLO not found on the final frame: no goal shape"
    return None


def track_dataset(
    episodes_dir: Path, out_dir: Path, cfg: TrackConfig, tracker_cfg: TrackerConfig, material: str
) -> dict[str, Any]:
    """Track every ingested episode into ``out_dir``; returns metrics, kept and skipped episodes, wall time."""
    episodes_dir, out_dir = Path(episodes_dir), Path(out_dir)
    paths = list_episodes(episodes_dir)
    if not paths:
        raise DataError(f"{episodes_dir}: no episode_*.parquet files (run ingest first)")
    info = read_info(episodes_dir.parent)
    t_wall = time.perf_counter()
    try:
        results = _track_all(paths, info, cfg, tracker_cfg, material)
    except SchemaError as exc:
        raise DataError(str(exc)) from exc
    track_wall = time.perf_counter() - t_wall

    with staged_dir(out_dir) as staging:
        return _write_tracked(results, paths, info, staging, cfg, material, episodes_dir, t_wall, track_wall)


def _write_tracked(
    results: list[EpisodeTrack],
    paths: list[Path],
    info: dict[str, Any],
    out_dir: Path,
    cfg: TrackConfig,
    material: str,
    episodes_dir: Path,
    t_wall: float,
    track_wall: float,
) -> dict[str, Any]:
    """Write the kept episodes, meta and quality into ``out_dir`` (the staging folder
    that replaces the stage's output only when everything here succeeded)."""
    kept, skipped = [], []
    counts = dict.fromkeys(QUALITY_NAMES.values(), 0)
    errors_pred, errors_gt = [], []
    for res, path in zip(results, paths, strict=False):
        raw = read_table(path, RAW_EPISODE_SCHEMA)
        for code, name in QUALITY_NAMES.items():
            counts[name] += int(np.sum(res.quality == code))
        reason = _skip_reason(res.quality, cfg)
        if reason is not None:
            skipped.append({"episode": res.episode, "reason": reason})
            continue
        target = episode_path(out_dir, res.episode)
        write_table(target, tracked_table(raw, res.shapes, res.quality), TRACKED_EPISODE_SCHEMA)
        kept.append(res.episode)
        if raw.column("gt_shape").null_count == 0:
            errors_pred.append(res.shapes.reshape(-1, 2))
            errors_gt.append(column_array(raw, "gt_shape").reshape(-1, 2))
    if not kept:
        raise DataError(f"{episodes_dir}: no episode could be tracked ({skipped[0]['reason'] if skipped else 'none'})")

    split = {name: [e for e in ids if e in kept] for name, ids in info["split"].items()}
    sessions = episode_sessions(info)
    n_frames = int(sum(len(r.quality) for r in results))
    metrics: dict[str, Any] = {"n_frames": n_frames, "frame_quality": counts, "source": cfg.source}
    # Speed is not a result: it goes to MLflow (the stage), never into the tracked metrics file.
    timings = {}
    if cfg.source == "camera":
        timings["fps"] = n_frames / max(track_wall, 1e-9)
        timings["fps_per_core"] = n_frames / max(sum(r.seconds for r in results), 1e-9)
    if errors_pred and cfg.source == "camera":
        metrics.update(tracking_errors(np.concatenate(errors_pred), np.concatenate(errors_gt)))
    atomic_write_json(
        out_dir / "meta" / "info.json",
        {
            **{k: v for k, v in info.items() if k not in ("features", "episodes", "split")},
            "split": split,
            "total_episodes": len(kept),
            "tracking": {"source": cfg.source, "material": material},
            "sessions": session_runs([(e, sessions.get(e, 0)) for e in sorted(kept)]),
            "episodes": [e for e in info["episodes"] if e["episode_index"] in kept],
        },
    )
    atomic_write_json(out_dir / "quality.json", {"episodes_kept": kept, "episodes_skipped": skipped, "frame_quality": counts})
    return {"metrics": metrics, "timings": timings, "kept": kept, "skipped": skipped, "wall_s": time.perf_counter() - t_wall}
