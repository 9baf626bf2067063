"""MuJoCo model of the paper's rig: a DLO on a table held by two 3-DoF grippers.

Contract
--------
``make_sim(cfg, material)`` builds a :class:`DloSim` with

* a table plane with friction (the source of path dependence, paper Fig. 3);
* a 0.55 m, 1 cm diameter cable (MuJoCo's ``mujoco.elasticity.cable``
  plugin, a discrete Cosserat rod) whose bending/twist stiffness and damping
  come from a :class:`MaterialPreset` (``soft`` rope, ``elastic`` cord);
* two mocap grippers welded to the cable ends, each moved in (x, y, yaw);
* a fixed top-down RGB-D camera standing in for the RealSense D435.

The left gripper holds the cable's first vertex at +y, the right one the last
vertex at -y. At yaw 0 both grippers hold the cable along the y axis.

Rendering is headless: ``MUJOCO_GL`` defaults to ``osmesa`` so a CPU-only
machine renders (set ``MUJOCO_GL=egl`` on a GPU box).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "osmesa")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.core.config import ConfigError, check, check_range  # noqa: E402
from pipeline.core.shape import N_POINTS, resample_polyline  # noqa: E402


@dataclass(frozen=True)
class MaterialPreset:
    """Cable-plugin parameters of one DLO.

    ``bend_pa`` and ``twist_pa`` are the plugin's Young's and shear moduli;
    with the 5 mm radius the bending stiffness is EI = E * pi r^4 / 4.
    """

    bend_pa: float
    twist_pa: float
    damping: float
    rgba: tuple[float, float, float, float]
    density_kg_m3: float = 1100.0

    def validate(self, prefix: str) -> None:
        check_range(self.bend_pa, f"{prefix}.bend_pa", lo=1.0)
        check_range(self.twist_pa, f"{prefix}.twist_pa", lo=1.0)
        check_range(self.damping, f"{prefix}.damping", lo=0.0)
        check_range(self.density_kg_m3, f"{prefix}.density_kg_m3", lo=1.0)
        for i, c in enumerate(self.rgba):
            check_range(c, f"{prefix}.rgba[{i}]", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class CameraConfig:
    """Top-down pinhole camera (RealSense D435 424x240 colour mode)."""

    width: int = 424
    height: int = 240
    fovy_deg: float = 43.6
    position: tuple[float, float, float] = (0.45, 0.0, 0.75)
    depth_noise_m: float = 0.0
    jpeg_quality: int = 90

    def validate(self, prefix: str) -> None:
        check_range(self.width, f"{prefix}.width", lo=16, hi=4096)
        check_range(self.height, f"{prefix}.height", lo=16, hi=4096)
        check_range(self.fovy_deg, f"{prefix}.fovy_deg", lo=1.0, hi=170.0)
        check_range(self.position[2], f"{prefix}.position[2]", lo=0.1)
        check_range(self.depth_noise_m, f"{prefix}.depth_noise_m", lo=0.0, hi=0.05)
        check_range(self.jpeg_quality, f"{prefix}.jpeg_quality", lo=10, hi=100)

    def intrinsics(self) -> np.ndarray:
        """3x3 K with ROS's pixel-centre convention."""
        fy = 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2)
        return np.array([[fy, 0.0, (self.width - 1) / 2], [0.0, fy, (self.height - 1) / 2], [0.0, 0.0, 1.0]])

    def optical_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World-from-optical-frame rotation and translation (ROS optical frame:
        z forward, x right, y down). Image right is world -y, image down is world -x."""
        # columns: x_opt = -y_w, y_opt = -x_w, z_opt = -z_w
        rot = np.stack([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], axis=1)
        return rot, np.array(self.position, dtype=np.float64)


def _default_materials() -> dict[str, MaterialPreset]:
    return {
        "soft": MaterialPreset(bend_pa=1.0e6, twist_pa=4.0e5, damping=0.005, rgba=(0.8, 0.08, 0.08, 1.0)),
        "elastic": MaterialPreset(bend_pa=1.0e7, twist_pa=4.0e6, damping=0.02, rgba=(0.95, 0.85, 0.1, 1.0)),
    }


@dataclass(frozen=True)
class SimConfig:
    length_m: float = 0.55
    diameter_m: float = 0.01
    n_segments: int = 18
    timestep_s: float = 0.005
    table_friction: float = 0.6
    weld_solref_s: float = 0.01
    grip_mass_kg: float = 0.2
    materials: dict[str, MaterialPreset] = field(default_factory=_default_materials)
    camera: CameraConfig = field(default_factory=CameraConfig)

    def validate(self, prefix: str) -> None:
        check_range(self.length_m, f"{prefix}.length_m", lo=0.05, hi=5.0)
        check_range(self.diameter_m, f"{prefix}.diameter_m", lo=1e-3, hi=0.1)
        check_range(self.n_segments, f"{prefix}.n_segments", lo=4, hi=200)
        check_range(self.timestep_s, f"{prefix}.timestep_s", lo=1e-4, hi=0.02)
        check_range(self.table_friction, f"{prefix}.table_friction", lo=0.0, hi=5.0)
        check_range(self.weld_solref_s, f"{prefix}.weld_solref_s", lo=2 * self.timestep_s)
        check_range(self.grip_mass_kg, f"{prefix}.grip_mass_kg", lo=0.0, hi=10.0)
        check(len(self.materials) > 0, f"{prefix}.materials", "needs at least one material")

    def material(self, name: str) -> MaterialPreset:
        if name not in self.materials:
            known = ", ".join(self.materials) or "none"
            raise ConfigError(f"sim.materials.{name}: no preset for material {name!r} in params (known: {known})")
        return self.materials[name]


def make_model_xml(cfg: SimConfig, material: str) -> str:
    """MJCF of the rig. The DLO starts straight along the x = 0.5 m line."""
    mat = cfg.material(material)
    half = cfg.length_m / 2
    r = cfg.diameter_m / 2
    cam = cfg.camera
    rgba = " ".join(f"{c:g}" for c in mat.rgba)
    # Rope geoms collide with the table only (contype/conaffinity bits), which
    # keeps the contact count at n_segments and the sim fast. MuJoCo combines two
    # geoms' friction by taking the larger value, so the rope's geoms carry the
    # table's friction too: left at MuJoCo's default (1.0) they would override
    # sim.table_friction in every rope-table contact.
    friction = f"{cfg.table_friction} 0.005 0.0001"
    return f"""
