"""How the settled 18-point shape depends on the rope's discretisation (prints figures; not a test).

``python benchmarks/sim_convergence.py [--params params.yaml] [--segments 12 18 24 36] [--timesteps 0.005 0.002]``

For each material, table friction (near-frictionless 1e-3 and ``sim.table_friction``)
and a few end poses reached by the same gripper motion, the rig settles and
the script compares the 18-point shape (resampled by arc length, so every
discretisation is comparable) with the one of a much finer rod
(``--ref-segments`` 72 at ``--ref-timestep`` 1 ms). It prints, per
(segments, time step), the worst and mean RMSE against the reference in mm
and the physics speed as a real-time factor per core. Issue 11's rule: keep
the shape within 3 mm of the converged one while staying >= 15x real time.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from pipeline.config import MATERIALS, Params
from pipeline.rig import RigConfig, SimRig
from pipeline.shape import rmse
from pipeline.sim import SimConfig, SimUnstableError

# (via, final) gripper poses: a buckle, a stretch with turned ends, an S-inducing twist.
MOTIONS = [
    (([0.5, 0.16, 0.5], [0.5, -0.16, -0.5]), ([0.45, 0.18, 0.2], [0.5, -0.18, -0.3])),
    (([0.4, 0.22, -0.4], [0.55, -0.22, 0.3]), ([0.5, 0.26, 0.0], [0.5, -0.26, 0.0])),
    (([0.55, 0.14, 0.6], [0.45, -0.14, 0.6]), ([0.5, 0.2, 0.5], [0.5, -0.2, 0.5])),
]


def settle(cfg: SimConfig, rig: RigConfig, material: str, motion: tuple) -> tuple[np.ndarray, float, float]:
    """Settled shape, sim seconds and CPU seconds of one motion."""
    r = SimRig(cfg, rig, material)
    t0 = time.process_time()
    for left, right in motion:
        r.wait(r.send_desired(np.array(left), np.array(right)) + 0.1)
    r.wait(1.5)
    return r.sim.shape(), r.time_s, time.process_time() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--segments", type=int, nargs="+", default=[12, 18, 24, 36])
    parser.add_argument("--timesteps", type=float, nargs="+", default=[0.005, 0.002])
    parser.add_argument("--ref-segments", type=int, default=72)
    parser.add_argument("--ref-timestep", type=float, default=0.001)
    parser.add_argument("--motions", type=int, default=len(MOTIONS))
    args = parser.parse_args()
    params = Params.read(args.params)
    base, rig = params.section(SimConfig, "sim"), params.section(RigConfig, "rig")
    # 'Frictionless' is 1e-3: at exactly 0 MuJoCo's elliptic friction cone makes the Hessian rank-deficient.
    frictions = (1e-3, base.table_friction)
    scenarios = [(m, mu, k) for m in MATERIALS for mu in frictions for k in range(args.motions)]
    ref = {}
    for m, mu, k in scenarios:
        cfg = dataclasses.replace(base, n_segments=args.ref_segments, timestep_s=args.ref_timestep, table_friction=mu)
        ref[(m, mu, k)] = settle(cfg, rig, m, MOTIONS[k])[0]
    print(
        f"settled shape vs a {args.ref_segments}-segment rod at {args.ref_timestep * 1000:g} ms; RMSE in mm over "
        f"{len(scenarios)} scenarios (2 materials x friction {frictions} x {args.motions} motions)"
    )
    print(f"{'segments':>8} {'dt (ms)':>8} {'worst':>7} {'mean':>7} {'soft worst':>10} {'elastic worst':>13} {'x real time':>12}")
    for n in args.segments:
        for dt in args.timesteps:
            errs: dict[str, list[float]] = {m: [] for m in MATERIALS}
            sim_s = cpu_s = 0.0
            try:
                for m, mu, k in scenarios:
                    cfg = dataclasses.replace(base, n_segments=n, timestep_s=dt, table_friction=mu)
                    shape, s, c = settle(cfg, rig, m, MOTIONS[k])
                    errs[m].append(1000 * float(rmse(shape, ref[(m, mu, k)])))
                    sim_s, cpu_s = sim_s + s, cpu_s + c
            except SimUnstableError as exc:
                print(f"{n:8d} {dt * 1000:8g}  unstable ({exc})")
                continue
            allv = [v for vs in errs.values() for v in vs]
            print(f"{n:8d} {dt * 1000:8g} {max(allv):7.2f} {np.mean(allv):7.2f} {max(errs['soft']):10.2f} "
                  f"{max(errs['elastic']):13.2f} {sim_s / max(cpu_s, 1e-9):12.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
