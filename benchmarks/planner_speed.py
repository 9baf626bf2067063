"""Speed of the simulator planner (pipeline/evaluation/planner.py) on this machine (prints figures; not a test).

``python benchmarks/planner_speed.py [--params params.yaml] [--material soft] [--hold-s 5] [--goals 4]``

Goals are synthetic: the end shapes (and end poses, and 10 Hz recorded commands) of short scripted
motions, each recorded from the rig's start (``SimRig.reset_start``). The planner (default
``PlannerConfig``) then plays them as one sequence from the start, through the rollout's loop
(``start_goal``; per query the command layer, ``send_desired`` and the 20 Hz waits), as the
``paper`` protocol does: the first goal from the start, every other from where the last one ended.
Per goal it prints the planning wall time, the candidates, the wall seconds per candidate-second
(one candidate rolls out one window, ``hold_s`` of sim time), the choice and its predicted and
executed RMSE (equal: the sim is deterministic). Sections ``sim``, ``rig``, ``logs`` and
``evaluate`` come from ``--params`` (the dataclass defaults where that file does not load).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.core.config import ConfigError, Params  # noqa: E402
from pipeline.core.mdp import make_observation  # noqa: E402
from pipeline.core.shape import rmse, shape_class, signed_bow  # noqa: E402
from pipeline.core.workspace import action_to_poses  # noqa: E402
from pipeline.evaluation.config import EvaluateConfig  # noqa: E402
from pipeline.evaluation.planner import PlannerConfig, SimPlanner  # noqa: E402
from pipeline.evaluation.protocol import Goal  # noqa: E402
from pipeline.rawlog.contract import LogConfig  # noqa: E402
from pipeline.rig.robot import RigConfig, SimRig  # noqa: E402
from pipeline.rig.script import run_script  # noqa: E402
from pipeline.rig.sim import SimConfig  # noqa: E402

# (t_s, left, right) targets from the start: a convex bow, a concave one, an S, a two-step bow.
MOTIONS = [
    [(0.0, [0.5, 0.22, 0.5], [0.5, -0.22, -0.5])],
    [(0.0, [0.48, 0.2, -0.6], [0.48, -0.22, 0.5])],
    [(0.0, [0.46, 0.21, 0.6], [0.5, -0.21, 0.6])],
    [(0.0, [0.5, 0.24, 0.4], [0.5, -0.24, -0.4]), (2.3, [0.45, 0.2, 0.3], [0.5, -0.2, -0.6])],
    [(0.0, [0.52, 0.2, -0.3], [0.45, -0.2, 0.4]), (1.7, [0.5, 0.19, -0.6], [0.47, -0.2, 0.6])],
]


def configs(path: Path) -> tuple[SimConfig, RigConfig, LogConfig, EvaluateConfig, str]:
    try:
        params = Params.read(path)
        return (
            params.section(SimConfig, "sim"),
            params.section(RigConfig, "rig"),
            params.section(LogConfig, "logs"),
            params.section(EvaluateConfig, "evaluate"),
            str(path),
        )
    except (ConfigError, OSError) as exc:
        return SimConfig(), RigConfig(), LogConfig(), EvaluateConfig(), f"dataclass defaults ({path} did not load: {exc})"


def make_goal(episode: int, rig: SimRig, commands: np.ndarray, straight_tol_m: float) -> Goal:
    shape = rig.sim.shape()
    left, right = rig.measured_poses()
    return Goal(episode, shape, shape_class(shape, straight_tol_m), signed_bow(shape), left, right, commands=commands)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", type=Path, default=REPO / "params.yaml")
    ap.add_argument("--material", default="soft")
    ap.add_argument("--hold-s", type=float, default=None, help="goal hold (default: evaluate.hold_s)")
    ap.add_argument("--goals", type=int, default=4, help=f"goals (at most {len(MOTIONS)})")
    args = ap.parse_args()
    sim_cfg, rig_cfg, log_cfg, eval_cfg, source = configs(args.params)
    hold_s = args.hold_s if args.hold_s is not None else eval_cfg.hold_s
    cfg = PlannerConfig()
    print(f"configs: {source}; material {args.material}; hold {hold_s} s; policy {eval_cfg.policy_rate_hz} Hz; {cfg}")
    print(f"cpu: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")

    rig = SimRig(sim_cfg, rig_cfg, args.material)
    goals = []
    for k, motion in enumerate(MOTIONS[: args.goals]):
        rig.reset_start()
        goals.append(make_goal(k, rig, run_script(rig, motion, hold_s), eval_cfg.straight_tol_m))

    t0 = time.perf_counter()
    planner = SimPlanner.from_configs(sim_cfg, rig_cfg, eval_cfg, log_cfg, args.material, cfg)
    build_s = time.perf_counter() - t0
    print(f"planner built (scratch rig) in {build_s * 1e3:.1f} ms")

    layer = rig_cfg.command_layer()
    ticks = int(round(log_cfg.rate_hz / eval_cfg.policy_rate_hz))
    rig.reset_start()
    header = (
        f"{'goal':>4} {'class':>8} {'plan s':>7} {'cands':>5} {'s/cand-s':>8} {'rt x':>6} {'chosen':>14} {'pred':>8} {'exec':>8}"
    )
    print(header)
    total_plan, total_cand_s = 0.0, 0.0
    for goal in goals:
        planner.start_goal(goal, rig, hold_s)
        plan = planner.last_plan
        assert plan is not None
        for _ in range(eval_cfg.queries(hold_s)):
            obs = rig.observe()
            action = planner(make_observation(goal.shape, rig.sim.shape(), obs.left_pose, obs.right_pose)[None])[0]
            rig.send_desired(*layer.apply(*action_to_poses(action)))
            for _ in range(ticks):
                rig.wait(1.0 / log_cfg.rate_hz)
        executed = float(rmse(goal.shape, rig.sim.shape()))
        cand_s = len(plan.rmses) * hold_s
        total_plan += plan.wall_s
        total_cand_s += cand_s
        print(
            f"{goal.episode:>4} {goal.curvature:>8} {plan.wall_s:>7.2f} {len(plan.rmses):>5} {plan.wall_s / cand_s:>8.4f} "
            f"{cand_s / plan.wall_s:>6.1f} {plan.chosen:>14} {plan.predicted_rmse:>8.5f} {executed:>8.5f}"
        )
    n = len(goals)
    print(
        f"mean: {total_plan / n:.2f} s planning per goal, {total_plan / total_cand_s:.4f} wall s per candidate-second "
        f"(sim {total_cand_s / total_plan:.1f}x real time); a {eval_cfg.n_shapes}-goal sequence at this hold plans in "
        f"about {eval_cfg.n_shapes * total_plan / n:.0f} s"
    )


if __name__ == "__main__":
    main()
