"""Ingest: raw 20 Hz MCAP logs (sim or real rig) -> 10 Hz Parquet episodes.

Inputs: a folder of ``*.mcap`` files and/or rosbag2 folders, or one of them
(:mod:`pipeline.ingest.sources`: reading order, recordings). The messages of all
files stream through one episode segmenter (:class:`EpisodeScan`), so an
episode may span files; each episode is aligned to the ``fps`` grid by
:mod:`pipeline.ingest.align` (the paper down-samples 20 Hz to 10 Hz).

Outputs, in ``out_dir`` (dvc.yaml's ``processed/<material>``):
``episodes/episode_XXXXXX.parquet`` (:data:`~pipeline.dataset.episodes.RAW_EPISODE_SCHEMA`),
``meta/info.json`` (fps, features, split, camera, source digests, each
episode's recording, recorded index and session, and ``sessions``) and
``quality.json``
(:mod:`pipeline.ingest.quality`). They are built aside and swapped in only on
success (:mod:`pipeline.ingest.output`): a failed or killed run leaves the old
outputs intact.

Sessions: an episode's session (the continuous chain it belongs to,
:mod:`pipeline.rawlog.contract`) is its start event's ``"session"``, 0 when the event has
none; info.json records it per episode and lists ``sessions`` (each run of
consecutive episodes of one session, after renumbering, as ``{"session": s,
"episodes": [first, last]}``), which tracking and augmentation read so that
nothing is carried across a session's start.

Params (``ingest``): ``fps``; ``n_test_episodes``, the held-out test pool (the
last episodes); ``n_val_episodes``, the validation pool just before it (0: none;
when set, hyperparameters are selected on its goals instead of the training
goals, and its episodes are not trained on); refused if they leave fewer than
``min_train_episodes`` to train on; ``max_state_gap_s``, ``min_episode_frames``, ``max_camera_age_s``,
``interp_tol_s``, ``require_camera`` (see :mod:`pipeline.ingest.align`).

Robustness (each case is a one-line error or a counted skip in ``quality.json``):

* a whole file that cannot be used -- empty, not MCAP, unreadable, a wrong
  schema or encoding on a contract topic, a malformed episode event -- is
  skipped with its reason, with every episode that has data in it; the
  console gets one line of counts by reason. Only when nothing usable remains
  is it an error;
* within a file: a truncated file (complete episodes before the cut are
  kept), a corrupted chunk (CRC or decompression failure: episodes
  overlapping it are skipped), episodes whose events were lost, and the
  per-episode cases of :mod:`pipeline.ingest.align`;
* recorded episode indices that repeat across recordings: every episode is
  kept and all are renumbered (:func:`pipeline.ingest.output.assign_indices`);
* a start event whose index jumps more than :data:`MAX_INDEX_GAP` past the
  previous one (a crafted or corrupt index): its file is skipped as a
  malformed event, instead of listing every index in between as lost;
* a rosbag2 ``metadata.yaml`` naming a missing file, a symbolic link out of
  the input folder, an output folder that is a file or not writable: one line
  naming the path;
* an error *writing* the output (a full disk, a quota, a read-only or failing
  file system: :class:`pipeline.core.files.WriteError`) is never taken for a
  damaged input: it stops the run with one line naming the output, and the
  old outputs stay as they were. An error *reading* an input file (``EIO``
  included) skips that file.

Messages never quote a file's content: recorded values are cut to
:data:`MAX_QUOTED` characters, and a file that is not MCAP is named, not shown.

Messages are decoded by :class:`pipeline.rawlog.contract.LogReader` (the reading half of
the topic contract); damage it reports is turned into skips here.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.digests import file_digest
from pipeline.core.errors import DataError
from pipeline.core.files import WriteError, atomic_write_json
from pipeline.dataset.episodes import RAW_EPISODE_SCHEMA, session_runs, write_table
from pipeline.ingest.align import FEATURES, EpisodeBuffer, build_episode
from pipeline.ingest.config import IngestConfig
from pipeline.ingest.output import KeptEpisode, assign_indices, place_episodes, split_episodes, staged_output
from pipeline.ingest.quality import BAD_EVENT, CONTRACT, UNREADABLE, Counters, Quality
from pipeline.ingest.sources import LogSource, file_problem, find_log_sources
from pipeline.rawlog.contract import Decoded, LogConfig, LogReader, Topics, pose_from_msg, quat_to_rotation

# The largest jump between the episode indices of consecutive start events (in reading order) that is
# taken for lost episodes (each listed as skipped in quality.json); a larger one rejects its file as a
# malformed event. 1000 episodes are hours of recording; without a bound one crafted index of 10^6
# listed a million skipped episodes (1.4 GB of memory, a 130 MB quality.json, a million console lines).
MAX_INDEX_GAP = 1000
# The longest recorded value quoted in a message (the rest is cut): quality.json never carries a file's content.
MAX_QUOTED = 40


def _short(value: Any) -> str:
    """A value of the input, for a message: its repr, cut to :data:`MAX_QUOTED` characters."""
    text = repr(value)
    return text if len(text) <= MAX_QUOTED else f"{text[:MAX_QUOTED]}... ({len(text)} characters)"


def _index(value: Any) -> int:
    """An event's episode index (``int()`` of it, as always), or ValueError quoting it cut short."""
    try:
        return int(value)
    except (ValueError, TypeError, OverflowError):
        raise ValueError(f"episode must be an integer, got {_short(value)}") from None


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
    """Intrinsics (the first camera_info) and the camera pose in the table frame (the first tf_static)."""

    width: int | None = None
    height: int | None = None
    K: list[list[float]] | None = None
    R: list[list[float]] | None = None
    t: list[float] | None = None

    def take_info(self, msg: Any) -> None:
        if self.K is None:
            self.width, self.height = int(msg.width), int(msg.height)
            self.K = np.array(msg.k, dtype=np.float64).reshape(3, 3).tolist()

    def take_tf(self, msg: Any) -> None:
        if self.R is None:
            for tf in msg.transforms:
                q, tr = tf.transform.rotation, tf.transform.translation
                self.R = quat_to_rotation(q.w, q.x, q.y, q.z).tolist()
                self.t = [tr.x, tr.y, tr.z]


