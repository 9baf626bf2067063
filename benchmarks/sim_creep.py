"""How far the DLO keeps moving after a motion, per contact model (prints figures; not a test).

``python benchmarks/sim_creep.py [--material soft] [--episodes 8] [--variants default elliptic3 elliptic10]``

Plays the first ``--episodes`` collection episodes' targets (``collect.seed``, sampled as
collection samples them) from the rig's start, one after another, each to the end of its motion,
then holds 8 s and prints, per 0.5 s of the hold, the largest displacement of any centreline
point (mm). Variants change the contact model only: ``default`` (params.yaml: pyramidal cone,
impratio 1), ``ellipticN`` (elliptic friction cone, impratio N), ``pyramidalN`` (impratio N),
``noslipN`` (N no-slip iterations). The wall time of each variant is the cost of its physics.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.collect.collection import CollectConfig, sample_mode, sample_targets  # noqa: E402
from pipeline.core.config import Params  # noqa: E402
from pipeline.core.shape import signed_bow  # noqa: E402
from pipeline.rig.robot import RigConfig, SimRig  # noqa: E402
from pipeline.rig.sim import SimConfig  # noqa: E402

HOLD_S, WINDOW_S = 8.0, 0.5


def apply_variant(model: mujoco.MjModel, variant: str) -> None:
    m = re.fullmatch(r"(default|elliptic|pyramidal|noslip)(\d*)", variant)
    if m is None:
        raise SystemExit(f"unknown variant {variant!r}")
    kind, n = m.group(1), float(m.group(2) or 1)
    if kind == "elliptic":
        model.opt.cone, model.opt.impratio = mujoco.mjtCone.mjCONE_ELLIPTIC, n
    elif kind == "pyramidal":
        model.opt.impratio = n
    elif kind == "noslip":
        model.opt.noslip_iterations = int(n)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", type=Path, default=REPO / "params.yaml")
    ap.add_argument("--material", default="soft")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--variants", nargs="+", default=["default", "elliptic3", "elliptic10"])
    args = ap.parse_args()
    params = Params.read(args.params)
    sim_cfg, rig_cfg = params.section(SimConfig, "sim"), params.section(RigConfig, "rig")
    cc = params.section(CollectConfig, "collect")
    for variant in args.variants:
        rig = SimRig(sim_cfg, rig_cfg, args.material)
        apply_variant(rig.sim.model, variant)
        rig.reset_start()
        t0 = time.perf_counter()
        late = []
        print(f"{args.material} {variant}: max centreline displacement per {WINDOW_S} s of an {HOLD_S} s hold (mm)")
        for k in range(args.episodes):
            rng = np.random.default_rng([cc.seed, k])
            mode = sample_mode(rng, cc)
            left, right = rig.measured_poses()
            for tl, tr in sample_targets(rng, mode, left, right, signed_bow(rig.sim.shape()), cc, sim_cfg, rig_cfg):
                rig.send_desired(tl, tr)
                while not rig.motion_done():
                    rig.advance(10)
            prev, steps = rig.sim.centreline().copy(), int(round(WINDOW_S / sim_cfg.timestep_s))
            moved = []
            for _ in range(int(HOLD_S / WINDOW_S)):
                rig.advance(steps)
                now = rig.sim.centreline().copy()
                moved.append(1000 * float(np.max(np.linalg.norm(now - prev, axis=1))))
                prev = now
            late.append(moved[-1])
            print(f"  episode {k} {mode:9s} " + " ".join(f"{x:5.2f}" for x in moved))
        wall = time.perf_counter() - t0
        print(f"  last window: mean {np.mean(late):.2f} mm, max {np.max(late):.2f} mm; wall {wall:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
