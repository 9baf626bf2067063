"""Stage logic of ``track@<material>``: ingested episodes -> tracked episodes.

Reads ``processed/<material>/episodes`` (:data:`RAW_EPISODE_SCHEMA`), runs the
tracking chain of :mod:`pipeline.tracking` on every camera frame (or takes the
sim's ground truth with ``track.source: ground_truth``) and writes
``processed/<material>/tracked`` (:data:`TRACKED_EPISODE_SCHEMA`): the 18x2
state on every 10 Hz frame, the episode's goal (its final tracked shape) and a
per-frame quality flag, plus ``meta/info.json`` (split carried over) and
``quality.json`` (episodes skipped and why, frame quality counts).

Tracking is temporal across the whole recording, as on the robot: the lattice
is initialised straight at the first frame (the rope starts straight) and
carried from episode to episode, since there is no reset between them. With
``track.workers`` > 1 the episodes are split into contiguous blocks, one per
process; each block after the first starts with a re-initialisation from the
observed cloud (flagged REINIT), exactly the tracker's loss-recovery path.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import pyarrow as pa

from pipeline.config import check_range
from pipeline.episodes import (
    RAW_EPISODE_SCHEMA,
    TRACK_FILLED,
    TRACK_LOST,
    TRACK_OK,
    TRACK_REINIT,
    TRACKED_EPISODE_SCHEMA,
    SchemaError,
    atomic_write_json,
    column_array,
    episode_path,
    fixed_list,
    list_episodes,
    read_info,
    read_table,
    write_table,
)
from pipeline.stage import DataError
from pipeline.tracking import CameraModel, LatticeTracker, TrackerConfig, point_cloud, postprocess, segment_dlo

QUALITY_NAMES = {TRACK_OK: "ok", TRACK_FILLED: "filled", TRACK_REINIT: "reinit", TRACK_LOST: "lost"}


@dataclass(frozen=True)
class TrackConfig:
    source: Literal["camera", "ground_truth"] = "camera"
    workers: int = 2
    max_lost_fraction: float = 0.5

    def validate(self, prefix: str) -> None:
        check_range(self.workers, f"{prefix}.workers", lo=1, hi=64)
        check_range(self.max_lost_fraction, f"{prefix}.max_lost_fraction", lo=0.0, hi=1.0)


class FrameError(DataError):
    """A camera frame in an episode cannot be decoded."""


def decode_frame(color_jpeg: bytes, depth_mm: bytes, width: int, height: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8, depth metres) of one ingested frame; errors name the frame."""
    rgb = cv2.imdecode(np.frombuffer(color_jpeg, np.uint8), cv2.IMREAD_COLOR)
    if rgb is None:
        raise FrameError(f"{where}: colour image is not a decodable JPEG ({len(color_jpeg)} bytes)")
    if rgb.shape[:2] != (height, width):
        raise FrameError(f"{where}: colour image is {rgb.shape[1]}x{rgb.shape[0]}, camera_info says {width}x{height}")
    if len(depth_mm) != 2 * width * height:
        raise FrameError(f"{where}: depth image has {len(depth_mm)} bytes, expected {2 * width * height} for {width}x{height}")
    depth = np.frombuffer(depth_mm, "<u2").reshape(height, width).astype(np.float32) / 1000.0
    return rgb[:, :, ::-1], depth


def camera_from_info(info: dict[str, Any], source: Path) -> tuple[CameraModel, int, int]:
    cam = info.get("camera") or {}
    missing = [k for k in ("K", "R", "t", "width", "height") if cam.get(k) is None]
    if missing:
        what = "camera_info" if "K" in missing else "tf_static (camera pose)"
        raise DataError(f"{source}/meta/info.json: camera calibration missing ({', '.join(missing)}); the logs lack {what}")
    model = CameraModel(np.array(cam["K"], dtype=np.float64), np.array(cam["R"], dtype=np.float64), np.array(cam["t"], dtype=np.float64))
    return model, int(cam["width"]), int(cam["height"])


