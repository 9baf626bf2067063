"""How the settled 18-point shape depends on the rope's discretisation (prints figures; not a test).

``python benchmarks/sim_convergence.py [--params params.yaml] [--segments 12 18 24 36] [--timesteps 0.005 0.002]``

Every scenario starts from the straight rope, moves the grippers through one
or two legs of fixed duration and lets the rig rest; the 18-point shape
(resampled by arc length, so every discretisation is comparable) is then
compared with the one of a much finer rod (``--ref-segments`` 72 at
``--ref-timestep`` 1 ms) after the same scenario. The reference rests until no
point moved more than ``--tol-mm`` over the last 0.5 s (or ``--max-s``);
every other rod rests exactly as long, so that slow creep on the friction
table does not bias the comparison, and its own last-0.5 s change is printed.
A coarser rod (``--check-segments`` 48 at 1 ms) against the reference says
how converged the reference itself is. Two sets:

* **non-bifurcating** (NB): end poses that set the shape. *Taut* motions
  (``NB_TAUT``) hold the rope in slight tension with turned ends, on both
  tables; *bent* ones (``NB_BENT``) leave exactly the chord the end angles
  give, so bending alone sets the shape, frictionless only. Frictionless, the
  RMSE here is the discretisation error itself; issue 11's rule applies to
  it: within 3 mm of the converged shape at >= 15x real time per core. On the
  friction table the rope creeps after a motion, at a speed that depends on
  the discretisation, and the RMSE includes that (docs/results.md).
* **buckling** (``BUCKLING_MOTIONS``): the grippers push the ends together, the
  rope buckles and which side it bows to is a bifurcation that any change of
  the discretisation can flip. Reported as the rate of flipped bows (sign of
  :func:`pipeline.core.shape.signed_bow` differs from the reference's) and the RMSE
  of the cases that did not flip.

Both materials; tables frictionless and ``sim.table_friction``. *Frictionless*
is MuJoCo's frictionless contact (``condim`` 1, normal force only): a tiny
coefficient in the elliptic cone (the first measurement's 1e-3) makes the
solver inject energy, the rope hops off the table and never settles at any
discretisation (``--frictionless-mu 1e-3`` reproduces it). The real-time
factor is sim seconds per CPU second (``time.process_time``) on the friction
scenarios, the pipeline's case. ``hold`` is the largest distance between a
gripper and the rope end it holds (the weld and fingertip mass were tuned at
18 segments).

``--cone elliptic --impratio 10`` (and ``--noslip N``) switch every rod,
the reference included, to MuJoCo's harder friction model: the question is
whether the friction table's creep, and with it the creep-timing error,
goes away when friction holds (docs/results.md).

``--iterations N`` caps the Newton solver's iterations of the rods under test
only (the reference and the check rod keep MuJoCo's 100): does a cheaper,
inexact solve (``benchmarks/sim_solver.py``) move the settled shapes?
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import mujoco
import numpy as np

from pipeline.core.config import Params, check_material
from pipeline.core.shape import rmse, signed_bow
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig, SimUnstableError

# A motion is a list of legs ((x, y, yaw) left, (x, y, yaw) right, duration s), from the straight rope
# (ends at y = +-0.275, yaw 0). Yaw +a on the left and -a on the right bows the rope towards +x.
# Non-bifurcating, taut: the chord is 1.5-2 mm longer than the one the end angles leave, so the welds hold
# the rope in slight tension and, frictionless, the end poses set the shape. Run on both tables; on the
# friction table that tension is not enough (docs/results.md): friction holds the soft rope where the motion
# left it, and the elastic cord creeps towards the frictionless shape at a speed that depends on the
# discretisation, so there the RMSE at a given time measures the creep as much as the shape.
NB_TAUT = {
    # End angles +-0.25 (a free arc's chord would be L sin(a)/a = 0.5443 m), chord 0.5463 m.
    "taut C": [((0.5, 0.27315, 0.25), (0.5, -0.27315, -0.25), 1.2)],
    # Ends 4 cm apart in x at yaw 0 (the S shortens the chord by ~1.8 mm), chord 0.549 m. With 3 cm at
    # this chord (no tension) the symmetric S is unstable and drifts.
    "taut S": [((0.52, 0.27409, 0.0), (0.48, -0.27409, 0.0), 1.2)],
    # One end turned by 0.3 rad, the other straight (free chord ~0.5467 m), chord 0.5482 m.
    "taut hook": [((0.5, 0.2741, 0.3), (0.5, -0.2741, 0.0), 1.2)],
    # Concave: end angles -+0.2 about a chord turned by ~0.04 rad, 4 cm towards the robot, chord 0.5478 m.
    "taut turned C": [((0.45, 0.27372, -0.2), (0.47, -0.27372, 0.2), 1.2)],
}
# Non-bifurcating, bent: the chord the end angles leave, no tension, so bending alone sets the shape; run
# frictionless only. On the 0.6 table these creep for seconds and the elastic cord can snap through to
# the frictionless shape 5-10 s after the motion (a bifurcation again, in time).
NB_BENT = {
    "C arc": [((0.5, 0.272, 0.25), (0.5, -0.272, -0.25), 1.2)],
    "hook": [((0.5, 0.2733, 0.3), (0.5, -0.2733, 0.0), 1.2)],
    "turned C": [((0.45, 0.273, -0.2), (0.47, -0.273, 0.2), 1.2)],
}
# The first measurement's motions (via, final), here with fixed 1.5 s legs: the ends come 0.19-0.36 m
# closer than the rope's length and it buckles.
BUCKLING_MOTIONS = {
    "buckle": [((0.5, 0.16, 0.5), (0.5, -0.16, -0.5), 1.5), ((0.45, 0.18, 0.2), (0.5, -0.18, -0.3), 1.5)],
    "squeeze": [((0.4, 0.22, -0.4), (0.55, -0.22, 0.3), 1.5), ((0.5, 0.26, 0.0), (0.5, -0.26, 0.0), 1.5)],
    "twist S": [((0.55, 0.14, 0.6), (0.45, -0.14, 0.6), 1.5), ((0.5, 0.2, 0.5), (0.5, -0.2, 0.5), 1.5)],
}
FRICTIONLESS = 0.0  # label of the condim-1 table


@dataclasses.dataclass
class Settled:
    shape: np.ndarray
    change_mm: float  # largest point displacement over the last 0.5 s
    rest_s: float  # time from the end of the last leg to the settled shape
    hold_mm: float  # largest gripper-to-rope-end distance at the end
    sim_s: float
    cpu_s: float


def settle(
    cfg: SimConfig,
    rig: RigConfig,
    material: str,
    legs: list,
    frictionless: bool,
    opts: argparse.Namespace,
    rest_s: float | None,
    iterations: int | None = None,
) -> Settled:
    """Run the legs, then rest ``rest_s``, or (None) until no point moved more than ``opts.tol_mm`` over the
    last 0.5 s (checked every 0.25 s after ``opts.min_s``; at most ``opts.max_s``)."""
    r = SimRig(cfg, rig, material)
    contact_options(r.sim.model, opts)
    if iterations:
        r.sim.model.opt.iterations = iterations
    if frictionless:
        r.sim.model.geom_condim[:] = 1  # normal force only; read by the collision code at every step
    t0 = time.process_time()
    for left, right, duration in legs:
        r.send_desired(np.array(left), np.array(right), (duration, duration))
        r.wait(duration)
    history, rest = [r.sim.shape()], 0.0
    while True:
        r.wait(0.25)
        rest += 0.25
        history.append(r.sim.shape())
        change = 1000 * float(np.linalg.norm(history[-1] - history[-3], axis=1).max()) if len(history) >= 3 else np.inf
        if rest_s is not None:
            if rest >= rest_s - 1e-9:
                break
        elif rest >= opts.max_s - 1e-9 or (rest >= opts.min_s - 1e-9 and change < opts.tol_mm):
            break
    cpu = time.process_time() - t0
    line = r.sim.centreline()[:, :2]
    hold = max(
        float(np.linalg.norm(line[0] - r.sim.gripper_pose("left")[:2])),
        float(np.linalg.norm(line[-1] - r.sim.gripper_pose("right")[:2])),
    )
    return Settled(history[-1], change, rest, 1000 * hold, r.time_s, cpu)


def contact_options(model: mujoco.MjModel, opts: argparse.Namespace) -> None:
    """``--cone`` / ``--impratio`` / ``--noslip``: MuJoCo's friction model, for every rod alike (reference included)."""
    model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if opts.cone == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    model.opt.impratio = opts.impratio
    model.opt.noslip_iterations = opts.noslip


