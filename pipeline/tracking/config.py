"""Typed configuration of tracking: the ``tracker`` and ``track`` sections of ``params.yaml``.

* :class:`TrackerConfig` (``tracker``): every knob of the per-frame chain
  (segmentation, cloud, lattice, ARAP fit, loss handling) and of the
  episode post-processing. Shared by the offline ``track`` stage and the
  online tracker of ``evaluate_robot``, so both see the same DLO.
* :class:`TrackConfig` (``track``): what the ``track@<material>`` stage does
  with it (camera or ground-truth source, worker processes, the lost-frame
  budget of an episode).
* :class:`CameraModel`: the calibration a frame is deprojected with, from the
  sim's :class:`~pipeline.rig.sim.CameraConfig` or an ingested ``meta/info.json``.

Light on purpose (numpy and :mod:`pipeline.core.config` only). Range checks sit in
each ``validate()`` and name the dotted key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from pipeline.core.config import ConfigError, check, check_interval, check_range
from pipeline.core.shape import N_POINTS

if TYPE_CHECKING:
    from pipeline.rig.sim import CameraConfig


@dataclass(frozen=True)
class HsvRange:
    """OpenCV HSV bounds (H in 0..179, S and V in 0..255), inclusive.

    ``hue[0] > hue[1]`` wraps through 0, e.g. ``(170, 10)`` for red.
    """

    hue: tuple[int, int]
    sat: tuple[int, int] = (100, 255)
    val: tuple[int, int] = (50, 255)

    def validate(self, prefix: str) -> None:
        for i, h in enumerate(self.hue):
            check_range(h, f"{prefix}.hue[{i}]", lo=0, hi=179)
        for name in ("sat", "val"):
            pair = getattr(self, name)
            for i, v in enumerate(pair):
                check_range(v, f"{prefix}.{name}[{i}]", lo=0, hi=255)
            check_interval(pair, f"{prefix}.{name}")


def _default_hsv() -> dict[str, HsvRange]:
    # Rendered soft rope: H 0, S ~225; elastic cord: H ~27, S ~230. The table
    # (H 108, S ~49) and the grippers (S < 30) are far from both.
    return {
        "soft": HsvRange(hue=(170, 10), sat=(120, 255), val=(50, 255)),
        "elastic": HsvRange(hue=(15, 40), sat=(120, 255), val=(80, 255)),
    }


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of the tracking chain; one field per knob."""

    hsv: dict[str, HsvRange] = field(default_factory=_default_hsv)  # DLO colour per material
    length_m: float = 0.55  # DLO length (reference semi-cylinder)
    radius_m: float = 0.005  # DLO radius
    n_sections: int = 30  # M lattice cross-sections
    n_points: int = N_POINTS  # N output points, evenly spaced by arc length
    lattice_half_width_m: float = 0.006  # lattice node offset from the axis
    ref_spacing_m: float = 0.005  # reference points' spacing along the DLO
    ref_arc_samples: int = 5  # reference points around the top half-circle
    voxel_m: float = 0.003  # voxel size of the observed cloud (perception.voxel_down_sample)
    depth_range_m: tuple[float, float] = (0.1, 3.0)  # valid camera depths
    z_range_m: tuple[float, float] = (-0.01, 0.03)  # table-frame heights kept
    iterations: int = 6  # max ARAP local/global iterations per frame
    converge_m: float = 2e-4  # stop when no lattice node moves more than this
    data_weight: float = 0.5  # correspondence pull vs ARAP rigidity (normalised)
    gripper_weight: float = 50.0  # end cross-section pull to the gripper pose (normalised)
    plane_weight: float = 0.05  # pull of node heights to the DLO lying flat on the table (normalised)
    match_max_m: float = 0.006  # correspondences farther than this are rejected
    min_points: int = 40  # fewer observed points: the frame is LOST
    residual_quantile: float = 0.95  # residual = this quantile of observed points' xy distances to the fit
    reinit_residual_m: float = 0.005  # residual above this: also try a re-initialisation, keep the better fit
    residual_max_m: float = 0.008  # residual above this even so: the frame is LOST
    reinit_link_m: float = 0.01  # longest hop of the geodesic re-initialisation path
    jump_max_m: float = 0.02  # a frame farther than this from the running median is rejected
    jump_window: int = 5  # running-median window (frames, odd)
    max_gap_frames: int = 5  # gaps up to this long are linearly interpolated
    smoothing_frames: int = 1  # centred moving average over frames (1 = off)

    def validate(self, prefix: str) -> None:
        check(len(self.hsv) > 0, f"{prefix}.hsv", "needs at least one material")
        for name, rng in self.hsv.items():
            rng.validate(f"{prefix}.hsv.{name}")
        check_range(self.length_m, f"{prefix}.length_m", lo=0.05, hi=5.0)
        check_range(self.radius_m, f"{prefix}.radius_m", lo=5e-4, hi=0.05)
        check_range(self.n_sections, f"{prefix}.n_sections", lo=4, hi=500)
        # The episode schema and the observation layout (pipeline/core/mdp.py) are built on N_POINTS.
        check(
            self.n_points == N_POINTS,
            f"{prefix}.n_points",
            f"must be {N_POINTS}: the tracked-episode schema and the 78-D observation fix {N_POINTS} points, got {self.n_points}",
        )
        check(
            self.n_sections >= self.n_points,
            f"{prefix}.n_sections",
            f"must be >= n_points ({self.n_points}), got {self.n_sections}",
        )
        check_range(self.lattice_half_width_m, f"{prefix}.lattice_half_width_m", lo=self.radius_m, hi=0.1)
        check_range(self.ref_spacing_m, f"{prefix}.ref_spacing_m", lo=5e-4, hi=self.length_m / 4)
        check_range(self.ref_arc_samples, f"{prefix}.ref_arc_samples", lo=1, hi=64)
        check_range(self.voxel_m, f"{prefix}.voxel_m", lo=0.0, hi=0.05)
        check_interval(self.depth_range_m, f"{prefix}.depth_range_m")
        check_interval(self.z_range_m, f"{prefix}.z_range_m")
        check_range(self.iterations, f"{prefix}.iterations", lo=1, hi=1000)
        check_range(self.converge_m, f"{prefix}.converge_m", lo=0.0)
        check_range(self.data_weight, f"{prefix}.data_weight", lo=1e-6)
        check_range(self.gripper_weight, f"{prefix}.gripper_weight", lo=0.0)
        check_range(self.plane_weight, f"{prefix}.plane_weight", lo=0.0)
        check_range(self.match_max_m, f"{prefix}.match_max_m", lo=1e-4)
        check_range(self.min_points, f"{prefix}.min_points", lo=1, hi=1_000_000)
        check_range(self.residual_quantile, f"{prefix}.residual_quantile", lo=0.5, hi=1.0)
        check_range(self.reinit_residual_m, f"{prefix}.reinit_residual_m", lo=1e-4)
        check_range(self.residual_max_m, f"{prefix}.residual_max_m", lo=self.reinit_residual_m)
        check_range(self.reinit_link_m, f"{prefix}.reinit_link_m", lo=1e-3)
        check_range(self.jump_max_m, f"{prefix}.jump_max_m", lo=1e-4)
        check_range(self.jump_window, f"{prefix}.jump_window", lo=3, hi=101)
        check(self.jump_window % 2 == 1, f"{prefix}.jump_window", f"must be odd, got {self.jump_window}")
        check_range(self.max_gap_frames, f"{prefix}.max_gap_frames", lo=0, hi=1000)
        check_range(self.smoothing_frames, f"{prefix}.smoothing_frames", lo=1, hi=101)
        check(self.smoothing_frames % 2 == 1, f"{prefix}.smoothing_frames", f"must be odd, got {self.smoothing_frames}")

    def hsv_for(self, material: str) -> HsvRange:
        if material not in self.hsv:
            raise ConfigError(f"tracker.hsv.{material}: no colour range for material {material!r} (known: {', '.join(self.hsv)})")
        return self.hsv[material]


@dataclass(frozen=True)
class TrackConfig:
    """The ``track`` stage: where shapes come from, how many processes track, what an episode may lose."""

    source: Literal["camera", "ground_truth"] = "camera"  # ground_truth copies the sim's shape (no tracking)
    workers: int = 2  # processes, each tracking a contiguous block of episodes
    max_lost_fraction: float = 0.5  # an episode with more LOST frames than this is skipped

    def validate(self, prefix: str) -> None:
        check_range(self.workers, f"{prefix}.workers", lo=1, hi=64)
        check_range(self.max_lost_fraction, f"{prefix}.max_lost_fraction", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics and the camera pose: p_table = rotation @ p_optical + translation."""

    K: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray

    @staticmethod
    def from_config(camera: CameraConfig) -> CameraModel:
        rot, trans = camera.optical_pose()
        return CameraModel(camera.intrinsics(), rot, trans)
