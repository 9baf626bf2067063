"""Path dependence of the simulated rope (paper Fig. 3), by gripper distance and table friction.

``python benchmarks/path_dependence.py [--params params.yaml] [--pairs 8] [--frictions 0.6 1.0]``

For random final gripper poses in the safe workspace (binned by the final
gripper distance), the rig reaches the same final poses by two routes, each
through its own random intermediate pose, and the script prints the RMSE
between the two settled 18-point shapes: how much the state depends on the
path, for each material and table friction. The rope's and the table's geoms
carry the same friction (MuJoCo combines them by taking the larger), so
``--frictions 1.0`` is what every contact had before that was fixed.
Prints figures; not a test.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from pipeline.core.config import Params
from pipeline.core.shape import rmse
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig

BINS_M = ((0.25, 0.35), (0.35, 0.45), (0.45, 0.545))


def random_pose_pair(rng: np.random.Generator, rig: RigConfig, dist: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    ws = rig.workspace
    while True:
        left = np.array([rng.uniform(*ws.x), rng.uniform(*ws.y_left), rng.uniform(*ws.yaw)])
        right = np.array([rng.uniform(*ws.x), rng.uniform(*ws.y_right), rng.uniform(*ws.yaw)])
        if dist[0] <= np.linalg.norm(left[:2] - right[:2]) < dist[1]:
            return left, right


def settle_via(
    sim: SimConfig, rig: RigConfig, material: str, via: tuple[np.ndarray, np.ndarray], final: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    r = SimRig(sim, rig, material)
    for left, right in (via, final):
        r.wait(r.send_desired(left, right) + 0.1)
    r.wait(1.0)
    return r.sim.shape()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--pairs", type=int, default=8, help="final poses per distance bin")
    parser.add_argument("--frictions", type=float, nargs="+", default=[0.6, 1.0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    params = Params.read(args.params)
    sim, rig = params.section(SimConfig, "sim"), params.section(RigConfig, "rig")
    print(
        f"path dependence: RMSE (mm) between shapes reached at the same gripper poses by two routes; {args.pairs} pairs per bin"
    )
    print(f"{'material':8} {'friction':>8} " + " ".join(f"{f'{lo:.2f}-{hi:.2f} m':>22}" for lo, hi in BINS_M))
    for material in params.materials():
        for mu in args.frictions:
            cfg = dataclasses.replace(sim, table_friction=mu)
            cells = []
            for b, dist in enumerate(BINS_M):
                rng = np.random.default_rng([args.seed, b])  # the same poses for every friction and material
                errs = []
                for _ in range(args.pairs):
                    final = random_pose_pair(rng, rig, dist)
                    via_a = random_pose_pair(rng, rig, (0.25, 0.545))
                    via_b = random_pose_pair(rng, rig, (0.25, 0.545))
                    errs.append(
                        float(rmse(settle_via(cfg, rig, material, via_a, final), settle_via(cfg, rig, material, via_b, final)))
                    )
                e = 1000 * np.array(errs)
                cells.append(f"{e.mean():6.1f} (median {np.median(e):5.1f})")
            print(f"{material:8} {mu:8.2f} " + " ".join(f"{c:>22}" for c in cells))


if __name__ == "__main__":
    main()
