"""Ingest: raw 20 Hz MCAP logs (sim or real rig) -> 10 Hz Parquet episodes.

Inputs: a folder of ``*.mcap`` files and/or rosbag2 folders (``metadata.yaml``
plus MCAP storage files, as ``ros2 bag record -s mcap`` writes), or one such
folder itself. Files are read in order (rosbag2: its ``relative_file_paths``)
and their messages stream through one episode segmenter, so an episode may
span files.

Alignment on the ``fps`` grid (10 Hz, the paper down-samples 20 Hz to 10 Hz),
``t_k = t_start + k / fps`` for ``t_k <= t_end``, using header stamps:

* measured poses: linear interpolation between the bracketing samples (yaw
  unwrapped). At 20 Hz with the grid on the start stamp this picks every other
  sample exactly; ``state_interpolated`` flags frames with no raw sample within
  ``interp_tol_s``;
* commanded poses: zero-order hold (the latest command at or before ``t_k``),
  because commands are piecewise constant;
* camera frames: the latest colour/depth pair at or before ``t_k``, its age in
  ``camera_age_s``; older than ``max_camera_age_s`` is stored as null;
* ground-truth centreline (sim only): the nearest sample, resampled to 18 points.

Robustness (each case is a one-line error or a logged, counted skip in
``quality.json``): a file that is not MCAP, a truncated file (complete episodes
before the cut are kept), a corrupted chunk (CRC or decompression failure:
episodes overlapping it are skipped), an unexpected schema on a contract topic
(error), a required topic missing from an episode, NaN/inf samples (dropped and
interpolated over), non-monotonic or duplicated stamps (sorted, de-duplicated),
a robot-state gap longer than ``max_state_gap_s``, too few frames.

Messages are decoded by :class:`pipeline.logs.LogReader` (the reading half of
the topic contract); damage it reports is turned into skips here.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import yaml

from pipeline.config import check_range
from pipeline.episodes import (
    RAW_EPISODE_SCHEMA,
    SHAPE,
    episode_path,
    fixed_list,
    write_table,
)
from pipeline.files import atomic_write_json, file_digest
from pipeline.layout import SHAPE_DIM
from pipeline.logs import LogConfig, LogReader, Topics, pose_from_msg, quat_to_rotation
from pipeline.shape import resample_polyline
from pipeline.stage import DataError


@dataclass(frozen=True)
class IngestConfig:
    fps: float = 10.0
    n_test_episodes: int = 30
    max_state_gap_s: float = 0.5
    min_episode_frames: int = 10
    max_camera_age_s: float = 0.15
    interp_tol_s: float = 0.01
    require_camera: bool = True

    def validate(self, prefix: str) -> None:
        check_range(self.fps, f"{prefix}.fps", lo=0.1, hi=1000.0)
        check_range(self.n_test_episodes, f"{prefix}.n_test_episodes", lo=0)
        check_range(self.max_state_gap_s, f"{prefix}.max_state_gap_s", lo=0.0)
        check_range(self.min_episode_frames, f"{prefix}.min_episode_frames", lo=2)
        check_range(self.max_camera_age_s, f"{prefix}.max_camera_age_s", lo=0.0)
        check_range(self.interp_tol_s, f"{prefix}.interp_tol_s", lo=0.0)


# ---------------------------------------------------------------------------
# Sources: the MCAP files of a folder, in reading order (pipeline.logs.LogReader decodes them)
# ---------------------------------------------------------------------------


def find_log_files(source: Path) -> list[Path]:
    """MCAP files of a folder (bare files and rosbag2 folders), in reading order."""
    source = Path(source)
    if source.is_file():
        return [source]
    if not source.is_dir():
        raise DataError(f"{source}: input folder not found")
    if (source / "metadata.yaml").exists():
        return rosbag2_files(source)
    files: list[Path] = []
    for entry in sorted(source.iterdir()):
        if entry.is_dir() and (entry / "metadata.yaml").exists():
            files.extend(rosbag2_files(entry))
        elif entry.is_file() and entry.suffix == ".mcap":
            files.append(entry)
    return files


def rosbag2_files(bag: Path) -> list[Path]:
    meta_path = bag / "metadata.yaml"
    try:
        meta = yaml.safe_load(meta_path.read_text())
        info = meta["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier", "mcap")
        rel = info.get("relative_file_paths") or sorted(p.name for p in bag.glob("*.mcap"))
    except (yaml.YAMLError, KeyError, TypeError) as exc:
        raise DataError(f"{meta_path}: not a rosbag2 metadata file ({exc})") from exc
    if storage != "mcap":
        raise DataError(f"{meta_path}: storage_identifier {storage!r} is not supported (record with -s mcap)")
    return [bag / r for r in rel]


# ---------------------------------------------------------------------------
# Segmentation and alignment
# ---------------------------------------------------------------------------


@dataclass
class EpisodeBuffer:
    episode: int
    start_ns: int
    file: str
    mode: str | None = None
    end_ns: int | None = None
    damaged: list[str] = field(default_factory=list)
    series: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)

    def add(self, topic: str, stamp: int, value: Any) -> None:
        self.series.setdefault(topic, []).append((stamp, value))


@dataclass
class Quality:
    files_read: list[str] = field(default_factory=list)
    files_failed: list[dict[str, str]] = field(default_factory=list)
    damage: list[dict[str, Any]] = field(default_factory=list)
    episodes_kept: list[int] = field(default_factory=list)
    episodes_skipped: list[dict[str, Any]] = field(default_factory=list)
    frames_interpolated: int = 0
    samples_dropped: dict[str, int] = field(default_factory=lambda: {"nonfinite": 0, "duplicate_stamp": 0, "out_of_order": 0})

    def skip(self, episode: int | None, file: str, reason: str) -> None:
        self.episodes_skipped.append({"episode": episode, "file": file, "reason": reason})


def _clean_series(samples: list[tuple[int, Any]], quality: Quality, finite_check: bool) -> tuple[np.ndarray, list[Any]]:
    """Sort by stamp, drop duplicates and non-finite values; counts what was dropped."""
    if not samples:
        return np.zeros(0, dtype=np.int64), []
    stamps = np.array([s for s, _ in samples], dtype=np.int64)
    if np.any(np.diff(stamps) < 0):
        quality.samples_dropped["out_of_order"] += int(np.sum(np.diff(stamps) < 0))
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    values = [samples[i][1] for i in order]
    keep = np.ones(len(stamps), dtype=bool)
    keep[1:] = np.diff(stamps) > 0
    quality.samples_dropped["duplicate_stamp"] += int((~keep).sum())
    if finite_check:
        finite = np.array([bool(np.all(np.isfinite(v))) for v in values])
        quality.samples_dropped["nonfinite"] += int((keep & ~finite).sum())
        keep &= finite
    return stamps[keep], [v for v, k in zip(values, keep, strict=False) if k]


def _interp_pose(grid: np.ndarray, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    yaw = np.unwrap(poses[:, 2])
    out = np.stack(
        [np.interp(grid, stamps, poses[:, 0]), np.interp(grid, stamps, poses[:, 1]), np.interp(grid, stamps, yaw)], axis=1
    )
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out


def _hold_index(grid: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each grid time (-1 if none)."""
    return np.searchsorted(stamps, grid, side="right") - 1