def scenarios(motions: dict, materials, frictions: tuple) -> list[tuple[str, float, str]]:
    return [(m, mu, k) for k in motions for m in materials for mu in frictions]


def run_set(base, rig, n, dt, cases, motions, args, rests: dict | None = None, iterations: int | None = None) -> dict:
    """Settle every case; with ``rests`` (case -> Settled) rest exactly as long as those did."""
    out = {}
    fmu = args.frictionless_mu
    for m, mu, k in cases:
        # Built with a tiny friction (exactly 0 can make the model's first forward pass fail: rank-deficient
        # Hessian), then switched to condim 1 in settle() unless --frictionless-mu asks for the elliptic cone.
        table = (1e-3 if fmu is None else fmu) if mu == FRICTIONLESS else mu
        cfg = dataclasses.replace(base, n_segments=n, timestep_s=dt, table_friction=table)
        rest = None if rests is None else rests[(m, mu, k)].rest_s
        out[(m, mu, k)] = settle(cfg, rig, m, motions[k], mu == FRICTIONLESS and fmu is None, args, rest, iterations)
    return out


def rt_factor(results: list[dict], friction: float) -> float:
    sim_s = sum(s.sim_s for res in results for key, s in res.items() if key[1] == friction)
    cpu_s = sum(s.cpu_s for res in results for key, s in res.items() if key[1] == friction)
    return sim_s / cpu_s if cpu_s > 0 else float("nan")


