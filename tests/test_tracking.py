"""Tests of pipeline/tracking/ on real MuJoCo renders (small sequences), encoded as ingest stores frames."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np
import pytest

from pipeline.core.config import ConfigError, from_mapping
from pipeline.core.errors import DataError
from pipeline.dataset.episodes import TRACK_FILLED, TRACK_LOST, TRACK_OK, TRACK_REINIT
from pipeline.rig.control import ControlConfig
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig
from pipeline.tracking import (
    CameraModel,
    Frame,
    FrameError,
    FrameResult,
    HsvRange,
    LatticeTracker,
    OnlineTracker,
    TrackerConfig,
    decode_frame,
    make_online_tracker,
    observe_dlo,
    point_cloud,
    postprocess,
    segment_dlo,
    track_episode,
    track_frames,
    tracking_errors,
)
from tests.tracking_harness import SimSequence, encode_frame, record_sim_sequence

SIM = SimConfig()
CAMERA = CameraModel.from_config(SIM.camera)
CFG = TrackerConfig()

# From the start: a strong bow (grippers 0.32 m apart on a 0.55 m DLO, yawed
# inwards), then an S shape. Faster than collection's nominal speed (FAST).
WAYPOINTS = [
    (np.array([0.5, 0.16, 0.6]), np.array([0.5, -0.16, -0.6])),
    (np.array([0.44, 0.16, 0.7]), np.array([0.52, -0.16, 0.7])),
]
FAST = RigConfig(control=dataclasses.replace(ControlConfig(), nominal_speed_mps=0.045, nominal_yaw_rate_rps=0.3))


def _record(material: str) -> SimSequence:
    rig = SimRig(SIM, FAST, material)
    rig.reset_start()
    try:
        return record_sim_sequence(rig, WAYPOINTS, frame_period_s=0.1, settle_s=0.3)
    finally:
        rig.sim.close()


@pytest.fixture(scope="module")
def sequences() -> dict[str, SimSequence]:
    return {material: _record(material) for material in ("soft", "elastic")}


def _chord_deviation(shape: np.ndarray) -> float:
    """Largest distance (m) of a shape's points from the chord between its ends."""
    a, b = shape[0], shape[-1]
    chord = (b - a) / np.linalg.norm(b - a)
    return float(np.abs((shape - a) @ np.array([-chord[1], chord[0]])).max())


def _decoded(seq: SimSequence) -> list[Frame]:
    return list(seq.frames())


def _track(frames: Sequence[Frame | None], seq: SimSequence, material: str) -> list[FrameResult]:
    """Raw per-frame results of a fresh online tracker (the chain the track stage runs)."""
    return track_frames(OnlineTracker(CFG, material, CAMERA), frames, seq.left_poses, seq.right_poses)


# -- accuracy and temporal tracking ---------------------------------------------------


@pytest.mark.parametrize("material", ["soft", "elastic"])
@pytest.mark.slow
def test_tracking_error_within_targets(sequences: dict[str, SimSequence], material: str) -> None:
    seq = sequences[material]
    shapes, quality = track_episode(OnlineTracker(CFG, material, CAMERA), seq.frames(), seq.left_poses, seq.right_poses)
    assert shapes.shape == (len(seq), CFG.n_points, 2)
    assert quality.dtype == np.int8
    assert (quality == TRACK_OK).all()
    err = tracking_errors(shapes, seq.gt_shapes)
    assert err["mean_mm"] <= 3.0, err
    assert err["p95_mm"] <= 10.0, err
    # The ends are hidden under the grippers; the pose constraint anchors them.
    end_err = np.linalg.norm(shapes[:, [0, -1]] - seq.gt_shapes[:, [0, -1]], axis=-1)
    assert end_err.max() < 3e-3