@dataclass
class EpisodeTrack:
    episode: int
    shapes: np.ndarray  # (T, 18, 2)
    quality: np.ndarray  # (T,) int8
    seconds: float  # tracking wall time


def _track_block(args: tuple[list[str], dict[str, Any], TrackerConfig, str, bool]) -> list[EpisodeTrack]:
    """Track a contiguous block of episodes with one carried tracker."""
    paths, info, cfg, material, first_block = args
    camera, width, height = camera_from_info(info, Path(paths[0]).parent.parent)
    hsv = cfg.hsv_for(material)
    tracker = LatticeTracker(cfg)
    out: list[EpisodeTrack] = []
    for i, p in enumerate(paths):
        table = read_table(Path(p), RAW_EPISODE_SCHEMA)
        left = column_array(table, "pose_left")
        right = column_array(table, "pose_right")
        colors = table.column("color_jpeg").to_pylist()
        depths = table.column("depth_mm").to_pylist()
        ep = int(table.column("episode_index")[0].as_py())
        if i == 0:
            tracker.reset(left[0], right[0])
            if not first_block:
                tracker.request_reinit()
        t0 = time.perf_counter()
        shapes, status = [], []
        for k in range(table.num_rows):
            if colors[k] is None or depths[k] is None:
                points = np.zeros((0, 3))
            else:
                rgb, depth = decode_frame(colors[k], depths[k], width, height, f"{p} frame {k}")
                points = point_cloud(segment_dlo(rgb, hsv), depth, camera.K, camera.rotation, camera.translation, cfg)
            result = tracker.update(points, left[k], right[k])
            shapes.append(result.shape)
            status.append(result.status)
        shapes_arr, quality = postprocess(np.stack(shapes), np.array(status, np.int8), cfg)
        out.append(EpisodeTrack(ep, shapes_arr, quality, time.perf_counter() - t0))
    return out


def _ground_truth(paths: list[Path]) -> list[EpisodeTrack]:
    out = []
    for p in paths:
        table = read_table(p, RAW_EPISODE_SCHEMA)
        if table.column("gt_shape").null_count:
            raise DataError(f"{p}: track.source is ground_truth but gt_shape has {table.column('gt_shape').null_count} null frames (not a sim log?)")
        gt = column_array(table, "gt_shape").reshape(-1, 18, 2)
        out.append(EpisodeTrack(int(table.column("episode_index")[0].as_py()), gt, np.zeros(len(gt), np.int8), 0.0))
    return out


def tracked_table(raw: pa.Table, shapes: np.ndarray, quality: np.ndarray) -> pa.Table:
    n = raw.num_rows
    flat = shapes.reshape(n, -1)
    goal = np.repeat(flat[-1:], n, axis=0)
    return pa.table(
        {
            **{name: raw.column(name) for name in ("episode_index", "frame_index", "timestamp", "pose_left", "pose_right", "cmd_left", "cmd_right")},
            "shape": fixed_list(flat, flat.shape[1]),
            "goal": fixed_list(goal, flat.shape[1]),
            "track_quality": pa.array(quality.astype(np.int8), type=pa.int8()),
            "gt_shape": raw.column("gt_shape"),
        },
        schema=TRACKED_EPISODE_SCHEMA,
    )