class FileRejected(Exception):
    """A file that cannot be used: skipped whole, with ``reason`` (a short category) and ``error``."""

    def __init__(self, reason: str, error: str) -> None:
        super().__init__(error)
        self.reason, self.error = reason, error


@dataclass(frozen=True)
class _Before:
    """What a file may change, as it stood before the file (restored when the file is rejected)."""

    n_kept: int
    n_rate_stamps: int
    camera: CameraMeta
    damaged_until: int
    counters: Counters


class EpisodeScan:
    """The episode segmenter: contract messages of every file, in reading order -> aligned episodes.

    Each episode that passes alignment is written to ``pending`` at once (the
    final index is known only when every file has been read) and listed in
    :attr:`kept`.
    """

    def __init__(self, topics: Topics, cfg: IngestConfig, quality: Quality, pending: Path) -> None:
        self.topics, self.cfg, self.quality, self.pending = topics, cfg, quality, pending
        self.kept: list[KeptEpisode] = []
        self.camera = CameraMeta()
        self.rate_stamps: list[int] = []
        self.n_messages = 0
        self.n_bytes = 0
        self._open: EpisodeBuffer | None = None
        self._damaged_until = -1
        self._last_episode: int | None = None
        self._recording: str | None = None
        self._n_damage = 0
        self._n_written = 0

    def read(self, src: LogSource) -> None:
        """Stream one file; a file that cannot be used is skipped whole (:meth:`_reject`)."""
        rel = str(src.path)
        problem = file_problem(src.path)
        if problem is not None:
            self.quality.fail_file(rel, *problem)
            return
        before = _Before(
            len(self.kept), len(self.rate_stamps), replace(self.camera), self._damaged_until, self.quality.counters()
        )
        reader = LogReader(src.path, self.topics)
        try:
            self._stream(reader, src)
        except FileRejected as exc:
            self._reject(before, rel, exc.reason, exc.error)
            return
        except DataError as exc:  # the reader's contract checks (schema, encoding, channels)
            self._reject(before, rel, CONTRACT, str(exc))
            return
        except WriteError:
            raise  # writing an episode (the output), never this input's fault
        except OSError as exc:  # reading this file
            self._reject(before, rel, UNREADABLE, f"{rel}: unreadable ({exc.strerror or exc})")
            return
        self.quality.files_read.append(rel)
        self.quality.damage.extend({"file": d.file, "reason": d.reason} for d in reader.damage)
        self.n_messages += reader.n_messages
        self.n_bytes += src.path.stat().st_size

    def finish(self) -> None:
        if self._open is not None:
            self._close(self._open)
            self._open = None

    def _stream(self, reader: LogReader, src: LogSource) -> None:
        if src.recording != self._recording:
            # Damage marks a time range of its own recording; another recording's clock says nothing about it.
            self._recording, self._damaged_until = src.recording, -1
        self._n_damage = 0
        t = self.topics
        for m in reader:
            if len(reader.damage) > self._n_damage:
                self._take_damage(reader)
            if m.topic == t.events:
                self._event(m, reader, src)
            elif m.topic == t.camera_info:
                self.camera.take_info(m.msg)
            elif m.topic == t.tf_static:
                self.camera.take_tf(m.msg)
            elif self._open is not None:
                self._sample(self._open, m, src)
        self._take_damage(reader)

    def _take_damage(self, reader: LogReader) -> None:
        """A damage marker raised inside the reader applies to the open episode."""
        for d in reader.damage[self._n_damage :]:
            self._damaged_until = max(self._damaged_until, d.end_ns)
            if self._open is not None:
                self._open.damaged.append(f"{Path(d.file).name}: {d.reason}")
        self._n_damage = len(reader.damage)

    def _sample(self, buf: EpisodeBuffer, m: Decoded, src: LogSource) -> None:
        t = self.topics
        if m.topic in (t.left_pose, t.right_pose, t.left_cmd, t.right_cmd):
            buf.add(m.topic, m.stamp_ns, pose_from_msg(m.msg))
            if m.topic == t.left_pose and len(self.rate_stamps) < 2000:
                self.rate_stamps.append(m.stamp_ns)
        elif m.topic == t.color:
            buf.add(m.topic, m.stamp_ns, bytes(m.msg.data))
        elif m.topic == t.depth:
            buf.add(m.topic, m.stamp_ns, _depth_mm(m.msg, f"{src.path}: {m.topic}"))
        elif m.topic == t.ground_truth:
            buf.add(m.topic, m.stamp_ns, _centreline(m.msg))

    def _event(self, m: Decoded, reader: LogReader, src: LogSource) -> None:
        rel = str(src.path)
        try:
            event = json.loads(m.msg.data)
            etype, ep = event["type"], _index(event["episode"])
            if ep < 0:
                raise ValueError(f"negative episode index {ep}")
            session = event.get("session", 0) if etype == "start" else 0
            if isinstance(session, bool) or not isinstance(session, int) or session < 0:
                raise ValueError(f"session must be an integer >= 0, got {_short(session)}")
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            why = f"no {exc.args[0]!r} key" if isinstance(exc, KeyError) else str(exc)  # values in it are cut (_short)
            raise FileRejected(
                BAD_EVENT, f"{rel}: malformed event on {self.topics.events} at log_time {m.log_time_ns} ({why})"
            ) from exc
        if etype == "start":
            if self._last_episode is not None and ep - self._last_episode - 1 > MAX_INDEX_GAP:
                raise FileRejected(
                    BAD_EVENT,
                    f"{rel}: start event of episode {ep} at log_time {m.log_time_ns} follows episode {self._last_episode}: "
                    f"more than {MAX_INDEX_GAP} episodes cannot have been lost between them",
                )
            if self._open is not None:
                self._close(self._open)
            if self._last_episode is not None and ep > self._last_episode + 1:
                # Whole episodes whose events sat in a damaged or missing region.
                lost_in = "; ".join(f"{Path(d['file']).name}: {d['reason']}" for d in self.quality.damage[-3:]) or "; ".join(
                    f"{Path(d.file).name}: {d.reason}" for d in reader.damage[-3:]
                )
                for missing in range(self._last_episode + 1, ep):
                    self.quality.skip(missing, rel, f"episode events lost ({lost_in or 'not in the logs'})")
            self._last_episode = ep
            self._open = EpisodeBuffer(ep, m.stamp_ns, rel, src.recording, mode=event.get("mode"), session=session)
            if m.stamp_ns <= self._damaged_until:
                self._open.damaged.append("starts inside a damaged region")
        elif etype == "end" and self._open is not None and self._open.episode == ep:
            self._open.end_ns = m.stamp_ns
            self._close(self._open)
            self._open = None

    def _close(self, buf: EpisodeBuffer) -> None:
        table = build_episode(buf, self.topics, self.cfg, self.quality)
        if table is None or buf.end_ns is None:
            return
        pending = self.pending / f"{self._n_written:06d}.parquet"
        self._n_written += 1
        write_table(pending, table, RAW_EPISODE_SCHEMA)
        self.kept.append(
            KeptEpisode(
                buf.episode, buf.recording, buf.session, buf.file, buf.start_ns, buf.end_ns, table.num_rows, buf.mode, pending
            )
        )

    def _reject(self, before: _Before, rel: str, reason: str, error: str) -> None:
        """Skip a whole file: every episode with data in it, and what it added to the counters and camera."""
        why = f"has data in skipped file {rel} ({reason})"
        for ep in self.kept[before.n_kept :]:
            ep.pending.unlink()
            self.quality.skip(ep.source_index, ep.source_file, why)
        del self.kept[before.n_kept :]
        if self._open is not None:
            self.quality.skip(self._open.episode, self._open.file, why)
            self._open = None
        del self.rate_stamps[before.n_rate_stamps :]
        self.camera, self._damaged_until = before.camera, before.damaged_until
        self.quality.restore(before.counters)
        self.quality.fail_file(rel, reason, error)