<mujoco model="dlo_rig_{material}">
  <extension><plugin plugin="mujoco.elasticity.cable"/></extension>
  <option timestep="{cfg.timestep_s}" integrator="implicitfast"/>
  <visual>
    <global offwidth="{cam.width}" offheight="{cam.height}"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
  </visual>
  <asset>
    <material name="table" rgba="0.55 0.6 0.68 1" reflectance="0"/>
    <material name="gripper" rgba="0.2 0.2 0.22 1"/>
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="1.5 1.5 0.01" material="table"
          friction="{friction}" contype="1" conaffinity="2"/>
    <camera name="top" pos="{cam.position[0]} {cam.position[1]} {cam.position[2]}"
            xyaxes="0 -1 0 1 0 0" fovy="{cam.fovy_deg}"/>
    <composite prefix="dlo" type="cable" curve="s" count="{cfg.n_segments + 1} 1 1" size="{cfg.length_m}"
               offset="0.5 {half} {r}" quat="0.7071068 0 0 -0.7071068" initial="free">
      <plugin plugin="mujoco.elasticity.cable">
        <config key="twist" value="{mat.twist_pa:g}"/>
        <config key="bend" value="{mat.bend_pa:g}"/>
        <config key="vmax" value="0"/>
      </plugin>
      <joint kind="main" damping="{mat.damping:g}"/>
      <geom type="capsule" size="{r}" rgba="{rgba}" condim="3" density="{mat.density_kg_m3:g}"
            friction="{friction}" contype="2" conaffinity="1"/>
    </composite>
    <body name="gripper_left" mocap="true" pos="0.5 {half} {r}">
      <geom type="box" size="0.012 0.01 0.012" pos="0 0.006 0.016" material="gripper" contype="0" conaffinity="0"/>
    </body>
    <body name="gripper_right" mocap="true" pos="0.5 {-half} {r}">
      <geom type="box" size="0.012 0.01 0.012" pos="0 -0.006 0.016" material="gripper" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <equality>
    <weld name="hold_left" body1="gripper_left" body2="dloB_first" solref="{cfg.weld_solref_s} 1"/>
    <weld name="hold_right" body1="gripper_right" body2="dloB_last" anchor="{cfg.length_m / cfg.n_segments} 0 0"
          solref="{cfg.weld_solref_s} 1"/>
  </equality>
