"""Speed of the simulated rig on this machine (prints figures; not a test).

``python benchmarks/sim_speed.py [--params params.yaml] [--sim-seconds 30] [--episodes 3]``

1. Physics real-time factor per core: sim seconds per CPU second of this
   process (MuJoCo steps single-threaded), with the 50 Hz controller driving
   a fixed tour of feasible gripper poses, no rendering and no logging, for
   each material.
2. Rendering: milliseconds per RGB-D frame of the top-down camera (OSMesa
   unless ``MUJOCO_GL`` says otherwise).
3. Collection throughput: a small real :func:`pipeline.collect.collection.collect` with
   the params file's settings (rendering, JPEG, zstd MCAP included) into a
   temporary folder, in episodes per minute of wall time and sim real-time
   factor, for each material.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.collect.collection import CollectConfig, collect
from pipeline.core.config import Params, load_section
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig

# Feasible (left, right) gripper poses visited in a loop by the physics benchmark.
TOUR = [
    ([0.5, 0.14, 0.6], [0.5, -0.14, -0.6]),
    ([0.4, 0.2, -0.5], [0.55, -0.2, 0.3]),
    ([0.45, 0.26, 0.0], [0.45, -0.26, 0.0]),
    ([0.55, 0.16, 0.3], [0.5, -0.18, 0.2]),
]


def physics_rtf(sim_cfg: SimConfig, rig_cfg: RigConfig, material: str, sim_seconds: float) -> tuple[float, float]:
    """(sim s per CPU s, sim s per wall s) while the controller drives the tour."""
    rig = SimRig(sim_cfg, rig_cfg, material)
    n_steps = int(round(sim_seconds / sim_cfg.timestep_s))
    chunk = rig.steps_per_tick
    cpu0, wall0 = time.process_time(), time.perf_counter()
    i = 0
    while rig.step_count < n_steps:
        if rig.motion_done() or rig.step_count == 0:
            left, right = TOUR[i % len(TOUR)]
            rig.send_desired(np.array(left), np.array(right))
            i += 1
        rig.advance(chunk)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    return rig.time_s / cpu, rig.time_s / wall


def render_ms(sim_cfg: SimConfig, rig_cfg: RigConfig, material: str, frames: int = 30) -> float:
    rig = SimRig(sim_cfg, rig_cfg, material)
    rig.sim.render_rgbd()  # context creation is not per frame
    t0 = time.perf_counter()
    for _ in range(frames):
        rig.advance(rig.steps_per_tick)
        rig.sim.render_rgbd()
    per_frame = (time.perf_counter() - t0) / frames
    rig.sim.close()
    return 1000 * per_frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--sim-seconds", type=float, default=30.0, help="sim time per material for the physics RTF")
    parser.add_argument("--episodes", type=int, default=3, help="episodes per material for the collection throughput")
    args = parser.parse_args()

    sim_cfg = load_section(SimConfig, "sim", args.params)
    rig_cfg = load_section(RigConfig, "rig", args.params)
    log_cfg = load_section(LogConfig, "logs", args.params)
    materials = Params.read(args.params).materials()
    collect_cfg = dataclasses.replace(
        load_section(CollectConfig, "collect", args.params), n_episodes=args.episodes, progress=False
    )
    print(
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}  cpus={os.cpu_count()}  n_segments={sim_cfg.n_segments}  timestep={sim_cfg.timestep_s} s"
    )

    print(f"\nphysics + controller, no rendering ({args.sim_seconds:g} sim s per material)")
    for material in materials:
        per_cpu, per_wall = physics_rtf(sim_cfg, rig_cfg, material, args.sim_seconds)
        print(f"  {material:8s} real-time factor {per_cpu:6.1f} x per core (CPU time)   {per_wall:6.1f} x wall")

    print(f"\nrendering {sim_cfg.camera.width}x{sim_cfg.camera.height} RGB-D")
    for material in materials:
        print(f"  {material:8s} {render_ms(sim_cfg, rig_cfg, material):6.1f} ms/frame")

    print(f"\ncollection with rendering + MCAP logging ({args.episodes} episodes per material)")
    for material in materials:
        with tempfile.TemporaryDirectory() as tmp:
            cpu0 = time.process_time()
            summary = collect(sim_cfg, rig_cfg, log_cfg, collect_cfg, material, Path(tmp))
            cpu = time.process_time() - cpu0
            sim_s = sum(e["duration_s"] for e in summary["episodes"])
            mb = sum(p.stat().st_size for p in Path(tmp).glob("*.mcap")) / 1e6
        wall = summary["wall_s"]
        print(
            f"  {material:8s} {60 * args.episodes / wall:6.1f} episodes/min wall ({60 * args.episodes / cpu:5.1f} per CPU min)"
            f"   mean episode {sim_s / args.episodes:5.1f} sim s   real-time factor {sim_s / wall:5.1f} x"
            f"   {mb / args.episodes:5.2f} MB/episode"
        )


if __name__ == "__main__":
    main()