def _no_usable(source: Path, quality: Quality) -> str:
    failed = [f["error"] for f in quality.files_failed[:3]]
    reasons = [f"episode {s['episode']}: {s['reason']}" for s in quality.episodes_skipped[:5]]
    return f"{source}: no usable episode ({'; '.join(reasons + failed) or 'no episode events'})"


def ingest_logs(source: Path, out_dir: Path, log_cfg: LogConfig, cfg: IngestConfig, material: str) -> dict[str, Any]:
    """Ingest every log under ``source`` into ``out_dir`` (episodes, meta, quality), swapped in only on success."""
    t_wall = time.perf_counter()
    out_dir = Path(out_dir)
    quality = Quality()
    try:
        sources = find_log_sources(Path(source))
        if not sources:
            raise DataError(f"{source}: no MCAP files or rosbag2 folders found")
        with staged_output(out_dir) as staging:
            scan = EpisodeScan(log_cfg.topics, cfg, quality, staging / "pending")
            for src in sources:
                scan.read(src)
            scan.finish()
            if not scan.kept:
                raise DataError(_no_usable(Path(source), quality))
            indexed, quality.renumbered = assign_indices(scan.kept)
            split = split_episodes([i for i, _ in indexed], cfg)
            place_episodes(indexed, staging / "episodes")
            index_of = {ep.pending: i for i, ep in indexed}
            quality.episodes_kept = [index_of[ep.pending] for ep in scan.kept]
            info = _info(indexed, split, scan, quality, log_cfg, cfg, material)
            atomic_write_json(staging / "meta" / "info.json", info)
            atomic_write_json(staging / "quality.json", quality.report())
    except WriteError:
        raise  # the output: one line naming it (pipeline.edges.cli), the old outputs intact
    except OSError as exc:  # reading an input folder or file
        raise DataError(f"{exc.filename or source}: unreadable ({exc.strerror or exc})") from exc
    wall = time.perf_counter() - t_wall
    return {"info": info, "quality": quality, "wall_s": wall, "n_messages": scan.n_messages, "n_bytes": scan.n_bytes}


