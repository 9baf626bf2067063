"""DVC stage ``collect@<material>``: simulated rig -> raw 20 Hz MCAP logs."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.collect.collection import CollectConfig, check_against_sim, collect
from pipeline.core.config import Params, check_material, flatten
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import make_parser, run_stage
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    params = Params.read(args.params)
    sim_cfg = params.section(SimConfig, "sim")
    rig_cfg = params.section(RigConfig, "rig")
    log_cfg = params.section(LogConfig, "logs")
    cfg = params.section(CollectConfig, "collect")
    check_material(args.material, params.materials(), "--material")
    sim_cfg.material(args.material)
    check_against_sim(cfg, sim_cfg, rig_cfg, log_cfg)
    run_params = {
        "material": args.material,
        **flatten(cfg, "collect"),
        **flatten(sim_cfg.material(args.material), "material_preset"),
    }
    with mlflow_runs.stage_run("collect", "data", f"collect-{args.material}", run_params) as run:
        summary = collect(sim_cfg, rig_cfg, log_cfg, cfg, args.material, args.out)
        dur = summary["episode_duration_s"]
        wall = summary["wall_s"]
        n_new = summary["n_episodes"] - summary["resumed_from"]
        run.log_metrics(
            {
                "collect/n_episodes": summary["n_episodes"],
                "collect/episode_duration_mean_s": dur["mean"] or 0.0,
                "collect/episode_duration_std_s": dur["std"] or 0.0,
                "collect/wall_s": wall,
                "collect/episodes_per_min": 60.0 * n_new / wall if wall > 0 else 0.0,
                "collect/inversion_success": summary["inversion_success"] or 0.0,
            }
        )
        run.log_artifact(args.out / "collect.json")
    print(
        f"collected {summary['n_episodes']} {args.material} episodes "
        f"({summary['resumed_from']} resumed), duration {dur['mean']:.1f} ± {dur['std']:.1f} s"
    )


if __name__ == "__main__":
    sys.exit(run_stage(main))