</mujoco>
"""


# Radius of the invisible sphere that carries the fingertip mass (see make_model).
GRIP_INERTIA_RADIUS_M = 0.06


def make_model(cfg: SimConfig, material: str) -> mujoco.MjModel:
    """Compile the rig, adding the grippers' fingertip mass to the two end bodies.

    The weld that holds each end is a soft constraint whose stiffness scales
    with the welded body's mass; a bare 2.6 g end segment lags its gripper by
    several mm when the rope drags on the table. The held fingertip mass
    (``grip_mass_kg``, collision-free and invisible) makes the hold stiff.
    The same holds for the weld's rotation, whose stiffness scales with the
    end body's rotational inertia: a point-like fingertip let the elastic cord
    turn its ends up to 0.6 rad away from the gripper yaw, so the fingertip
    gets a gripper-sized inertia (a 6 cm sphere: radius of gyration ~4 cm).
    """
    spec = mujoco.MjSpec.from_string(make_model_xml(cfg, material))
    for name in ("dloB_first", "dloB_last"):
        g = spec.body(name).add_geom()
        g.type = mujoco.mjtGeom.mjGEOM_SPHERE
        g.size = [GRIP_INERTIA_RADIUS_M, 0, 0]
        g.mass = cfg.grip_mass_kg
        g.contype = 0
        g.conaffinity = 0
        g.group = 4
        g.rgba = [0, 0, 0, 0]
        if name == "dloB_last":
            g.pos = [cfg.length_m / cfg.n_segments, 0, 0]
    return spec.compile()


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quat_yaw(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class SimUnstableError(RuntimeError):
    """The physics produced NaN/inf or exploded."""


class DloSim:
    """One MuJoCo rig instance. Not thread-safe; one per process."""

    def __init__(self, cfg: SimConfig, material: str) -> None:
        self.cfg = cfg
        self.material = material
        self.model = make_model(cfg, material)
        self.data = mujoco.MjData(self.model)
        self._rope_body_ids = np.array(
            [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "dloB_first")]
            + [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"dloB_{i}") for i in range(1, cfg.n_segments - 1)]
            + [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "dloB_last")]
        )
        self._seg_len = cfg.length_m / cfg.n_segments
        self._mocap = {
            "left": self.model.body("gripper_left").mocapid[0],
            "right": self.model.body("gripper_right").mocapid[0],
        }
        self._renderer: RgbdRenderer | None = None
        self.reset_straight()

    # -- state -------------------------------------------------------------
    def reset_straight(self, x_m: float = 0.5) -> None:
        """The test protocol's start: the DLO stretched along the x = x_m line."""
        mujoco.mj_resetData(self.model, self.data)
        half = self.cfg.length_m / 2
        r = self.cfg.diameter_m / 2
        if x_m != 0.5:
            # Free joint of the first body: shift the whole straight cable.
            self.data.qpos[0] += x_m - 0.5
        self.data.mocap_pos[self._mocap["left"]] = [x_m, half, r]
        self.data.mocap_pos[self._mocap["right"]] = [x_m, -half, r]
        self.data.mocap_quat[:] = [1.0, 0.0, 0.0, 0.0]
        mujoco.mj_forward(self.model, self.data)

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    # The solver's warm start is part of the state: without it the first step
    # after set_state differs in the last bits and a resumed collection is not
    # identical to an uninterrupted one.
    _STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_WARMSTART

    def get_state(self) -> np.ndarray:
        spec = self._STATE_SPEC
        size = mujoco.mj_stateSize(self.model, spec)
        state = np.empty(size)
        mujoco.mj_getState(self.model, self.data, state, spec)
        return np.concatenate([state, self.data.mocap_pos.ravel(), self.data.mocap_quat.ravel()])

    def set_state(self, state: np.ndarray) -> None:
        spec = self._STATE_SPEC
        size = mujoco.mj_stateSize(self.model, spec)
        nm = self.model.nmocap
        if len(state) != size + 7 * nm:
            raise ValueError(f"state has {len(state)} values, this model's state has {size + 7 * nm}")
        mujoco.mj_setState(self.model, self.data, np.asarray(state[:size]), spec)
        self.data.mocap_pos[:] = np.asarray(state[size : size + 3 * nm]).reshape(nm, 3)
        self.data.mocap_quat[:] = np.asarray(state[size + 3 * nm : size + 7 * nm]).reshape(nm, 4)
        mujoco.mj_forward(self.model, self.data)

    def perturb_velocity(self, rng: np.random.Generator, sigma: float) -> None:
        """N(0, sigma) on every DOF velocity (the DLO is the model's only jointed body), then forward."""
        self.data.qvel[:] += rng.normal(0.0, sigma, self.model.nv)
        mujoco.mj_forward(self.model, self.data)

    # -- grippers ----------------------------------------------------------
    def set_gripper_pose(self, side: str, pose: np.ndarray) -> None:
        """Command a gripper's (x, y, yaw). The mocap body moves kinematically."""
        i = self._mocap[side]
        self.data.mocap_pos[i, 0] = pose[0]
        self.data.mocap_pos[i, 1] = pose[1]
        self.data.mocap_quat[i] = yaw_quat(float(pose[2]))

    def gripper_pose(self, side: str) -> np.ndarray:
        i = self._mocap[side]
        pos = self.data.mocap_pos[i]
        return np.array([pos[0], pos[1], quat_yaw(self.data.mocap_quat[i])])

    def step(self, n: int = 1) -> None:
        bad = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        mujoco.mj_step(self.model, self.data, nstep=n)
        # MuJoCo resets the state on a bad acceleration and only warns: catch both.
        unstable = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number != bad
        if unstable or not np.isfinite(self.data.qpos).all() or not np.isfinite(self.data.qvel).all():
            raise SimUnstableError(f"simulation became unstable (NaN/inf) at t={self.data.time:.3f} s")
        # mj_step leaves the body frames at the configuration *before* its last
        # integration; recompute them so centreline() and the camera see the state
        # at data.time, exactly as after set_state (a resumed collection must match).
        mujoco.mj_kinematics(self.model, self.data)

    # -- the DLO -----------------------------------------------------------
    def centreline(self) -> np.ndarray:
        """(n_segments + 1, 3) vertices of the cable centreline, world frame."""
        pos = self.data.xpos[self._rope_body_ids]
        last_axis = self.data.xmat[self._rope_body_ids[-1]].reshape(3, 3)[:, 0]
        tip = pos[-1] + self._seg_len * last_axis
        return np.vstack([pos, tip])

    def shape(self, n: int = N_POINTS) -> np.ndarray:
        """The paper's state: (n, 2) points evenly spaced by arc length in xy."""
        return resample_polyline(self.centreline()[:, :2], n)

    # -- camera ------------------------------------------------------------
    def render_rgbd(self) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and depth (H, W) float32 metres along the optical axis."""
        if self._renderer is None:
            self._renderer = RgbdRenderer(self.model, self.cfg.camera.width, self.cfg.camera.height)
        return self._renderer.render(self.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None


class RgbdRenderer:
    """One offscreen pass that reads colour and depth together.

    ``mujoco.Renderer`` renders the scene twice for RGB and depth; reading both
    buffers from one pass saves about a quarter of the frame time under OSMesa.
    Depth is linearised as ``mujoco.Renderer`` does.
    """

    def __init__(self, model: mujoco.MjModel, width: int, height: int, camera: str = "top") -> None:
        from mujoco import gl_context

        self.model, self.width, self.height = model, width, height
        self._gl = gl_context.GLContext(width, height)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        extent = model.stat.extent
        self._near = extent * model.vis.map.znear
        self._far = extent * model.vis.map.zfar

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self._opt, self._pert, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        zbuf = np.empty((self.height, self.width), np.float32)
        mujoco.mjr_readPixels(rgb, zbuf, self._rect, self._con)
        depth = self._near / (1.0 - zbuf * (1.0 - self._near / self._far))
        # OpenGL's origin is the bottom-left pixel.
        return np.flipud(rgb).copy(), np.flipud(depth).astype(np.float32)

    def close(self) -> None:
        self._con.free()
        self._gl.free()


def make_sim(cfg: SimConfig, material: str) -> DloSim:
    return DloSim(cfg, material)
