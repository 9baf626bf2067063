"""DLO tracking (paper §III-A, "DLO Tracking"; Shetab-Bushehri et al. 2022).

Per frame, RGB-D in, the paper's state out:

1. HSV thresholding of the DLO colour (OpenCV); a hue range whose low end
   exceeds its high end wraps through 0 (red).
2. The segmented pixels' aligned depth deprojected with K and moved to the
   table frame with the camera pose, voxel-downsampled (numpy, the same points as Open3D).
3. A 3x3xM lattice around a reference semi-cylinder, fitted by
   nearest-neighbour correspondences and as-rigid-as-possible local/global
   steps, its end cross-sections pulled to the measured gripper poses.
4. The mean of each cross-section gives M centreline points, and
5. ``n_points`` points evenly spaced by arc length with z dropped give the
   shape (``pipeline.core.shape``).

Tracking is temporal: the lattice starts straight between the grippers and
is carried from frame to frame; lost frames hold the last good shape and
trigger a re-initialisation from the observed cloud. Per episode,
post-processing rejects jumps, fills short gaps, optionally smooths, and
flags each frame's quality (:mod:`pipeline.dataset.episodes` ``TRACK_*``).

Contract. In: ingested episodes (:data:`~pipeline.dataset.episodes.RAW_EPISODE_SCHEMA`:
JPEG colour, raw little-endian uint16 mm depth, measured gripper poses, the
camera calibration in ``meta/info.json``), or live decoded frames in
``evaluate_robot``. Out: tracked episodes
(:data:`~pipeline.dataset.episodes.TRACKED_EPISODE_SCHEMA`) and the ``track`` stage's
metrics (frame quality counts; ``mean_mm``/``p95_mm``/``max_mm`` against the
sim's ground truth where the recording has it). Params: ``tracker``
(:class:`TrackerConfig`) and ``track`` (:class:`TrackConfig`).

Modules, one concept each:

* :mod:`~pipeline.tracking.config` - ``HsvRange``, ``TrackerConfig``,
  ``TrackConfig``, ``CameraModel`` (light: numpy only).
* :mod:`~pipeline.tracking.perception` - steps 1-2: ``decode_frame``,
  ``segment_dlo``, ``point_cloud``, ``observe_dlo``.
* :mod:`~pipeline.tracking.lattice` - step 3's geometry and solve:
  ``make_lattice`` (trilinear binding, banded ARAP system), ``fit_lattice``.
* :mod:`~pipeline.tracking.tracker` - steps 3-5 over time: ``LatticeTracker``
  (carrying, loss, re-initialisation), ``OnlineTracker`` (perception + tracker,
  the one per-frame chain), ``track_frames``.
* :mod:`~pipeline.tracking.postprocess` - ``postprocess`` (jumps, gaps,
  smoothing, quality) and ``tracking_errors`` (mm).
* :mod:`~pipeline.tracking.episodes` - the ``track`` stage library:
  ``track_episode``, worker blocks, ground-truth source, ``tracked_table``,
  ``track_dataset``.

``benchmarks/tracking_speed.py`` reports speed and error against the sim's
ground truth, on frames encoded as ingest stores them
(``tests/tracking_harness.py``).
"""

from pipeline.tracking.config import CameraModel, HsvRange, TrackConfig, TrackerConfig
from pipeline.tracking.episodes import QUALITY_NAMES, camera_from_info, track_dataset, track_episode, tracked_table
from pipeline.tracking.lattice import Lattice, make_lattice
from pipeline.tracking.perception import Frame, FrameError, decode_frame, observe_dlo, point_cloud, segment_dlo
from pipeline.tracking.postprocess import postprocess, tracking_errors
from pipeline.tracking.tracker import (
    FrameResult,
    LatticeTracker,
    OnlineTracker,
    make_online_tracker,
    make_tracker,
    track_frames,
)

__all__ = [
    "QUALITY_NAMES",
    "CameraModel",
    "Frame",
    "FrameError",
    "FrameResult",
    "HsvRange",
    "Lattice",
    "LatticeTracker",
    "OnlineTracker",
    "TrackConfig",
    "TrackerConfig",
    "camera_from_info",
    "decode_frame",
    "make_lattice",
    "make_online_tracker",
    "make_tracker",
    "observe_dlo",
    "point_cloud",
    "postprocess",
    "segment_dlo",
    "track_dataset",
    "track_episode",
    "track_frames",
    "tracked_table",
    "tracking_errors",
]
