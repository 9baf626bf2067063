"""Steps 1 and 2 of DLO tracking (paper §III-A): an RGB-D frame -> the DLO's table-frame points.

* :func:`decode_frame` - one ingested frame as the episodes store it
  (:data:`~pipeline.dataset.episodes.RAW_EPISODE_SCHEMA`: ``color_jpeg`` a JPEG,
  ``depth_mm`` raw little-endian uint16 millimetres aligned to colour) ->
  (rgb uint8 HxWx3, depth float32 metres). Errors name the frame.
* :func:`segment_dlo` - HSV thresholding of the DLO colour (OpenCV); a hue
  range whose low end exceeds its high end wraps through 0 (red).
* :func:`point_cloud` - the segmented pixels' aligned depth deprojected with
  K and moved to the table frame with the camera pose, voxel-downsampled
  (:func:`voxel_down_sample`, Open3D's ``VoxelDownSample`` in numpy).
* :func:`observe_dlo` - the two chained, what every tracker runs per frame.

Functions take arrays and a config and return new arrays.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.core.errors import DataError
from pipeline.tracking.config import CameraModel, HsvRange, TrackerConfig

Frame = tuple[np.ndarray, np.ndarray]  # (rgb uint8 HxWx3, depth float32 metres)


class FrameError(DataError):
    """A camera frame in an episode cannot be decoded."""


def decode_frame(color_jpeg: bytes, depth_mm: bytes, width: int, height: int, where: str) -> Frame:
    """(rgb uint8, depth metres) of one ingested frame; errors name the frame (``where``)."""
    rgb = cv2.imdecode(np.frombuffer(color_jpeg, np.uint8), cv2.IMREAD_COLOR)
    if rgb is None:
        raise FrameError(f"{where}: colour image is not a decodable JPEG ({len(color_jpeg)} bytes)")
    if rgb.shape[:2] != (height, width):
        raise FrameError(f"{where}: colour image is {rgb.shape[1]}x{rgb.shape[0]}, camera_info says {width}x{height}")
    if len(depth_mm) != 2 * width * height:
        raise FrameError(f"{where}: depth image has {len(depth_mm)} bytes, expected {2 * width * height} for {width}x{height}")
    depth = np.frombuffer(depth_mm, "<u2").reshape(height, width).astype(np.float32) / 1000.0
    return rgb[:, :, ::-1], depth


def segment_dlo(rgb: np.ndarray, hsv_range: HsvRange) -> np.ndarray:
    """Boolean (H, W) mask of the pixels within the DLO's HSV range."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    (h0, h1), (s0, s1), (v0, v1) = hsv_range.hue, hsv_range.sat, hsv_range.val
    if h0 <= h1:
        mask = cv2.inRange(hsv, (h0, s0, v0), (h1, s1, v1))
    else:  # red: the hue range wraps through 0
        mask = cv2.bitwise_or(cv2.inRange(hsv, (h0, s0, v0), (179, s1, v1)), cv2.inRange(hsv, (0, s0, v0), (h1, s1, v1)))
    return mask.astype(bool)


def point_cloud(mask: np.ndarray, depth_m: np.ndarray, camera: CameraModel, cfg: TrackerConfig) -> np.ndarray:
    """(P, 3) table-frame points of the masked pixels, voxel-downsampled.

    Depth is the distance along the optical axis (RealSense/ROS convention),
    so a pixel (u, v) deprojects to z * K^-1 [u, v, 1].
    """
    if mask.shape != depth_m.shape:
        raise ValueError(f"point_cloud: mask shape {mask.shape} does not match depth shape {depth_m.shape}")
    K = camera.K
    idx = np.flatnonzero(mask)
    z = depth_m.ravel()[idx].astype(np.float64)
    keep = (z > cfg.depth_range_m[0]) & (z < cfg.depth_range_m[1])
    idx, z = idx[keep], z[keep]
    v, u = np.divmod(idx, mask.shape[1])
    opt = np.empty((len(z), 3))
    opt[:, 0] = (u - K[0, 2]) / K[0, 0] * z
    opt[:, 1] = (v - K[1, 2]) / K[1, 1] * z
    opt[:, 2] = z
    pts = opt @ np.asarray(camera.rotation).T + np.asarray(camera.translation)
    pts = pts[(pts[:, 2] > cfg.z_range_m[0]) & (pts[:, 2] < cfg.z_range_m[1])]
    if cfg.voxel_m > 0 and len(pts) > 0:
        pts = voxel_down_sample(pts, cfg.voxel_m)
    return pts


def voxel_down_sample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(V, 3) means of ``points`` (P, 3) per occupied cube of side ``voxel_m``.

    Open3D 0.20's ``PointCloud.voxel_down_sample`` in numpy, to the bit: cubes are
    counted from the cloud's minimum bound less half a voxel, ``floor((p - (min - voxel/2)) / voxel)``,
    and each mean is its points' sum in input order divided by their count. Open3D returns the
    cubes in its hash map's order; here they come in lexicographic (x, y, z) cube order, the same
    on every run (docs/rig.md, "Point cloud").
    """
    lo = points.min(axis=0) - voxel_m * 0.5
    cube = np.floor((points - lo) / voxel_m).astype(np.int64)
    span = cube.max(axis=0) + 1
    key = (cube[:, 0] * span[1] + cube[:, 1]) * span[2] + cube[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3))
    for d in range(3):
        out[:, d] = np.bincount(inverse, weights=points[:, d], minlength=len(counts))
    return out / counts[:, None]


def observe_dlo(rgb: np.ndarray, depth_m: np.ndarray, hsv_range: HsvRange, camera: CameraModel, cfg: TrackerConfig) -> np.ndarray:
    """(P, 3) table-frame points of the DLO in one frame: :func:`segment_dlo`, then :func:`point_cloud`."""
    return point_cloud(segment_dlo(rgb, hsv_range), depth_m, camera, cfg)
