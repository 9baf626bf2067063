"""The raw-log topic contract: ROS 2 (CDR) messages in MCAP files.

A real rig recording the same topics with ``ros2 bag record -s mcap`` is
processed by the same stages. Every topic uses a standard ROS 2 message type:

=========================  ===============================  =========  ===========================
param key (``logs.topics``) default topic                    type       rate
=========================  ===============================  =========  ===========================
``left_pose``              ``/yumi/left/pose``              geometry_msgs/msg/PoseStamped   20 Hz, measured
``right_pose``             ``/yumi/right/pose``             geometry_msgs/msg/PoseStamped   20 Hz, measured
``left_cmd``               ``/yumi/left/pose_desired``      geometry_msgs/msg/PoseStamped   20 Hz, commanded
``right_cmd``              ``/yumi/right/pose_desired``     geometry_msgs/msg/PoseStamped   20 Hz, commanded
``color``                  ``/camera/color/image_raw/compressed``  sensor_msgs/msg/CompressedImage  camera rate
``depth``                  ``/camera/aligned_depth_to_color/image_raw``  sensor_msgs/msg/Image (16UC1, mm)  camera rate
``camera_info``            ``/camera/color/camera_info``    sensor_msgs/msg/CameraInfo      camera rate
``tf_static``              ``/tf_static``                   tf2_msgs/msg/TFMessage          once per file
``ground_truth``           ``/dlo/centreline_gt``           geometry_msgs/msg/PoseArray     20 Hz, sim only
``events``                 ``/episode/event``               std_msgs/msg/String (JSON)      on change
=========================  ===============================  =========  ===========================

Poses are in the ``table`` frame: x, y in metres, yaw as a z-rotation
quaternion. ``tf_static`` carries the calibrated camera pose
``table -> camera_color_optical_frame``. Episode events are JSON objects:
``{"type": "start", "episode": k, "mode": ..., "session": s}``,
``{"type": "target", "episode": k, "left": [x, y, yaw], "right": [...]}``,
``{"type": "end", "episode": k}``. ``session`` (an integer >= 0) names the
continuous chain the episode belongs to: a session starts with the DLO
straight and its episodes follow each other without a reset (each starts
where the previous one ended); a new session (another day at the rig, a
fresh sim rig) starts straight again. A start event without ``session`` is
session 0 (a real-rig log that does not state it is one chain). The sim also
stores ``"session": "s"`` in each file's ``rig`` metadata record, for a
person reading the file; the readers use the start event only. ``log_time``
is the (sim) time in nanoseconds; chunks are zstd-compressed.

Both directions of the contract live here:

* :class:`LogWriter` writes one file (under a ``.partial`` name until
  :meth:`LogWriter.commit`);
* :class:`LogReader` streams one file's contract messages as
  :class:`Decoded` (topic, header stamp, log time, message). It never
  crashes on damage: a truncated file, a corrupted chunk (CRC or zstd
  failure) or an undecodable message becomes a :class:`Damage` entry and the
  rest is still read. A wrong schema on a contract topic, or a file that is
  not MCAP at all, is a :class:`~pipeline.core.errors.DataError`. Messages on other
  topics (``/rosout``) are skipped. The two high-rate fixed-layout types
  (PoseStamped, PoseArray) are decoded by hand-written CDR readers
  (:data:`FAST_DECODERS`; a PoseArray then carries ``positions`` (K, 3)
  only); the generic ``mcap_ros2`` decoder handles every other type and
  any message the fast path declines (big-endian CDR).

Ingest (:mod:`pipeline.ingest.ingestion`) and evaluation scoring
(:mod:`pipeline.evaluation.scoring`) read logs only through the reader.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from pipeline.core.config import check, check_range
from pipeline.core.errors import DataError
from pipeline.core.files import write_error, writing

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
STRING = "std_msgs/msg/String"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

TABLE_FRAME = "table"
OPTICAL_FRAME = "camera_color_optical_frame"


@dataclass(frozen=True)
class Topics:
    left_pose: str = "/yumi/left/pose"
    right_pose: str = "/yumi/right/pose"
    left_cmd: str = "/yumi/left/pose_desired"
    right_cmd: str = "/yumi/right/pose_desired"
    color: str = "/camera/color/image_raw/compressed"
    depth: str = "/camera/aligned_depth_to_color/image_raw"
    camera_info: str = "/camera/color/camera_info"
    tf_static: str = "/tf_static"
    ground_truth: str = "/dlo/centreline_gt"
    events: str = "/episode/event"

    def validate(self, prefix: str) -> None:
        names = [getattr(self, f.name) for f in fields(self)]
        for f in fields(self):
            check(getattr(self, f.name).startswith("/"), f"{prefix}.{f.name}", "topic must start with '/'")
        check(len(set(names)) == len(names), prefix, "topic names must be distinct")

    def types(self) -> dict[str, str]:
        """Topic name -> ROS 2 type name."""
        return {
            self.left_pose: POSE_STAMPED,
            self.right_pose: POSE_STAMPED,
            self.left_cmd: POSE_STAMPED,
            self.right_cmd: POSE_STAMPED,
            self.color: COMPRESSED_IMAGE,
            self.depth: IMAGE,
            self.camera_info: CAMERA_INFO,
            self.tf_static: TF_MESSAGE,
            self.ground_truth: POSE_ARRAY,
            self.events: STRING,
        }


@dataclass(frozen=True)
class LogConfig:
    rate_hz: float = 20.0
    camera_rate_hz: float = 10.0
    chunk_size_bytes: int = 4 * 1024 * 1024
    topics: Topics = field(default_factory=Topics)

    def validate(self, prefix: str) -> None:
        check_range(self.rate_hz, f"{prefix}.rate_hz", lo=1.0, hi=1000.0)
        check_range(self.camera_rate_hz, f"{prefix}.camera_rate_hz", lo=0.1, hi=self.rate_hz)
        check_range(self.chunk_size_bytes, f"{prefix}.chunk_size_bytes", lo=1024, hi=1 << 30)


def msgdefs() -> dict[str, str]:
    """Full ROS 2 message definitions (with dependencies) for the contract's types."""
    text = resources.files("pipeline.rawlog").joinpath("ros2_msgdefs.json").read_text()
    return json.loads(text)


def stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def header(t_ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": stamp(t_ns), "frame_id": frame_id}


def pose_msg(t_ns: int, pose: np.ndarray, z_m: float = 0.0) -> dict[str, Any]:
    yaw = float(pose[2])
    return {
        "header": header(t_ns, TABLE_FRAME),
        "pose": {
            "position": {"x": float(pose[0]), "y": float(pose[1]), "z": z_m},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
        },
    }


def pose_from_msg(msg: Any) -> np.ndarray:
    """(x, y, yaw) from a decoded PoseStamped (attribute access)."""
    p, q = msg.pose.position, msg.pose.orientation
    yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    return np.array([p.x, p.y, yaw])


def stamp_ns(msg_header: Any) -> int:
    return int(msg_header.stamp.sec) * 1_000_000_000 + int(msg_header.stamp.nanosec)


class LogWriter:
    """Writes one MCAP file of the topic contract.

    The file is written under a ``.partial`` name; :meth:`close` (also on an
    exception or ``KeyboardInterrupt``) writes the footer, and only a clean
    :meth:`commit` renames it to its final name. A failed write (a full disk)
    is a :class:`~pipeline.core.files.WriteError` naming the final name.
    """

    def __init__(self, path: Path, cfg: LogConfig) -> None:
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        self.cfg = cfg
        self.topics = cfg.topics
        with writing(self.path):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.partial_path, "wb")
        self._writer = Ros2Writer(self._file, chunk_size=cfg.chunk_size_bytes, compression=CompressionType.ZSTD)
        defs = msgdefs()
        self._schemas = {name: self._writer.register_msgdef(name, defs[name]) for name in defs}
        self._types = self.topics.types()
        self._seq: dict[str, int] = {}
        self._closed = False

    def write(self, topic: str, message: dict[str, Any], t_ns: int) -> None:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        try:
            self._writer.write_message(
                topic, self._schemas[self._types[topic]], message, log_time=t_ns, publish_time=t_ns, sequence=seq
            )
        except OSError as exc:
            raise write_error(self.path, exc) from exc

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with writing(self.path):
                try:
                    self._writer.finish()
                finally:
                    self._file.close()

    def commit(self) -> Path:
        self.close()
        with writing(self.path):
            self.partial_path.replace(self.path)
        return self.path

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        # The footer is written whatever happened; the file keeps its
        # .partial name unless the body committed it.
        self.close()

    # -- typed helpers -------------------------------------------------------
    def write_pose(self, topic: str, t_ns: int, pose: np.ndarray, z_m: float = 0.0) -> None:
        self.write(topic, pose_msg(t_ns, pose, z_m), t_ns)

    def write_event(self, t_ns: int, event: dict[str, Any]) -> None:
        self.write(self.topics.events, {"data": json.dumps(event, sort_keys=True)}, t_ns)

    def write_centreline(self, t_ns: int, points: np.ndarray) -> None:
        poses = [
            {
                "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            }
            for p in points
        ]
        self.write(self.topics.ground_truth, {"header": header(t_ns, TABLE_FRAME), "poses": poses}, t_ns)

    def write_camera(self, t_ns: int, jpeg: bytes, depth_mm: np.ndarray, K: np.ndarray) -> None:
        h, w = depth_mm.shape
        self.write(self.topics.color, {"header": header(t_ns, OPTICAL_FRAME), "format": "jpeg", "data": jpeg}, t_ns)
        self.write(
            self.topics.depth,
            {
                "header": header(t_ns, OPTICAL_FRAME),
                "height": h,
                "width": w,
                "encoding": "16UC1",
                "is_bigendian": 0,
                "step": 2 * w,
                "data": depth_mm.astype("<u2").tobytes(),
            },
            t_ns,
        )
        self.write(self.topics.camera_info, camera_info_msg(t_ns, K, w, h), t_ns)

    def write_tf_static(self, t_ns: int, rot: np.ndarray, trans: np.ndarray) -> None:
        qw, qx, qy, qz = rotation_to_quat(rot)
        tf = {
            "header": header(t_ns, TABLE_FRAME),
            "child_frame_id": OPTICAL_FRAME,
            "transform": {
                "translation": {"x": float(trans[0]), "y": float(trans[1]), "z": float(trans[2])},
                "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
            },
        }
        self.write(self.topics.tf_static, {"transforms": [tf]}, t_ns)


def camera_info_msg(t_ns: int, K: np.ndarray, width: int, height: int) -> dict[str, Any]:
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    return {
        "header": header(t_ns, OPTICAL_FRAME),
        "height": height,
        "width": width,
        "distortion_model": "plumb_bob",
        "d": [0.0] * 5,
        "k": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def rotation_to_quat(rot: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        return (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    i = int(np.argmax(np.diag(m)))
    if i == 0:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        return ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    if i == 1:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        return ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
    return ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)


def quat_to_rotation(w: float, x: float, y: float, z: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Damage:
    """Part of a file could not be read; messages in [start_ns, end_ns] are lost."""

    file: str
    start_ns: int
    end_ns: int
    reason: str


@dataclass
class Decoded:
    topic: str
    stamp_ns: int
    log_time_ns: int
    msg: Any


class _Ns:
    """Attribute bag standing in for a decoded message on the fast paths."""

    def __init__(self, **kw: Any) -> None:
        self.__dict__.update(kw)


def _cdr_header(data: bytes) -> tuple[int, int, int] | None:
    """(sec, nanosec, offset after frame_id) of a little-endian CDR std_msgs/Header."""
    if len(data) < 16 or data[1] != 1:  # only CDR_LE takes the fast path
        return None
    sec, nsec, n = struct.unpack_from("<iII", data, 4)
    return sec, nsec, 16 + n


def _fast_pose_stamped(data: bytes) -> Any:
    head = _cdr_header(data)
    if head is None:
        return None
    sec, nsec, pos = head
    pos = 4 + ((pos - 4 + 7) & ~7)
    x, y, z, qx, qy, qz, qw = struct.unpack_from("<7d", data, pos)
    return _Ns(
        header=_Ns(stamp=_Ns(sec=sec, nanosec=nsec)),
        pose=_Ns(position=_Ns(x=x, y=y, z=z), orientation=_Ns(x=qx, y=qy, z=qz, w=qw)),
    )


def _fast_pose_array(data: bytes) -> Any:
    """PoseArray as positions only (N, 3): all that ingest reads of it."""
    head = _cdr_header(data)
    if head is None:
        return None
    sec, nsec, pos = head
    pos = 4 + ((pos - 4 + 3) & ~3)
    (count,) = struct.unpack_from("<I", data, pos)
    pos = 4 + ((pos + 4 - 4 + 7) & ~7)
    arr = np.frombuffer(data, dtype="<f8", count=7 * count, offset=pos).reshape(count, 7)
    return _Ns(header=_Ns(stamp=_Ns(sec=sec, nanosec=nsec)), positions=arr[:, :3].copy())


# Hand-written CDR decoders for the two high-rate fixed-layout types; the
# generic mcap_ros2 decoder handles everything else (and is the fallback).
FAST_DECODERS = {"geometry_msgs/msg/PoseStamped": _fast_pose_stamped, "geometry_msgs/msg/PoseArray": _fast_pose_array}


class LogReader:
    """Streams decoded contract messages from one MCAP file."""

    def __init__(self, path: Path, topics: Topics) -> None:
        self.path = Path(path)
        self.expected = topics.types()
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._decoders: dict[int, Any] = {}
        self._factory = DecoderFactory()
        self.damage: list[Damage] = []
        self.n_messages = 0
        self.last_time_ns = 0

    def _check_magic(self) -> None:
        with open(self.path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:
            raise DataError(f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)")

    def _decoder(self, channel_id: int) -> Any:
        dec = self._decoders.get(channel_id)
        if dec is not None:
            return dec
        channel = self.channels[channel_id]
        schema = self.schemas.get(channel.schema_id)
        want = self.expected[channel.topic]
        if schema is None or schema.name != want:
            got = None if schema is None else schema.name
            raise DataError(f"{self.path}: topic {channel.topic} has schema {got!r}, expected {want}")
        if schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
            raise DataError(
                f"{self.path}: topic {channel.topic} uses {schema.encoding}/{channel.message_encoding}, expected ros2msg/cdr"
            )
        try:
            dec = self._factory.decoder_for(channel.message_encoding, schema)
        except Exception as exc:  # mcap_ros2 raises bare McapError subclasses and ValueErrors
            raise DataError(f"{self.path}: topic {channel.topic}: unknown or invalid schema {schema.name} ({exc})") from exc
        if dec is None:
            raise DataError(f"{self.path}: topic {channel.topic}: no decoder for schema {schema.name}")
        fast = FAST_DECODERS.get(schema.name)
        if fast is not None:
            generic = dec

            def dec(data: bytes, fast=fast, generic=generic) -> Any:
                msg = fast(data)
                return generic(data) if msg is None else msg

        self._decoders[channel_id] = dec
        return dec

    def _records(self, records: list[Any]) -> Iterator[Decoded]:
        for rec in records:
            if isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                self.channels[rec.id] = rec
            elif isinstance(rec, Message):
                channel = self.channels.get(rec.channel_id)
                if channel is None:
                    raise DataError(f"{self.path}: message on unknown channel id {rec.channel_id}")
                if channel.topic not in self.expected:
                    continue  # other topics (e.g. /rosout) are not part of the contract
                try:
                    msg = self._decoder(rec.channel_id)(rec.data)
                except DataError:
                    raise
                except Exception as exc:
                    self.damage.append(
                        Damage(str(self.path), rec.log_time, rec.log_time, f"undecodable {channel.topic} message ({exc})")
                    )
                    continue
                header = getattr(msg, "header", None)
                stamp = stamp_ns(header) if header is not None else rec.log_time
                if stamp == 0:
                    stamp = rec.log_time
                self.n_messages += 1
                self.last_time_ns = max(self.last_time_ns, rec.log_time)
                yield Decoded(channel.topic, stamp, rec.log_time, msg)

    def __iter__(self) -> Iterator[Decoded]:
        self._check_magic()
        stream = open(self.path, "rb")
        try:
            reader = StreamReader(stream, emit_chunks=True, validate_crcs=False)
            records = reader.records
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except (McapError, EOFError, ValueError, OSError, IndexError) as exc:
                    # Truncated or garbled framing: nothing after this point is trustworthy.
                    self.damage.append(
                        Damage(
                            str(self.path),
                            self.last_time_ns,
                            self.last_time_ns,
                            f"truncated or unreadable after {self.n_messages} messages ({type(exc).__name__}: {exc})",
                        )
                    )
                    break
                if isinstance(rec, Chunk):
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except Exception as exc:  # CRC mismatch, zstd error, bad inner framing
                        self.damage.append(
                            Damage(
                                str(self.path),
                                rec.message_start_time,
                                rec.message_end_time,
                                f"corrupted chunk ({type(exc).__name__}: {exc})",
                            )
                        )
                        continue
                    yield from self._records(inner)
                else:
                    yield from self._records([rec])
        finally:
            stream.close()
