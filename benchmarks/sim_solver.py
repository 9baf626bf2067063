"""Where a physics step of the simulated rig goes, and whether a cheaper solver setting keeps the shapes
(prints figures; not a test).

``python benchmarks/sim_solver.py [--params params.yaml] [--steps 3000]``

1. Profile: MuJoCo's own timers (``mjcb_time``) over one stretch of the tour of
   ``benchmarks/sim_speed.py``: the share of the constraint solver in ``mj_step``.
2. Solver options: the same tour (controller included, no rendering) with one
   ``mjOption`` changed at a time, for each material. It prints the mean solver
   iterations, CPU microseconds per physics step and how far the 18-point shape
   ends from the default setting's, sampled every 100 steps (RMSE in mm: max and
   mean over the samples). A setting that is cheaper but moves the shapes
   changes the data, not just the speed: friction makes the rope's state path
   dependent, so a small per-step difference can grow into another shape.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from sim_speed import TOUR  # noqa: E402

from pipeline.core.config import Params, load_section  # noqa: E402
from pipeline.rig.robot import RigConfig, SimRig  # noqa: E402
from pipeline.rig.sim import SimConfig  # noqa: E402

# One mjOption change at a time: (label, field, value).
VARIANTS: list[tuple[str, str, object]] = [
    ("tolerance 1e-6", "tolerance", 1e-6),
    ("tolerance 1e-4", "tolerance", 1e-4),
    ("tolerance 1e-3", "tolerance", 1e-3),
    ("iterations 5", "iterations", 5),
    ("iterations 4", "iterations", 4),
    ("iterations 3", "iterations", 3),
    ("ls_iterations 5", "ls_iterations", 5),
    ("solver CG", "solver", mujoco.mjtSolver.mjSOL_CG),
    ("solver PGS", "solver", mujoco.mjtSolver.mjSOL_PGS),
    ("jacobian sparse", "jacobian", mujoco.mjtJacobian.mjJAC_SPARSE),
]


def tour(rig: SimRig, n_steps: int, on_step: Callable[[], None] | None = None) -> tuple[list[np.ndarray], float, float]:
    """Drive the tour for ``n_steps`` physics steps: (shapes every 100 steps, mean iterations, CPU us per step)."""
    model, data = rig.sim.model, rig.sim.data
    shapes: list[np.ndarray] = []
    iterations = 0
    cpu = 0.0
    leg = 0
    while rig.step_count < n_steps:
        if rig.step_count == 0 or rig.motion_done():
            left, right = TOUR[leg % len(TOUR)]
            rig.send_desired(np.array(left), np.array(right))
            leg += 1
        if rig.step_count % rig.steps_per_tick == 0:
            rig._control_tick()  # noqa: SLF001 - the controller tick of SimRig.advance, one physics step at a time
        t0 = time.process_time()
        mujoco.mj_step(model, data)
        cpu += time.process_time() - t0
        rig.step_count += 1
        iterations += int(data.solver_niter[0])
        if on_step is not None:
            on_step()
        if rig.step_count % 100 == 0:
            mujoco.mj_kinematics(model, data)
            shapes.append(rig.sim.shape())
    return shapes, iterations / n_steps, 1e6 * cpu / n_steps


def profile(sim_cfg: SimConfig, rig_cfg: RigConfig, material: str, n_steps: int) -> dict[str, float]:
    """Mean microseconds per call of MuJoCo's step-level timers over the tour."""
    rig = SimRig(sim_cfg, rig_cfg, material)
    mujoco.set_mjcb_time(lambda: time.perf_counter() * 1e6)
    try:
        tour(rig, n_steps)
    finally:
        mujoco.set_mjcb_time(None)
    timers = rig.sim.data.timer
    out = {}
    for timer in (mujoco.mjtTimer.mjTIMER_STEP, mujoco.mjtTimer.mjTIMER_POSITION, mujoco.mjtTimer.mjTIMER_CONSTRAINT):
        stat = timers[int(timer)]
        out[timer.name.removeprefix("mjTIMER_").lower()] = stat.duration / max(stat.number, 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", type=Path, default=REPO / "params.yaml")
    parser.add_argument("--steps", type=int, default=3000, help="physics steps of the tour per setting (3000 = 15 s at 5 ms)")
    args = parser.parse_args()
    sim_cfg = load_section(SimConfig, "sim", args.params)
    rig_cfg = load_section(RigConfig, "rig", args.params)
    materials = Params.read(args.params).materials()
    print(f"n_segments={sim_cfg.n_segments}  timestep={sim_cfg.timestep_s} s  {args.steps} steps per setting")

    print("\nprofile (MuJoCo timers, us per step)")
    for material in materials:
        t = profile(sim_cfg, rig_cfg, material, args.steps)
        share = t["constraint"] / t["step"]
        print(
            f"  {material:8s} step {t['step']:6.0f}  position {t['position']:5.0f}  constraint solver {t['constraint']:6.0f} ({share:.0%})"
        )

    print("\nsolver options, one at a time (shape: RMSE to the default setting's, mm, every 100 steps)")
    for material in materials:
        rig = SimRig(sim_cfg, rig_cfg, material)
        opt = rig.sim.model.opt
        print(
            f"  {material}: default = {mujoco.mjtSolver(opt.solver).name}, iterations {opt.iterations}, "
            f"tolerance {opt.tolerance:g}, ls_iterations {opt.ls_iterations}"
        )
        reference, iters, us = tour(rig, args.steps)
        print(f"    {'default':18s} iterations {iters:5.2f}  {us:5.0f} us/step")
        for label, field, value in VARIANTS:
            rig = SimRig(sim_cfg, rig_cfg, material)
            setattr(rig.sim.model.opt, field, value)
            try:
                shapes, iters, us = tour(rig, args.steps)
            except Exception as exc:  # noqa: BLE001 - an unstable setting is a result
                print(f"    {label:18s} failed: {exc}")
                continue
            rmse = 1e3 * np.array([np.sqrt(((a - b) ** 2).sum(-1).mean()) for a, b in zip(shapes, reference, strict=True)])
            print(
                f"    {label:18s} iterations {iters:5.2f}  {us:5.0f} us/step  shape max {rmse.max():7.2f}  mean {rmse.mean():7.2f}"
            )


if __name__ == "__main__":
    main()