@pytest.mark.slow
def test_tracker_carries_a_bent_shape(sequences: dict[str, SimSequence]) -> None:
    seq = sequences["soft"]
    frames = _decoded(seq)
    results = _track(frames, seq, "soft")
    # The motion ends strongly bent, and the carried lattice followed it
    # without ever needing a re-initialisation.
    assert min(_chord_deviation(g) for g in seq.gt_shapes[len(seq) // 3 :]) > 0.05
    assert all(r.status == TRACK_OK for r in results)
    final = results[-1]
    assert final.centreline.shape == (CFG.n_sections, 3)
    assert np.linalg.norm(final.shape - seq.gt_shapes[-1], axis=1).mean() < 3e-3
    # A fresh tracker, laid straight between the same grippers, cannot explain the bent frame:
    # its first frame is fitted from the cloud (the geodesic guess), and finds the bend.
    rgb, depth = frames[-1]
    pts = observe_dlo(rgb, depth, CFG.hsv_for("soft"), CAMERA, CFG)
    fresh = LatticeTracker(CFG)
    fresh.reset(seq.left_poses[-1], seq.right_poses[-1])
    first = fresh.update(pts, seq.left_poses[-1], seq.right_poses[-1])
    assert first.status == TRACK_OK
    assert np.linalg.norm(first.shape - seq.gt_shapes[-1], axis=1).mean() < 3e-3


@pytest.mark.slow
def test_lost_when_dlo_not_seen_then_clean_recovery(sequences: dict[str, SimSequence]) -> None:
    seq = sequences["soft"]
    decoded = _decoded(seq)
    blank_at = range(18, 21)  # while the DLO is bending
    table = np.broadcast_to(decoded[0][0][5, 5], decoded[0][0].shape).copy()  # all-table image
    frames: list[Frame | None] = [(table, d[1]) if k in blank_at else d for k, d in enumerate(decoded)]
    frames[blank_at[-1]] = None  # a frame the recording lacks
    results = _track(frames, seq, "soft")
    status = np.array([r.status for r in results])
    assert (status[list(blank_at)] == TRACK_LOST).all()
    assert all(results[k].n_points == 0 for k in blank_at)
    assert status[blank_at[-1] + 1] == TRACK_REINIT
    assert (status[blank_at[-1] + 2 :] == TRACK_OK).all()
    after = np.stack([r.shape for r in results[blank_at[-1] + 1 :]])
    assert tracking_errors(after, seq.gt_shapes[blank_at[-1] + 1 :])["mean_mm"] < 3.0
    # LOST frames hold the last good shape.
    np.testing.assert_array_equal(results[blank_at[0]].shape, results[blank_at[0] - 1].shape)
    # After post-processing the short gap is interpolated.
    shapes, quality = postprocess(np.stack([r.shape for r in results]), status, CFG)
    assert (quality[list(blank_at)] == TRACK_FILLED).all()
    assert quality[blank_at[-1] + 1] == TRACK_REINIT
    assert tracking_errors(shapes[list(blank_at)], seq.gt_shapes[list(blank_at)])["mean_mm"] < 10.0


@pytest.mark.slow
def test_partial_occlusion_is_bridged_by_the_lattice(sequences: dict[str, SimSequence]) -> None:
    seq = sequences["elastic"]
    frames = _decoded(seq)
    hidden = range(15, 27)
    for k in hidden:  # a 5 cm band across the middle of the DLO, e.g. an arm
        rgb = frames[k][0].copy()
        rgb[:, 200:220] = frames[k][0][5, 5]
        frames[k] = (rgb, frames[k][1])
    results = _track(frames, seq, "elastic")
    assert all(r.status == TRACK_OK for r in results)
    shapes = np.stack([r.shape for r in results])
    assert tracking_errors(shapes[list(hidden)], seq.gt_shapes[list(hidden)])["p95_mm"] < 10.0
    assert tracking_errors(shapes[hidden[-1] + 1 :], seq.gt_shapes[hidden[-1] + 1 :])["mean_mm"] < 3.0


def test_empty_cloud_on_first_frame_is_lost() -> None:
    tracker = LatticeTracker(CFG)
    left, right = np.array([0.5, 0.275, 0.0]), np.array([0.5, -0.275, 0.0])
    res = tracker.update(np.zeros((0, 3)), left, right)
    assert res.status == TRACK_LOST and res.n_points == 0
    assert np.isfinite(res.shape).all()
    np.testing.assert_allclose(res.shape[[0, -1]], [left[:2], right[:2]])


# -- post-processing on crafted sequences -------------------------------------------------


def _moving_line(T: int) -> np.ndarray:
    """A straight 18-point shape sliding 2 mm per frame along x."""
    base = np.stack([np.full(18, 0.5), np.linspace(0.275, -0.275, 18)], axis=1)
    return base[None] + np.arange(T)[:, None, None] * np.array([0.002, 0.0])


def test_postprocess_rejects_jumps_and_fills_gaps() -> None:
    T = 30
    truth = _moving_line(T)
    shapes = truth.copy()
    status = np.full(T, TRACK_OK, np.int8)
    shapes[7] += np.array([0.0, 0.05])  # a 5 cm outlier
    shapes[12:14] = np.nan  # a short gap
    status[12:14] = TRACK_LOST
    status[20:28] = TRACK_LOST  # a long gap (> max_gap_frames)
    shapes[20:28] = 0.0
    shapes_in, status_in = shapes.copy(), status.copy()

    out, quality = postprocess(shapes, status, CFG)

    np.testing.assert_array_equal(shapes, shapes_in)  # inputs untouched
    np.testing.assert_array_equal(status, status_in)
    assert quality[7] == TRACK_FILLED
    assert (quality[12:14] == TRACK_FILLED).all()
    np.testing.assert_allclose(out[7], truth[7], atol=1e-9)
    np.testing.assert_allclose(out[12:14], truth[12:14], atol=1e-9)
    assert (quality[20:28] == TRACK_LOST).all()
    np.testing.assert_array_equal(out[20:28], np.broadcast_to(out[19], out[20:28].shape))
    others = np.setdiff1d(np.arange(T), [7, 12, 13, *range(20, 28)])
    assert (quality[others] == TRACK_OK).all()
    np.testing.assert_allclose(out[others], truth[others], atol=1e-12)


def test_postprocess_smoothing_and_leading_gap() -> None:
    T = 12
    truth = _moving_line(T)
    rng = np.random.default_rng(0)
    noisy = truth + rng.normal(0, 5e-4, truth.shape)
    status = np.full(T, TRACK_OK, np.int8)
    status[:2] = TRACK_LOST  # nothing before: held from the first good frame
    cfg = dataclasses.replace(CFG, smoothing_frames=3)
    out, quality = postprocess(noisy, status, cfg)
    assert (quality[:2] == TRACK_LOST).all()
    inner = slice(3, T - 1)
    assert np.abs(out[inner] - truth[inner]).mean() < np.abs(noisy[inner] - truth[inner]).mean()


def test_tracking_errors_in_millimetres_for_any_point_layout() -> None:
    truth = _moving_line(4)
    pred = truth + np.array([0.003, 0.004])  # 5 mm off at every point
    pred[2, 5] += np.array([0.0, 0.01])  # one point (3, 14) mm off
    err = tracking_errors(pred, truth)
    assert err["mean_mm"] == pytest.approx((71 * 5.0 + np.hypot(3, 14)) / 72)
    assert err["max_mm"] == pytest.approx(np.hypot(3, 14))
    assert err["p95_mm"] == pytest.approx(5.0)
    assert tracking_errors(pred.reshape(4, -1), truth.reshape(-1, 2)) == err  # flattened rows: same points
    with pytest.raises(ValueError, match="different or no xy points"):
        tracking_errors(pred[:3], truth)


@pytest.mark.slow
def test_online_tracker_update_is_the_track_chain(sequences: dict[str, SimSequence]) -> None:
    """The evaluation loop's per-frame call gives the shapes the track stage gets."""
    seq = sequences["elastic"].head(12)
    online = make_online_tracker(CFG, "elastic", SIM.camera)
    poses = zip(seq.left_poses, seq.right_poses, strict=True)
    shapes = [online.update(rgb, depth, left, right) for (rgb, depth), (left, right) in zip(seq.frames(), poses, strict=True)]
    results = _track(_decoded(seq), seq, "elastic")
    np.testing.assert_array_equal(np.stack(shapes), np.stack([r.shape for r in results]))
    assert online.last is not None and online.last.status == TRACK_OK


# -- segmentation and point cloud ---------------------------------------------------------


def test_segment_handles_red_hue_wraparound() -> None:
    hsv = np.zeros((1, 4, 3), np.uint8)
    hsv[0] = [(2, 220, 200), (176, 220, 200), (108, 49, 182), (27, 230, 230)]  # red, red, table, yellow
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    np.testing.assert_array_equal(segment_dlo(rgb, CFG.hsv_for("soft"))[0], [True, True, False, False])
    np.testing.assert_array_equal(segment_dlo(rgb, CFG.hsv_for("elastic"))[0], [False, False, False, True])


def test_point_cloud_deprojects_to_table_frame() -> None:
    cam = SIM.camera
    # A flat surface 2 mm above the table, seen by the top-down camera.
    depth = np.full((cam.height, cam.width), cam.position[2] - 0.002, np.float32)
    mask = np.zeros_like(depth, bool)
    mask[100:104, 50:60] = True
    cfg = dataclasses.replace(CFG, voxel_m=0.0)
    pts = point_cloud(mask, depth, CAMERA, cfg)
    assert pts.shape == (40, 3)
    np.testing.assert_allclose(pts[:, 2], 0.002, atol=1e-6)  # float32 depth
    # Image right is world -y, image down is world -x (sim.CameraConfig).
    u, v = 55, 102
    K = CAMERA.K
    z = cam.position[2] - 0.002
    expect = np.array([cam.position[0] - (v - K[1, 2]) * z / K[1, 1], cam.position[1] - (u - K[0, 2]) * z / K[0, 0]])
    np.testing.assert_allclose(pts[np.argmin(np.linalg.norm(pts[:, :2] - expect, axis=1)), :2], expect, atol=1e-6)


# -- decoding -----------------------------------------------------------------------------------


@pytest.mark.slow
def test_decode_roundtrip(sequences: dict[str, SimSequence]) -> None:
    seq = sequences["elastic"]
    rgb, depth = decode_frame(seq.color_jpeg[0], seq.depth_mm[0], seq.width, seq.height, "frame 0")
    assert rgb.shape == (SIM.camera.height, SIM.camera.width, 3) and rgb.dtype == np.uint8
    assert depth.dtype == np.float32 and 0.7 < float(np.median(depth)) < 0.76
    c, d = encode_frame(rgb, depth)
    assert d == seq.depth_mm[0]  # millimetre depth survives the round trip exactly
    rgb2, depth2 = decode_frame(c, d, seq.width, seq.height, "frame 0")
    np.testing.assert_array_equal(depth2, depth)
    assert np.abs(rgb2.astype(int) - rgb.astype(int)).mean() < 3.0  # JPEG is lossy, not wrong


@pytest.mark.slow
def test_decode_rejects_bad_input(sequences: dict[str, SimSequence]) -> None:
    seq = sequences["soft"]
    jpeg, depth, w, h = seq.color_jpeg[0], seq.depth_mm[0], seq.width, seq.height
    with pytest.raises(FrameError, match=r"ep 3 frame 7: colour image is not a decodable JPEG"):
        decode_frame(jpeg[: len(jpeg) // 2], depth, w, h, "ep 3 frame 7")
    with pytest.raises(FrameError, match="not a decodable JPEG"):
        decode_frame(b"not an image", depth, w, h, "f")
    garbled = jpeg[:2] + bytes(len(jpeg) - 4) + jpeg[-2:]
    with pytest.raises(FrameError, match="not a decodable JPEG"):
        decode_frame(garbled, depth, w, h, "f")
    small = cv2.imencode(".jpg", np.zeros((120, 212, 3), np.uint8))[1].tobytes()
    with pytest.raises(FrameError, match=r"colour image is 212x120, camera_info says 424x240"):
        decode_frame(small, depth, w, h, "f")
    with pytest.raises(FrameError, match=r"depth image has 101760 bytes, expected 203520 for 424x240"):
        decode_frame(jpeg, depth[: len(depth) // 2], w, h, "f")
    assert issubclass(FrameError, DataError)  # a stage reports it as one error line, exit status 2


# -- configuration ----------------------------------------------------------------------------------


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"tracking\.jump_window: must be odd"):
        from_mapping(TrackerConfig, {"jump_window": 4}, "tracking")
    with pytest.raises(ConfigError, match=r"tracking\.voxel_size: unknown key"):
        from_mapping(TrackerConfig, {"voxel_size": 0.003}, "tracking")
    with pytest.raises(ConfigError, match=r"tracking\.hsv\.soft\.sat: inverted bounds"):
        from_mapping(TrackerConfig, {"hsv": {"soft": {"hue": [170, 10], "sat": [200, 100]}}}, "tracking")
    cfg = from_mapping(TrackerConfig, {"hsv": {"soft": {"hue": [170, 10]}}, "iterations": 8}, "tracking")
    assert cfg.hsv["soft"] == HsvRange(hue=(170, 10)) and cfg.iterations == 8
    with pytest.raises(ConfigError, match="no colour range for material 'elastic'"):
        cfg.hsv_for("elastic")
