"""pipeline.rig.sim + pipeline.rig.robot with real MuJoCo: the DLO keeps its length, its
ends follow the grippers, it stays on the table, the two materials give
different shapes for the same motion (paper Fig. 6), the shape depends on the
path taken to the same gripper poses (Fig. 3), the state round-trips exactly,
and the top-down camera sees the rope where the geometry says it is."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.shape import N_POINTS, polyline_length, rmse, signed_bow
from pipeline.rig.robot import RigConfig, SimRig, load_snapshot, save_snapshot
from pipeline.rig.sim import SimConfig

SIM = SimConfig()
RIG = RigConfig()
RADIUS_M = SIM.diameter_m / 2
MATERIALS = tuple(SIM.materials)  # the sim's preset table (params.yaml: sim.materials)

Waypoint = tuple[list[float], list[float]]

# A tour of the collection's feasible set (gripper distance 0.25..0.53 m) at the
# default controller speeds: buckle with the ends yawed, translate and turn
# (retargeted mid-motion, so it restarts from a moving state), then stretch.
TOUR: list[Waypoint] = [
    ([0.5, 0.14, 0.6], [0.5, -0.14, -0.6]),
    ([0.4, 0.2, -0.5], [0.55, -0.2, 0.3]),
    ([0.45, 0.26, 0.0], [0.45, -0.26, 0.0]),
]


@dataclass
class Trace:
    """Per control tick: centreline (n+1, 3), gripper (x, y, yaw) left/right."""

    centrelines: np.ndarray
    left: np.ndarray
    right: np.ndarray
    shapes: np.ndarray


def _tour(material: str) -> Trace:
    rig = SimRig(SIM, RIG, material)
    lines, lefts, rights, shapes = [], [], [], []

    def tick() -> None:
        rig.advance(rig.steps_per_tick)
        lines.append(rig.sim.centreline().copy())
        lefts.append(rig.sim.gripper_pose("left"))
        rights.append(rig.sim.gripper_pose("right"))
        shapes.append(rig.sim.shape())

    rate = RIG.control.rate_hz
    for i, (left, right) in enumerate(TOUR):
        T = rig.send_desired(np.array(left), np.array(right))
        n = int((0.5 if i == 1 else 1.0) * T * rate) + (0 if i == 1 else int(0.2 * rate))
        for _ in range(n):
            tick()
    for _ in range(int(1.0 * rate)):  # settle: "after the motion"
        tick()
    assert rig.motion_done()
    return Trace(np.array(lines), np.array(lefts), np.array(rights), np.array(shapes))


@pytest.fixture(scope="module", params=MATERIALS)
def trace(request: pytest.FixtureRequest) -> Trace:
    return _tour(request.param)


def _run(material: str, waypoints: list[Waypoint], settle_s: float = 1.0, sim_cfg: SimConfig = SIM) -> SimRig:
    rig = SimRig(sim_cfg, RIG, material)
    for left, right in waypoints:
        rig.wait(rig.send_desired(np.array(left), np.array(right)) + 0.1)
    rig.wait(settle_s)
    return rig


@pytest.mark.slow
def test_length_is_preserved(trace: Trace) -> None:
    lengths = np.array([polyline_length(c) for c in trace.centrelines])
    assert np.abs(lengths / SIM.length_m - 1).max() < 0.02
    # The paper's 18-point state is a chord approximation of it: never longer,
    # and short by a few percent at most, where the soft rope buckles tightly.
    assert trace.shapes.shape[1:] == (N_POINTS, 2)
    shape_lengths = np.array([polyline_length(s) for s in trace.shapes])
    assert (shape_lengths <= lengths + 1e-9).all()
    assert (shape_lengths / SIM.length_m).min() > 0.95


def test_ends_follow_the_grippers_within_2mm(trace: Trace) -> None:
    for end, grip in ((trace.centrelines[:, 0], trace.left), (trace.centrelines[:, -1], trace.right)):
        target = np.column_stack([grip[:, :2], np.full(len(grip), RADIUS_M)])
        assert np.linalg.norm(end - target, axis=1).max() < 2e-3
    # The grippers also hold the end *tangents* at their yaw (the rope leaves the
    # left gripper along -y at yaw 0, and arrives at the right one along -y).
    first = trace.centrelines[:, 1] - trace.centrelines[:, 0]
    last = trace.centrelines[:, -1] - trace.centrelines[:, -2]
    left_yaw = np.arctan2(first[:, 1], first[:, 0]) + math.pi / 2
    right_yaw = np.arctan2(last[:, 1], last[:, 0]) + math.pi / 2
    assert np.abs(left_yaw - trace.left[:, 2]).max() < 0.05
    assert np.abs(right_yaw - trace.right[:, 2]).max() < 0.05


def test_rope_stays_on_the_table(trace: Trace) -> None:
    z = trace.centrelines[:, :, 2]
    assert z.min() > 0.0
    # 3 mm under the old cubic timing law; the rate-limited law starts each move at full speed and the
    # elastic cord, compressed to 0.28 m on the tour, lifts 4.9 mm where it buckles (soft: < 3 mm)
    assert np.abs(z - RADIUS_M).max() < 6e-3


def test_tour_actually_deforms_the_rope(trace: Trace) -> None:
    """Guards the tests above against a tour that leaves the rope straight."""
    bows = np.array([abs(signed_bow(s)) for s in trace.shapes])
    assert bows.max() > 0.02


@pytest.mark.parametrize(
    "waypoints",
    [
        [([0.5, 0.25, 0.6], [0.5, -0.25, 0.6])],  # nearly straight, ends turned: S shape
        [([0.5, 0.15, 0.0], [0.5, -0.15, 0.0])],  # compressed: buckled
    ],
    ids=["s_shape", "buckle"],
)
@pytest.mark.slow
def test_materials_give_different_shapes_for_the_same_motion(waypoints: list[Waypoint]) -> None:
    soft, elastic = (_run(m, waypoints) for m in MATERIALS)
    for rig in (soft, elastic):
        np.testing.assert_allclose(rig.sim.gripper_pose("left"), waypoints[-1][0], atol=1e-3)
    assert rmse(soft.sim.shape(), elastic.sim.shape()) > 0.01
    # ... and it is the material, not noise: the same material twice is identical.
    again = _run("soft", waypoints)
    assert rmse(soft.sim.shape(), again.sim.shape()) == 0.0


FINAL: Waypoint = ([0.5, 0.14, 0.0], [0.5, -0.14, 0.0])
BEND_CONVEX: Waypoint = ([0.5, 0.14, -0.6], [0.5, -0.14, 0.6])
BEND_CONCAVE: Waypoint = ([0.5, 0.14, 0.6], [0.5, -0.14, -0.6])


@pytest.mark.parametrize("material", MATERIALS)
@pytest.mark.slow
def test_same_gripper_poses_different_shapes(material: str) -> None:
    """Paper Fig. 3: buckling with the ends turned one way or the other, then
    turning them back, ends at the same gripper poses with opposite bows."""
    a = _run(material, [BEND_CONVEX, FINAL])
    b = _run(material, [BEND_CONCAVE, FINAL])
    for side in ("left", "right"):
        np.testing.assert_allclose(a.sim.gripper_pose(side), b.sim.gripper_pose(side), atol=1e-3)
    shape_a, shape_b = a.sim.shape(), b.sim.shape()
    assert rmse(shape_a, shape_b) > 0.03
    assert signed_bow(shape_a) * signed_bow(shape_b) < 0


@pytest.mark.slow
def test_soft_rope_remembers_a_detour() -> None:
    """On the table with friction, a direct move and a detour through other
    poses end at the same gripper poses with different soft-rope shapes."""
    direct = _run("soft", [FINAL])
    detour = _run("soft", [([0.6, 0.2, 0.0], [0.6, -0.2, 0.0]), FINAL])
    for side in ("left", "right"):
        np.testing.assert_allclose(direct.sim.gripper_pose(side), detour.sim.gripper_pose(side), atol=1e-3)
    # > 2 cm under the cubic timing law; 6.8 mm under the rate-limited law (issue 25: what moved; the
    # buckling test above, opposite bows > 3 cm apart, is unchanged)
    assert rmse(direct.sim.shape(), detour.sim.shape()) > 0.005


def test_state_round_trip_continues_identically(tmp_path: Path) -> None:
    rig = _run("soft", [([0.45, 0.15, 0.3], [0.5, -0.15, -0.2])], settle_s=0.2)
    rig.send_desired(np.array([0.4, 0.2, 0.0]), np.array([0.55, -0.2, 0.0]))
    rig.wait(0.3)  # mid-motion: the arms' references and velocities matter
    snap = rig.snapshot()
    save_snapshot(tmp_path / "s.npz", snap)

    def continue_(r: SimRig) -> np.ndarray:
        r.send_desired(np.array([0.42, 0.18, 0.1]), np.array([0.52, -0.22, 0.0]))
        r.wait(2.0)
        return r.sim.centreline()

    before = rig.sim.centreline().copy()
    reference = continue_(rig)
    restored = SimRig(SIM, RIG, "soft")
    restored.restore(load_snapshot(tmp_path / "s.npz"), zero_clock=False)
    # What the sim reports right after stepping is what a restored state reports.
    np.testing.assert_array_equal(restored.sim.centreline(), before)
    assert restored.time_s == rig.time_s - 2.0
    np.testing.assert_array_equal(continue_(restored), reference)  # bitwise: resume and from_source rely on it
    again = SimRig(SIM, RIG, "soft")
    again.restore(snap, zero_clock=True)  # a clock at 0, the same physics and control phase
    assert again.time_s == 0.0
    np.testing.assert_array_equal(continue_(again), reference)
    with pytest.raises(ValueError, match="state has"):
        restored.sim.set_state(snap.sim_state[:-1])


def _project(points_w: np.ndarray) -> np.ndarray:
    """Table points -> (u, v) pixels with the camera's K and optical pose."""
    cam = SIM.camera
    rot, trans = cam.optical_pose()
    p = (np.asarray(points_w) - trans) @ rot  # rows: R^T (p - t)
    uvw = p @ cam.intrinsics().T
    return uvw[:, :2] / uvw[:, 2:3]