def tracking_errors_mm(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Per-point Euclidean error statistics in millimetres."""
    err = np.linalg.norm(pred.reshape(-1, 2) - gt.reshape(-1, 2), axis=1) * 1000.0
    return {"mean_mm": float(err.mean()), "p95_mm": float(np.percentile(err, 95)), "max_mm": float(err.max())}


def track_dataset(
    episodes_dir: Path, out_dir: Path, cfg: TrackConfig, tracker_cfg: TrackerConfig, material: str
) -> dict[str, Any]:
    """Track every ingested episode; returns the metrics written to the report."""
    episodes_dir, out_dir = Path(episodes_dir), Path(out_dir)
    paths = list_episodes(episodes_dir)
    if not paths:
        raise DataError(f"{episodes_dir}: no episode_*.parquet files (run ingest first)")
    info = read_info(episodes_dir.parent)
    t_wall = time.perf_counter()
    try:
        if cfg.source == "ground_truth":
            results = _ground_truth(paths)
        else:
            tracker_cfg.hsv_for(material)
            n_blocks = min(cfg.workers, len(paths))
            blocks = [list(map(str, b)) for b in np.array_split(np.array(paths, dtype=object), n_blocks) if len(b)]
            jobs = [(b, info, tracker_cfg, material, i == 0) for i, b in enumerate(blocks)]
            if len(jobs) == 1:
                results = _track_block(jobs[0])
            else:
                with ProcessPoolExecutor(len(jobs)) as pool:
                    results = [r for block in pool.map(_track_block, jobs) for r in block]
    except SchemaError as exc:
        raise DataError(str(exc)) from exc
    track_wall = time.perf_counter() - t_wall

    out_eps = out_dir
    out_eps.mkdir(parents=True, exist_ok=True)
    kept, skipped = [], []
    counts = dict.fromkeys(QUALITY_NAMES.values(), 0)
    errors_pred, errors_gt = [], []
    written = set()
    for res, path in zip(results, paths, strict=False):
        raw = read_table(path, RAW_EPISODE_SCHEMA)
        lost = float(np.mean(res.quality == TRACK_LOST))
        for code, name in QUALITY_NAMES.items():
            counts[name] += int(np.sum(res.quality == code))
        if lost > cfg.max_lost_fraction:
            skipped.append({"episode": res.episode, "reason": f"DLO not found in {lost:.0%} of frames (> track.max_lost_fraction={cfg.max_lost_fraction})"})
            continue
        if res.quality[-1] == TRACK_LOST:
            skipped.append({"episode": res.episode, "reason": "DLO not found on the final frame: no goal shape"})
            continue
        table = tracked_table(raw, res.shapes, res.quality)
        target = episode_path(out_eps, res.episode)
        write_table(target, table, TRACKED_EPISODE_SCHEMA)
        written.add(target)
        kept.append(res.episode)
        if raw.column("gt_shape").null_count == 0:
            errors_pred.append(res.shapes.reshape(-1, 2))
            errors_gt.append(column_array(raw, "gt_shape").reshape(-1, 2))
    for stale in out_eps.glob("episode_*.parquet"):
        if stale not in written:
            stale.unlink()
    if not kept:
        raise DataError(f"{episodes_dir}: no episode could be tracked ({skipped[0]['reason'] if skipped else 'none'})")

    split = {name: [e for e in ids if e in kept] for name, ids in info["split"].items()}
    n_frames = int(sum(len(r.quality) for r in results))
    metrics: dict[str, Any] = {"n_frames": n_frames, "frame_quality": counts, "source": cfg.source}
    if cfg.source == "camera":
        metrics["fps"] = n_frames / max(track_wall, 1e-9)
        metrics["fps_per_core"] = n_frames / max(sum(r.seconds for r in results), 1e-9)
    if errors_pred and cfg.source == "camera":
        metrics.update(tracking_errors_mm(np.concatenate(errors_pred), np.concatenate(errors_gt)))
    atomic_write_json(
        out_eps / "meta" / "info.json",
        {
            **{k: v for k, v in info.items() if k not in ("features", "episodes", "split")},
            "split": split,
            "total_episodes": len(kept),
            "tracking": {"source": cfg.source, "material": material},
            "episodes": [e for e in info["episodes"] if e["episode_index"] in kept],
        },
    )
    atomic_write_json(out_eps / "quality.json", {"episodes_kept": kept, "episodes_skipped": skipped, "frame_quality": counts})
    return {"metrics": metrics, "kept": kept, "skipped": skipped, "wall_s": time.perf_counter() - t_wall}