def fmt_case(c: tuple) -> str:
    return f"{c[2]}/{c[0]}/mu={c[1]:g}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--segments", type=int, nargs="+", default=[12, 18, 24, 36])
    parser.add_argument("--timesteps", type=float, nargs="+", default=[0.005, 0.002])
    parser.add_argument("--ref-segments", type=int, default=72)
    parser.add_argument("--ref-timestep", type=float, default=0.001)
    parser.add_argument("--check-segments", type=int, default=48, help="coarser rod compared with the reference (0: skip)")
    parser.add_argument("--check-timestep", type=float, default=0.001)
    parser.add_argument("--taut", nargs="*", default=["taut C", "taut hook", "taut turned C"], choices=list(NB_TAUT))
    parser.add_argument("--bent", nargs="*", default=list(NB_BENT), choices=list(NB_BENT))
    parser.add_argument("--buckling", nargs="*", default=["buckle", "squeeze"], choices=list(BUCKLING_MOTIONS))
    parser.add_argument("--materials", nargs="+", default=None, help="default: params.yaml's materials")
    parser.add_argument("--min-s", type=float, default=1.0, help="shortest rest after the last leg")
    parser.add_argument("--max-s", type=float, default=4.0, help="longest rest after the last leg")
    parser.add_argument("--tol-mm", type=float, default=0.5, help="settled: no point moved more over the last 0.5 s")
    parser.add_argument(
        "--cone", choices=["pyramidal", "elliptic"], default="pyramidal", help="friction cone (the sim's: pyramidal)"
    )
    parser.add_argument("--impratio", type=float, default=1.0, help="frictional-to-normal impedance ratio (the sim's: 1)")
    parser.add_argument("--noslip", type=int, default=0, help="no-slip solver iterations (the sim's: 0)")
    parser.add_argument("--frictionless-mu", type=float, default=None, help="use this elliptic-cone friction instead of condim 1")
    parser.add_argument(
        "--iterations", type=int, default=0, help="cap the solver iterations of the rods under test (0: MuJoCo's 100)"
    )
    args = parser.parse_args()
    params = Params.read(args.params)
    base, rig = params.section(SimConfig, "sim"), params.section(RigConfig, "rig")
    mats = [check_material(m, params.materials(), "--materials") for m in args.materials or params.materials()]
    frictions = (FRICTIONLESS, base.table_friction)
    nb_motions = {**{k: NB_TAUT[k] for k in args.taut}, **{k: NB_BENT[k] for k in args.bent}}
    bk_motions = {k: BUCKLING_MOTIONS[k] for k in args.buckling}
    nb_cases = scenarios({k: 0 for k in args.taut}, mats, frictions) + scenarios({k: 0 for k in args.bent}, mats, (FRICTIONLESS,))
    bk_cases = scenarios(bk_motions, mats, frictions)
    fl = "condim 1" if args.frictionless_mu is None else f"elliptic mu {args.frictionless_mu:g}"
    print(f"contact: {args.cone} cone, impratio {args.impratio:g}, {args.noslip} no-slip iterations; "
          f"solver iterations of the rods under test: {args.iterations or 'MuJoCo default'}")  # fmt: skip
    wall0, cpu0 = time.time(), time.process_time()

    def run(n, dt, cases, motions, rests=None, iterations=None):
        return run_set(base, rig, n, dt, cases, motions, args, rests, iterations)

    print(
        f"{len(nb_cases)} non-bifurcating scenarios ({len(args.taut)} taut motions x {len(mats)} materials x table "
        f"frictionless ({fl}) / {base.table_friction:g}; {len(args.bent)} bent motions x {len(mats)} materials, "
        f"frictionless) and {len(bk_cases)} buckling ones ({len(bk_motions)} motions x {len(mats)} x 2 tables)."
    )
    print(f"The reference rests until no point moved > {args.tol_mm:g} mm over the last 0.5 s ({args.min_s:g}-{args.max_s:g} s "
          f"after the last leg); every other rod rests exactly as long in the same scenario.", flush=True)  # fmt: skip
    ref_nb = run(args.ref_segments, args.ref_timestep, nb_cases, nb_motions)
    ref_bk = run(args.ref_segments, args.ref_timestep, bk_cases, bk_motions)
    ref_all = {**ref_nb, **ref_bk}
    ref_cpu = sum(s.cpu_s for s in ref_all.values())
    ref_sim = sum(s.sim_s for s in ref_all.values())
    print(f"\nreference {args.ref_segments} segments at {args.ref_timestep * 1000:g} ms: {ref_cpu:.0f} CPU s for "
          f"{ref_sim:.1f} sim s ({rt_factor([ref_nb, ref_bk], base.table_friction):.3f}x real time at mu="
          f"{base.table_friction:g}, {rt_factor([ref_nb, ref_bk], FRICTIONLESS):.3f}x frictionless); "
          f"largest change over the last 0.5 s {max(s.change_mm for s in ref_all.values()):.3f} mm; "
          f"end hold <= {max(s.hold_mm for s in ref_all.values()):.2f} mm")  # fmt: skip
    print("  per scenario: rest s, change over its last 0.5 s (mm), signed bow (mm), CPU s")
    for c, s in ref_all.items():
        print(f"  {fmt_case(c):>32}  rest {s.rest_s:5.2f}  change {s.change_mm:6.3f}  bow {1000 * signed_bow(s.shape):7.1f}"
              f"  {s.cpu_s:6.1f}")  # fmt: skip

    if args.check_segments:
        chk = run(args.check_segments, args.check_timestep, nb_cases, nb_motions, ref_nb)
        errs = {c: 1000 * float(rmse(chk[c].shape, ref_nb[c].shape)) for c in nb_cases}
        print(f"\nreference check: {args.check_segments} segments at {args.check_timestep * 1000:g} ms vs the reference, "
              f"non-bifurcating set: worst {max(errs.values()):.2f} mm ({fmt_case(max(errs, key=errs.get))}), mean "
              f"{np.mean(list(errs.values())):.2f} mm; largest change over the last 0.5 s "
              f"{max(s.change_mm for s in chk.values()):.3f} mm; {sum(s.cpu_s for s in chk.values()):.0f} CPU s")  # fmt: skip
        print("  " + ", ".join(f"{fmt_case(c)} {e:.2f}" for c, e in errs.items()))

    mu_f = format(base.table_friction, "g")
    print("\nRMSE (mm) of the settled 18-point shape vs the reference. NB = non-bifurcating set; taut runs on both")
    print("tables, bent frictionless only. B = buckling set: flips = bow on the other side of the chord from the")
    print("reference's; RMSE over the cases that did not flip. settle = largest change over the last 0.5 s;")
    print(f"hold = largest gripper-to-rope-end distance; x real time = sim s per CPU s on the mu={mu_f} scenarios.")
    print(f"{'segs':>4} {'dt ms':>5} | {'NB worst':>8} {'mean':>5} {'taut0':>5} {'taut' + mu_f:>7} {'bent0':>5} {'soft':>5} "
          f"{'elast':>5} | {'B flips':>7} {'worst':>6} {'mean':>5} | {'settle':>6} {'hold':>5} | {'x real':>6}")  # fmt: skip
    for n in args.segments:
        for dt in args.timesteps:
            try:
                nb = run(n, dt, nb_cases, nb_motions, ref_nb, args.iterations)
                bk = run(n, dt, bk_cases, bk_motions, ref_bk, args.iterations)
            except SimUnstableError as exc:
                print(f"{n:4d} {dt * 1000:5g} | unstable: {exc}", flush=True)
                continue
            e = {c: 1000 * float(rmse(nb[c].shape, ref_nb[c].shape)) for c in nb_cases}
            flipped = [c for c in bk_cases if np.sign(signed_bow(bk[c].shape)) != np.sign(signed_bow(ref_bk[c].shape))]
            eb = [1000 * float(rmse(bk[c].shape, ref_bk[c].shape)) for c in bk_cases if c not in flipped]

            def worst(pred, e=e) -> float:
                vals = [v for c, v in e.items() if pred(c)]
                return max(vals) if vals else float("nan")

            every = {**nb, **bk}
            print(f"{n:4d} {dt * 1000:5g} | {max(e.values()):8.2f} {np.mean(list(e.values())):5.2f} "
                  f"{worst(lambda c: c[2] in NB_TAUT and c[1] == FRICTIONLESS):5.2f} "
                  f"{worst(lambda c: c[2] in NB_TAUT and c[1] != FRICTIONLESS):7.2f} {worst(lambda c: c[2] in NB_BENT):5.2f} "
                  f"{worst(lambda c: c[0] == 'soft'):5.2f} {worst(lambda c: c[0] == 'elastic'):5.2f} | "
                  f"{len(flipped):3d}/{len(bk_cases):<3d} {max(eb, default=float('nan')):6.1f} "
                  f"{np.mean(eb) if eb else float('nan'):5.1f} | {max(s.change_mm for s in every.values()):6.2f} "
                  f"{max(s.hold_mm for s in every.values()):5.2f} | {rt_factor([nb, bk], base.table_friction):6.1f}")  # fmt: skip
            unsettled = [fmt_case(c) for c, s in every.items() if s.change_mm >= args.tol_mm]
            print(f"{'':>13}worst NB {fmt_case(max(e, key=e.get))}; {sum(s.cpu_s for s in every.values()):.0f} CPU s"
                  + (f"; flipped {', '.join(fmt_case(c) for c in flipped)}" if flipped else "")
                  + (f"; unsettled {', '.join(unsettled)}" if unsettled else ""), flush=True)  # fmt: skip
    print(f"\nwhole run: {time.time() - wall0:.0f} s wall, {time.process_time() - cpu0:.0f} s CPU")


if __name__ == "__main__":
    main()
