"""Tracking speed (frames/s on one core) and accuracy against the sim's ground truth.

Per material, drives a :class:`~pipeline.rig.robot.SimRig` through data-collection
style motions (``pipeline.collect.collection``'s target sampler: single-gripper, both,
curvature inversions) plus a strongly bent sequence, records encoded frames
at 10 Hz as ingest stores them (colour JPEG, raw uint16 mm depth, measured
gripper poses; ``tests/tracking_harness.py``), then times the chain the
``track`` stage runs - decoding, HSV segmentation, point cloud, lattice
tracking, post-processing (:func:`pipeline.tracking.track_episode`) - pinned
to one CPU core with one thread. Prints frames/s - by wall clock, and by this process's CPU time,
which other load on a shared core does not inflate - and the per-point error (mean / p95 / max, mm)
of the 18-point shape versus ``sim.shape()``.

Usage::

    .venv/bin/python benchmarks/tracking_speed.py [--frames 300] [--materials soft elastic]
"""

from __future__ import annotations

import os

# One thread everywhere before numpy/OpenCV/Open3D load their pools.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.collect.collection import CollectConfig, sample_mode, sample_targets  # noqa: E402
from pipeline.dataset.episodes import TRACK_FILLED, TRACK_LOST, TRACK_OK, TRACK_REINIT  # noqa: E402
from pipeline.rig.robot import RigConfig, SimRig  # noqa: E402
from pipeline.rig.sim import SimConfig  # noqa: E402
from pipeline.tracking import CameraModel, OnlineTracker, TrackerConfig, track_episode, tracking_errors  # noqa: E402

# The recording harness lives with the tests (it is not part of the pipeline).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.tracking_harness import SimSequence, record_sim_sequence  # noqa: E402


def bent_waypoints() -> list[tuple[np.ndarray, np.ndarray]]:
    """Strong bows both ways and an S shape (grippers 0.3 m apart, yawed)."""
    return [
        (np.array([0.5, 0.15, 0.6]), np.array([0.5, -0.15, -0.6])),
        (np.array([0.45, 0.16, -0.7]), np.array([0.45, -0.16, 0.7])),
        (np.array([0.42, 0.15, 0.7]), np.array([0.52, -0.15, 0.7])),
    ]


def make_sequence(material: str, n_frames: int, seed: int, frame_period_s: float = 0.1, settle_s: float = 0.5) -> SimSequence:
    sim_cfg, rig_cfg, collect_cfg = SimConfig(), RigConfig(), CollectConfig()
    rig = SimRig(sim_cfg, rig_cfg, material)
    rig.reset_start()
    rng = np.random.default_rng(seed)
    waypoints = bent_waypoints()
    left, right = rig.measured_poses()
    planned_s = 0.0
    for tl, tr in waypoints:
        planned_s += max(rig_cfg.control.travel_time_s(left, tl), rig_cfg.control.travel_time_s(right, tr)) + settle_s
        left, right = tl, tr
    # Then collection-style episodes until the frame budget is planned.
    while planned_s < n_frames * frame_period_s:
        mode = sample_mode(rng, collect_cfg)
        for tl, tr in sample_targets(rng, mode, left, right, 0.0, collect_cfg, sim_cfg, rig_cfg):
            waypoints.append((tl, tr))
            planned_s += max(rig_cfg.control.travel_time_s(left, tl), rig_cfg.control.travel_time_s(right, tr)) + settle_s
            left, right = tl, tr
    seq = record_sim_sequence(rig, waypoints, frame_period_s=frame_period_s, settle_s=settle_s)
    rig.sim.close()
    return seq.head(min(n_frames, len(seq)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=400, help="frames per material")
    parser.add_argument("--materials", nargs="+", default=["soft", "elastic"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--core", type=int, default=None, help="CPU core to pin to (default: the first allowed)")
    args = parser.parse_args()

    cv2.setNumThreads(1)
    sim_cfg, cfg = SimConfig(), TrackerConfig()
    camera = CameraModel.from_config(sim_cfg.camera)
    for material in args.materials:
        t0 = time.perf_counter()
        seq = make_sequence(material, args.frames, args.seed)
        gen_s = time.perf_counter() - t0
        # Timed part on one core only.
        allowed = os.sched_getaffinity(0)
        core = args.core if args.core is not None else min(allowed)
        os.sched_setaffinity(0, {core})
        try:
            t0, c0 = time.perf_counter(), time.process_time()
            tracker = OnlineTracker(cfg, material, camera)
            shapes, quality = track_episode(tracker, seq.frames(), seq.left_poses, seq.right_poses)
            track_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
        finally:
            os.sched_setaffinity(0, allowed)
        err = tracking_errors(shapes, seq.gt_shapes)
        counts = {
            name: int(np.sum(quality == code))
            for name, code in (("ok", TRACK_OK), ("filled", TRACK_FILLED), ("reinit", TRACK_REINIT), ("lost", TRACK_LOST))
        }
        print(
            f"{material:8s} frames={len(seq)} (generated in {gen_s:.1f} s)  "
            f"tracking (incl. decode) on 1 core: {len(seq) / track_s:.1f} frames/s wall, "
            f"{len(seq) / cpu_s:.1f} frames/s of CPU time  "
            f"error mm: mean={err['mean_mm']:.2f} p95={err['p95_mm']:.2f} max={err['max_mm']:.2f}  "
            f"quality: {counts}"
        )


if __name__ == "__main__":
    main()