def build_episode(buf: EpisodeBuffer, topics: Topics, cfg: IngestConfig, quality: Quality) -> pa.Table | None:
    """Aligned 10 Hz table of one episode, or ``None`` (skip recorded in ``quality``)."""
    ep, file = buf.episode, buf.file
    if buf.damaged:
        quality.skip(ep, file, "; ".join(buf.damaged))
        return None
    if buf.end_ns is None:
        quality.skip(ep, file, "no end event (recording cut short)")
        return None
    required = [topics.left_pose, topics.right_pose, topics.left_cmd, topics.right_cmd]
    if cfg.require_camera:
        required += [topics.color, topics.depth]
    for topic in required:
        if not buf.series.get(topic):
            quality.skip(ep, file, f"missing required topic {topic}")
            return None

    step_ns = int(round(1e9 / cfg.fps))
    grid = np.arange(buf.start_ns, buf.end_ns + 1, step_ns, dtype=np.int64)
    if len(grid) < cfg.min_episode_frames:
        quality.skip(ep, file, f"too few frames ({len(grid)} < ingest.min_episode_frames={cfg.min_episode_frames})")
        return None

    poses = {}
    interpolated = np.zeros(len(grid), dtype=bool)
    for key, topic in (("pose_left", topics.left_pose), ("pose_right", topics.right_pose)):
        stamps, values = _clean_series(buf.series[topic], quality, finite_check=True)
        if len(stamps) < 2:
            quality.skip(ep, file, f"{topic}: fewer than 2 valid samples")
            return None
        arr = np.array(values)
        bounds = np.concatenate([[buf.start_ns], stamps, [buf.end_ns]])
        gaps = np.diff(bounds) / 1e9
        worst = int(np.argmax(gaps))
        if gaps[worst] > cfg.max_state_gap_s:
            at = (bounds[worst] - buf.start_ns) / 1e9
            quality.skip(
                ep,
                file,
                f"{topic}: robot-state gap of {gaps[worst]:.2f} s at t={at:.2f} s (> ingest.max_state_gap_s={cfg.max_state_gap_s})",
            )
            return None
        poses[key] = _interp_pose(grid, stamps, arr)
        nearest = np.min(np.abs(grid[:, None] - stamps[None, :]), axis=1) if len(stamps) < 20000 else None
        if nearest is not None:
            interpolated |= nearest > cfg.interp_tol_s * 1e9
    for key, topic in (("cmd_left", topics.left_cmd), ("cmd_right", topics.right_cmd)):
        stamps, values = _clean_series(buf.series[topic], quality, finite_check=True)
        if len(stamps) == 0:
            quality.skip(ep, file, f"{topic}: no valid samples")
            return None
        idx = np.clip(_hold_index(grid, stamps), 0, None)
        poses[key] = np.array(values)[idx]
    quality.frames_interpolated += int(interpolated.sum())

    n = len(grid)
    color: list[bytes | None] = [None] * n
    depth: list[bytes | None] = [None] * n
    age: list[float | None] = [None] * n
    c_stamps, c_values = _clean_series(buf.series.get(topics.color, []), quality, finite_check=False)
    d_stamps, d_values = _clean_series(buf.series.get(topics.depth, []), quality, finite_check=False)
    if len(c_stamps) and len(d_stamps):
        d_lookup = {int(s): v for s, v in zip(d_stamps, d_values, strict=False)}
        idx = _hold_index(grid, c_stamps)
        for k in range(n):
            i = idx[k]
            if i < 0:
                continue
            a = (grid[k] - c_stamps[i]) / 1e9
            dv = d_lookup.get(int(c_stamps[i]))
            if a > cfg.max_camera_age_s or dv is None:
                continue
            color[k], depth[k], age[k] = c_values[i], dv, float(a)

    gt: list[np.ndarray | None] = [None] * n
    g_stamps, g_values = _clean_series(buf.series.get(topics.ground_truth, []), quality, finite_check=True)
    if len(g_stamps):
        idx = np.clip(np.searchsorted(g_stamps, grid), 0, len(g_stamps) - 1)
        prev = np.clip(idx - 1, 0, len(g_stamps) - 1)
        use_prev = np.abs(g_stamps[prev] - grid) < np.abs(g_stamps[idx] - grid)
        idx = np.where(use_prev, prev, idx)
        for k in range(n):
            if abs(g_stamps[idx[k]] - grid[k]) <= step_ns:
                gt[k] = resample_polyline(g_values[idx[k]][:, :2]).ravel()

    gt_arr = pa.array([None if g is None else g.tolist() for g in gt], type=SHAPE)
    table = pa.table(
        {
            "episode_index": pa.array(np.full(n, ep, dtype=np.int64)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "timestamp": pa.array((grid - buf.start_ns) / 1e9),
            "pose_left": fixed_list(poses["pose_left"], 3),
            "pose_right": fixed_list(poses["pose_right"], 3),
            "cmd_left": fixed_list(poses["cmd_left"], 3),
            "cmd_right": fixed_list(poses["cmd_right"], 3),
            "log_time_ns": pa.array(grid),
            "state_interpolated": pa.array(interpolated),
            "color_jpeg": pa.array(color, type=pa.binary()),
            "depth_mm": pa.array(depth, type=pa.binary()),
            "camera_age_s": pa.array(age, type=pa.float64()),
            "gt_shape": gt_arr,
        },
        schema=RAW_EPISODE_SCHEMA,
    )
    return table


# ---------------------------------------------------------------------------
# Message payload extraction
# ---------------------------------------------------------------------------


def _depth_mm(msg: Any, source: str) -> bytes:
    """Raw little-endian uint16 millimetres, as the depth topic carries them.

    Kept raw rather than PNG-encoded: encoding cost ~1 ms a frame, more than
    the whole decode, and Parquet's zstd compresses the flat table as well.
    """
    if msg.encoding not in ("16UC1", "mono16"):
        raise DataError(f"{source}: depth image encoding {msg.encoding!r} not supported (expected 16UC1 millimetres)")
    data = bytes(msg.data)
    if len(data) != 2 * msg.height * msg.width:
        raise DataError(f"{source}: depth image of {len(data)} bytes does not match {msg.width}x{msg.height} 16-bit")
    if msg.is_bigendian:
        data = np.frombuffer(data, ">u2").astype("<u2").tobytes()
    return data


def _centreline(msg: Any) -> np.ndarray:
    if hasattr(msg, "positions"):
        return msg.positions
    return np.array([[p.position.x, p.position.y, p.position.z] for p in msg.poses], dtype=np.float64)


@dataclass
class CameraMeta:
    width: int | None = None
    height: int | None = None
    K: list[list[float]] | None = None
    R: list[list[float]] | None = None
    t: list[float] | None = None


def ingest_logs(source: Path, out_dir: Path, log_cfg: LogConfig, cfg: IngestConfig, material: str) -> dict[str, Any]:
    """Ingest every log under ``source`` into ``out_dir`` (episodes, meta, quality)."""
    t_wall = time.perf_counter()
    topics = log_cfg.topics
    files = find_log_files(Path(source))
    if not files:
        raise DataError(f"{source}: no MCAP files or rosbag2 folders found")
    out_dir = Path(out_dir)
    episodes_dir = out_dir / "episodes"
    episodes_dir.mkdir(parents=True, exist_ok=True)
    quality = Quality()
    camera = CameraMeta()
    kept: list[dict[str, Any]] = []
    written: set[Path] = set()
    open_ep: EpisodeBuffer | None = None
    damaged_until = -1
    last_episode: int | None = None
    n_messages = 0
    n_bytes = 0
    rate_stamps: list[int] = []

    def close_episode(buf: EpisodeBuffer) -> None:
        table = build_episode(buf, topics, cfg, quality)
        if table is None:
            return
        path = episode_path(episodes_dir, buf.episode)
        if path in written:
            quality.skip(buf.episode, buf.file, "duplicate episode index (kept the first)")
            return
        write_table(path, table, RAW_EPISODE_SCHEMA)
        written.add(path)
        quality.episodes_kept.append(buf.episode)
        kept.append(
            {
                "episode_index": buf.episode,
                "length": table.num_rows,
                "duration_s": (buf.end_ns - buf.start_ns) / 1e9 if buf.end_ns else None,
                "mode": buf.mode,
                "source_file": buf.file,
            }
        )

    for path in files:
        rel = str(path)
        reader = LogReader(path, topics)
        n_damage_before = 0
        try:
            for m in reader:
                # A damage marker raised inside the reader applies to the open episode.
                if len(reader.damage) > n_damage_before:
                    for d in reader.damage[n_damage_before:]:
                        damaged_until = max(damaged_until, d.end_ns)
                        if open_ep is not None:
                            open_ep.damaged.append(f"{Path(d.file).name}: {d.reason}")
                    n_damage_before = len(reader.damage)
                topic = m.topic
                if topic == topics.events:
                    try:
                        event = json.loads(m.msg.data)
                        etype, ep = event["type"], int(event["episode"])
                    except (ValueError, KeyError, TypeError) as exc:
                        raise DataError(
                            f"{path}: malformed event on {topics.events} at log_time {m.log_time_ns} ({exc})"
                        ) from exc
                    if etype == "start":
                        if open_ep is not None:
                            close_episode(open_ep)
                        if last_episode is not None and ep > last_episode + 1:
                            # Whole episodes whose events sat in a damaged or missing region.
                            lost_in = "; ".join(
                                f"{Path(d['file']).name}: {d['reason']}" for d in quality.damage[-3:]
                            ) or "; ".join(f"{Path(d.file).name}: {d.reason}" for d in reader.damage[-3:])
                            for missing in range(last_episode + 1, ep):
                                quality.skip(missing, rel, f"episode events lost ({lost_in or 'not in the logs'})")
                        last_episode = ep
                        open_ep = EpisodeBuffer(ep, m.stamp_ns, rel, mode=event.get("mode"))
                        if m.stamp_ns <= damaged_until:
                            open_ep.damaged.append("starts inside a damaged region")
                    elif etype == "end" and open_ep is not None and open_ep.episode == ep:
                        open_ep.end_ns = m.stamp_ns
                        close_episode(open_ep)
                        open_ep = None
                    continue
                if topic == topics.camera_info and camera.K is None:
                    camera.width, camera.height = int(m.msg.width), int(m.msg.height)
                    camera.K = np.array(m.msg.k, dtype=np.float64).reshape(3, 3).tolist()
                    continue
                if topic == topics.tf_static and camera.R is None:
                    for tf in m.msg.transforms:
                        q, tr = tf.transform.rotation, tf.transform.translation
                        camera.R = quat_to_rotation(q.w, q.x, q.y, q.z).tolist()
                        camera.t = [tr.x, tr.y, tr.z]
                    continue
                if open_ep is None:
                    continue
                if topic in (topics.left_pose, topics.right_pose, topics.left_cmd, topics.right_cmd):
                    open_ep.add(topic, m.stamp_ns, pose_from_msg(m.msg))
                    if topic == topics.left_pose and len(rate_stamps) < 2000:
                        rate_stamps.append(m.stamp_ns)
                elif topic == topics.color:
                    open_ep.add(topic, m.stamp_ns, bytes(m.msg.data))
                elif topic == topics.depth:
                    open_ep.add(topic, m.stamp_ns, _depth_mm(m.msg, f"{path}: {topic}"))
                elif topic == topics.ground_truth:
                    open_ep.add(topic, m.stamp_ns, _centreline(m.msg))
        except DataError as exc:
            quality.files_failed.append({"file": rel, "error": str(exc)})
            if "not an MCAP file" not in str(exc):
                # Contract violations (schema) are errors, not skips.
                raise
            continue
        for d in reader.damage[n_damage_before:]:
            damaged_until = max(damaged_until, d.end_ns)
            if open_ep is not None:
                open_ep.damaged.append(f"{Path(d.file).name}: {d.reason}")
        quality.files_read.append(rel)
        quality.damage.extend({"file": d.file, "reason": d.reason} for d in reader.damage)
        n_messages += reader.n_messages
        n_bytes += path.stat().st_size
    if open_ep is not None:
        close_episode(open_ep)

    # Remove episodes left over from an earlier ingest of different data.
    for stale in episodes_dir.glob("episode_*.parquet"):
        if stale not in written:
            stale.unlink()

    if not kept:
        reasons = "; ".join(f"episode {s['episode']}: {s['reason']}" for s in quality.episodes_skipped[:5])
        failed = "; ".join(f"{f['file']}: {f['error']}" for f in quality.files_failed[:3])
        raise DataError(f"{source}: no usable episode ({reasons or failed or 'no episode events'})")

    kept.sort(key=lambda e: e["episode_index"])
    ids = [e["episode_index"] for e in kept]
    n_test = min(cfg.n_test_episodes, max(0, len(ids) - 1))
    split = {"train": ids[: len(ids) - n_test], "test": ids[len(ids) - n_test :]}
    lengths = np.array([e["length"] for e in kept])
    rate = float(1e9 / np.median(np.diff(rate_stamps))) if len(rate_stamps) > 2 else None
    info = {
        "codebase_version": "dlo-offline-gcrl/1",
        "material": material,
        "fps": cfg.fps,
        "source_rate_hz": rate,
        "total_episodes": len(kept),
        "total_frames": int(lengths.sum()),
        "episode_length": {
            "mean": float(lengths.mean()),
            "std": float(lengths.std()),
            "min": int(lengths.min()),
            "max": int(lengths.max()),
        },
        "split": split,
        "camera": camera.__dict__,
        "features": FEATURES,
        "alignment": {
            "grid": f"t_k = t_start + k/{cfg.fps:g} s on header stamps",
            "pose": "linear interpolation (yaw unwrapped)",
            "cmd": "zero-order hold",
            "camera": f"latest frame at or before t_k, null if older than {cfg.max_camera_age_s} s",
            "ground_truth": "nearest sample, resampled to 18 points by arc length",
        },
        "topics": log_cfg.topics.__dict__,
        "sources": {str(p): file_digest(p) for p in files if str(p) in quality.files_read},
        "episodes": kept,
    }
    atomic_write_json(out_dir / "meta" / "info.json", info)
    atomic_write_json(
        out_dir / "quality.json",
        {**quality.__dict__, "n_episodes_kept": len(quality.episodes_kept), "n_episodes_skipped": len(quality.episodes_skipped)},
    )
    wall = time.perf_counter() - t_wall
    return {"info": info, "quality": quality, "wall_s": wall, "n_messages": n_messages, "n_bytes": n_bytes}


FEATURES: dict[str, dict[str, Any]] = {
    "episode_index": {"dtype": "int64", "shape": [1], "unit": None},
    "frame_index": {"dtype": "int64", "shape": [1], "unit": None},
    "timestamp": {"dtype": "float64", "shape": [1], "unit": "s since episode start"},
    "pose_left": {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"], "unit": ["m", "m", "rad"]},
    "pose_right": {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"], "unit": ["m", "m", "rad"]},
    "cmd_left": {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"], "unit": ["m", "m", "rad"]},
    "cmd_right": {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"], "unit": ["m", "m", "rad"]},
    "log_time_ns": {"dtype": "int64", "shape": [1], "unit": "ns"},
    "state_interpolated": {"dtype": "bool", "shape": [1], "unit": None},
    "color_jpeg": {"dtype": "binary", "shape": ["H", "W", 3], "unit": "JPEG RGB"},
    "depth_mm": {"dtype": "binary", "shape": ["H", "W"], "unit": "raw little-endian uint16, mm (aligned to colour)"},
    "camera_age_s": {"dtype": "float64", "shape": [1], "unit": "s"},
    "gt_shape": {"dtype": "float64", "shape": [SHAPE_DIM], "names": "x0,y0,...,x17,y17", "unit": "m", "nullable": True},
}
