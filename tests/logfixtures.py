"""Writers of small, real MCAP logs in the topic contract for ingest tests.

The episodes are synthetic (no physics) but every message is a real ROS 2 CDR
message written with :class:`pipeline.rawlog.contract.LogWriter`, so the files are
exactly what collection or a real rig produces, minus the physics.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from pipeline.rawlog.contract import LogConfig, LogWriter
from pipeline.rig.sim import CameraConfig

RATE_HZ = 20.0
STEP_NS = 50_000_000


def synthetic_frame(cam: CameraConfig, k: int, rope: bool = True) -> tuple[bytes, np.ndarray]:
    """A table-coloured frame, with a red line standing in for the rope unless ``rope`` is False."""
    rgb = np.full((cam.height, cam.width, 3), (140, 150, 170), np.uint8)
    if rope:
        cv2.line(rgb, (60, 120 + k % 5), (360, 120), (204, 20, 20), 4)
    ok, jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1])
    depth = np.full((cam.height, cam.width), 750, np.uint16)
    return jpeg.tobytes(), depth


class RosbagsSink:
    """The :class:`LogWriter` helper calls, implemented with the ``rosbags``
    package's own rosbag2 writer and CDR serialiser (an independent writer)."""

    def __init__(self, bag_dir: Path, topics) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.T = self.ts.types
        self.topics = topics
        self.writer = Writer(bag_dir, version=8, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.conns: dict[str, object] = {}

    def _write(self, topic: str, typename: str, msg: object, t_ns: int) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, typename, typestore=self.ts)
        self.writer.write(self.conns[topic], t_ns, self.ts.serialize_cdr(msg, typename))

    def _header(self, t_ns: int, frame: str):
        T = self.T
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame
        )

    def write_pose(self, topic: str, t_ns: int, pose: np.ndarray, z_m: float = 0.0) -> None:
        import math

        T = self.T
        yaw = float(pose[2])
        msg = T["geometry_msgs/msg/PoseStamped"](
            header=self._header(t_ns, "table"),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(pose[0]), y=float(pose[1]), z=z_m),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
            ),
        )
        self._write(topic, "geometry_msgs/msg/PoseStamped", msg, t_ns)

    def write_event(self, t_ns: int, event: dict) -> None:
        import json

        self._write(
            self.topics.events, "std_msgs/msg/String", self.T["std_msgs/msg/String"](data=json.dumps(event, sort_keys=True)), t_ns
        )

    def write_centreline(self, t_ns: int, points: np.ndarray) -> None:
        T = self.T
        poses = [
            T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            )
            for p in points
        ]
        msg = T["geometry_msgs/msg/PoseArray"](header=self._header(t_ns, "table"), poses=poses)
        self._write(self.topics.ground_truth, "geometry_msgs/msg/PoseArray", msg, t_ns)

    def write_camera(self, t_ns: int, jpeg: bytes, depth_mm: np.ndarray, K: np.ndarray) -> None:
        T = self.T
        h, w = depth_mm.shape
        frame = "camera_color_optical_frame"
        self._write(
            self.topics.color,
            "sensor_msgs/msg/CompressedImage",
            T["sensor_msgs/msg/CompressedImage"](
                header=self._header(t_ns, frame), format="jpeg", data=np.frombuffer(jpeg, np.uint8)
            ),
            t_ns,
        )
        self._write(
            self.topics.depth,
            "sensor_msgs/msg/Image",
            T["sensor_msgs/msg/Image"](
                header=self._header(t_ns, frame),
                height=h,
                width=w,
                encoding="16UC1",
                is_bigendian=0,
                step=2 * w,
                data=np.frombuffer(depth_mm.astype("<u2").tobytes(), np.uint8),
            ),
            t_ns,
        )
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        info = T["sensor_msgs/msg/CameraInfo"](
            header=self._header(t_ns, frame),
            height=h,
            width=w,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]),
            r=np.eye(3).ravel(),
            p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1.0, 0]),
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        self._write(self.topics.camera_info, "sensor_msgs/msg/CameraInfo", info, t_ns)

    def write_tf_static(self, t_ns: int, rot: np.ndarray, trans: np.ndarray) -> None:
        from pipeline.rawlog.contract import rotation_to_quat

        T = self.T
        qw, qx, qy, qz = rotation_to_quat(rot)
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=self._header(t_ns, "table"),
            child_frame_id="camera_color_optical_frame",
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(trans[0]), y=float(trans[1]), z=float(trans[2])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
            ),
        )
        self._write(self.topics.tf_static, "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](transforms=[tf]), t_ns)

    def commit(self) -> None:
        self.writer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def write_log(
    path: Path,
    episodes: list[int],
    frames_per_episode: int = 40,
    log_cfg: LogConfig | None = None,
    chunk_size: int | None = None,
    tamper: Callable[[int, int, dict], dict | None] | None = None,
    skip_topics: tuple[str, ...] = (),
    gap_episode: int | None = None,
    rosbags_dir: Path | None = None,
    no_rope_episodes: tuple[int, ...] = (),
    start_ns: int = 1_000_000_000,
    bad_event_episode: int | None = None,
    sessions: dict[int, object] | None = None,
) -> Path:
    """Write ``episodes`` (ids) as one MCAP file at 20 Hz, camera at 10 Hz.

    ``tamper(episode, frame, sample)`` may edit or drop (return ``None``) a
    sample ``{"t_ns", "left", "right"}``; ``gap_episode`` removes 0.8 s of
    robot state from that episode. With ``rosbags_dir`` the same stream is
    written as a rosbag2 (MCAP storage) folder by the ``rosbags`` package.
    The recording starts at ``start_ns`` (another recording, another day); the
    start event of ``bad_event_episode`` is written as malformed JSON (our writer only).
    ``sessions`` maps an episode to the ``"session"`` of its start event (none otherwise).
    """
    log_cfg = log_cfg or LogConfig()
    if chunk_size is not None:
        log_cfg = LogConfig(
            rate_hz=log_cfg.rate_hz, camera_rate_hz=log_cfg.camera_rate_hz, chunk_size_bytes=chunk_size, topics=log_cfg.topics
        )
    topics = log_cfg.topics
    cam = CameraConfig()
    K = cam.intrinsics()
    rot, trans = cam.optical_pose()
    t_ns = start_ns
    sink = RosbagsSink(rosbags_dir, topics) if rosbags_dir is not None else LogWriter(path, log_cfg)
    with sink as w:
        w.write_tf_static(t_ns, rot, trans)
        for ep in episodes:
            if ep == bad_event_episode:
                w.write(topics.events, {"data": '{"type": "start", "episode": '}, t_ns)
            else:
                session = {} if sessions is None or ep not in sessions else {"session": sessions[ep]}
                w.write_event(t_ns, {"type": "start", "episode": ep, "mode": "both", **session})
            target_l = np.array([0.45, 0.2, 0.1 * (ep % 3)])
            target_r = np.array([0.5, -0.2, -0.1])
            w.write_event(t_ns, {"type": "target", "episode": ep, "left": target_l.tolist(), "right": target_r.tolist()})
            for k in range(frames_per_episode):
                s = k / frames_per_episode
                sample: dict | None = {
                    "t_ns": t_ns,
                    "left": np.array([0.4 + 0.05 * s, 0.2, 0.1 * s]),
                    "right": np.array([0.5, -0.2 - 0.05 * s, -0.1 * s]),
                }
                if tamper is not None:
                    sample = tamper(ep, k, sample)
                if gap_episode == ep and 10 <= k < 26:
                    sample = None
                if sample is not None:
                    if topics.left_pose not in skip_topics:
                        w.write_pose(topics.left_pose, sample["t_ns"], sample["left"])
                    w.write_pose(topics.right_pose, sample["t_ns"], sample["right"])
                w.write_pose(topics.left_cmd, t_ns, target_l)
                w.write_pose(topics.right_cmd, t_ns, target_r)
                pts = np.stack([np.full(19, 0.5), np.linspace(0.275, -0.275, 19), np.full(19, 0.005)], axis=1)
                w.write_centreline(t_ns, pts)
                if k % 2 == 0 and topics.color not in skip_topics:
                    jpeg, depth = synthetic_frame(cam, k, rope=ep not in no_rope_episodes)
                    w.write_camera(t_ns, jpeg, depth, K)
                t_ns += STEP_NS
            w.write_event(t_ns - STEP_NS, {"type": "end", "episode": ep})
        w.commit()
    return path


def write_wrong_schema_log(path: Path, episodes: list[int], log_cfg: LogConfig | None = None) -> Path:
    """A recording whose episode events are fine but whose left-arm pose topic
    carries another rig's message type (``acme_msgs/msg/GripperPose``)."""
    from mcap_ros2.writer import Writer as Ros2Writer

    from pipeline.rawlog.contract import STRING, msgdefs

    topics = (log_cfg or LogConfig()).topics
    path.parent.mkdir(parents=True, exist_ok=True)
    t_ns = 1_000_000_000
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        event_schema = w.register_msgdef(STRING, msgdefs()[STRING])
        pose_schema = w.register_msgdef("acme_msgs/msg/GripperPose", "float64 x\nfloat64 y\n")
        for ep in episodes:
            w.write_message(topics.events, event_schema, {"data": f'{{"type": "start", "episode": {ep}}}'}, log_time=t_ns)
            for k in range(20):
                w.write_message(topics.left_pose, pose_schema, {"x": 0.4 + 0.001 * k, "y": 0.2}, log_time=t_ns)
                t_ns += STEP_NS
            w.write_message(topics.events, event_schema, {"data": f'{{"type": "end", "episode": {ep}}}'}, log_time=t_ns)
        w.finish()
    return path
