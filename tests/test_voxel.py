"""The tracker's voxel down-sampling (pipeline.tracking.perception.voxel_down_sample) against Open3D 0.20.

tests/data/voxel_open3d.npz holds two real tracker clouds (a soft and an elastic frame of
tests/test_tracking.py's sim sequence, segmented and deprojected, before down-sampling) and what
``open3d.geometry.PointCloud.voxel_down_sample(0.003)`` returned for them, recorded while Open3D
was still a dependency. Open3D returns its voxels in hash-map order; the numpy version in
lexicographic cube order, so the comparison sorts both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.tracking import TrackerConfig
from pipeline.tracking.perception import voxel_down_sample

REFERENCE = Path(__file__).parent / "data" / "voxel_open3d.npz"


def _sorted(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


@pytest.mark.parametrize("frame", ["soft_20", "elastic_40"])
def test_matches_open3d_bit_for_bit_on_tracker_clouds(frame: str) -> None:
    ref = np.load(REFERENCE)
    got = voxel_down_sample(ref[f"{frame}_in"], TrackerConfig().voxel_m)
    assert got.shape == ref[f"{frame}_open3d"].shape
    assert np.array_equal(_sorted(got), _sorted(ref[f"{frame}_open3d"]))


def test_cubes_start_half_a_voxel_below_the_minimum_bound() -> None:
    # Cubes of 1.0 from (min - 0.5): x in [-0.5, 0.5) and [0.5, 1.5); 0.49 and 0.51 fall apart.
    pts = np.array([[0.0, 0.0, 0.0], [0.49, 0.0, 0.0], [0.51, 0.0, 0.0], [1.4, 0.0, 0.0], [0.2, 3.0, 0.0]])
    got = voxel_down_sample(pts, 1.0)
    expected = np.array([[0.245, 0.0, 0.0], [0.2, 3.0, 0.0], [0.955, 0.0, 0.0]])
    assert np.allclose(got, expected, rtol=0, atol=1e-15)
    # The order is the cubes' lexicographic (x, y, z) order, whatever the input order.
    assert np.array_equal(voxel_down_sample(pts[::-1], 1.0), got)