def _info(
    indexed: list[tuple[int, KeptEpisode]],
    split: dict[str, list[int]],
    scan: EpisodeScan,
    quality: Quality,
    log_cfg: LogConfig,
    cfg: IngestConfig,
    material: str,
) -> dict[str, Any]:
    """The content of ``meta/info.json`` (LeRobot-style dataset metadata)."""
    lengths = np.array([ep.length for _, ep in indexed])
    rate = float(1e9 / np.median(np.diff(scan.rate_stamps))) if len(scan.rate_stamps) > 2 else None
    return {
        "codebase_version": "dlo-offline-gcrl/1",
        "material": material,
        "fps": cfg.fps,
        "source_rate_hz": rate,
        "total_episodes": len(indexed),
        "total_frames": int(lengths.sum()),
        "episode_length": {
            "mean": float(lengths.mean()),
            "std": float(lengths.std()),
            "min": int(lengths.min()),
            "max": int(lengths.max()),
        },
        "split": split,
        "camera": scan.camera.__dict__,
        "features": FEATURES,
        "alignment": {
            "grid": f"t_k = t_start + k/{cfg.fps:g} s on header stamps",
            "pose": "linear interpolation (yaw unwrapped)",
            "cmd": "zero-order hold",
            "camera": f"latest frame at or before t_k, null if older than {cfg.max_camera_age_s} s",
            "ground_truth": "nearest sample, resampled to 18 points by arc length",
        },
        "topics": log_cfg.topics.__dict__,
        "sources": {f: file_digest(Path(f)) for f in quality.files_read},
        "sessions": session_runs([(i, ep.session) for i, ep in indexed]),
        "episodes": [ep.meta(i) for i, ep in indexed],
        "renumbered": quality.renumbered,
    }