@pytest.mark.parametrize(("material", "channel_order"), [("soft", "red"), ("elastic", "yellow")])
@pytest.mark.slow
def test_camera_sees_the_rope_where_the_geometry_says(material: str, channel_order: str) -> None:
    rig = _run(material, [([0.45, 0.2, 0.3], [0.55, -0.2, -0.3])], settle_s=0.5)
    rgb, depth = rig.sim.render_rgbd()
    cam = SIM.camera
    assert rgb.shape == (cam.height, cam.width, 3) and rgb.dtype == np.uint8
    assert depth.shape == (cam.height, cam.width) and depth.dtype == np.float32
    # Most of the image is the table, cam.position[2] below the camera.
    assert np.median(depth) == pytest.approx(cam.position[2], abs=2e-3)
    centre = rig.sim.centreline()
    mid = 0.5 * (centre[1:] + centre[:-1])  # segment midpoints, away from the gripper boxes
    uv = np.round(_project(mid[3:-3])).astype(int)
    assert ((uv >= 0) & (uv < [cam.width, cam.height])).all()
    pix = rgb[uv[:, 1], uv[:, 0]].astype(int)
    r, g, b = pix[:, 0], pix[:, 1], pix[:, 2]
    if channel_order == "red":
        assert (r > g + 80).all() and (r > b + 80).all()
    else:
        assert (r > b + 80).all() and (g > b + 80).all()
    # The rope's top is one diameter above the table.
    rope_depth = depth[uv[:, 1], uv[:, 0]]
    np.testing.assert_allclose(rope_depth, cam.position[2] - SIM.diameter_m, atol=3e-3)
    rig.sim.close()


@pytest.mark.parametrize("friction", [0.6, 0.3])
def test_live_rope_table_contacts_use_the_configured_friction(friction: float) -> None:
    """MuJoCo takes the larger of two geoms' friction: with the rope's geoms left at the
    default 1.0 every contact had mu = 1.0 whatever sim.table_friction said."""
    cfg = SimConfig(table_friction=friction)
    rig = _run("soft", [([0.5, 0.2, 0.3], [0.5, -0.2, -0.3])], settle_s=0.3, sim_cfg=cfg)
    model, data = rig.sim.model, rig.sim.data
    table = model.geom("table").id
    contacts = [data.contact[i] for i in range(data.ncon) if table in (data.contact[i].geom1, data.contact[i].geom2)]
    assert len(contacts) >= cfg.n_segments // 2, "the rope should rest on the table"
    for c in contacts:
        assert c.friction[0] == pytest.approx(friction), c.friction
