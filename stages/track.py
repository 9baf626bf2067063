"""DVC stage ``track@<material>``: 10 Hz episodes -> tracked 18-point shapes (paper §III-A)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.config import Params, check_material, flatten
from pipeline.core.files import atomic_write_json
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import make_parser, run_stage
from pipeline.tracking import TrackConfig, TrackerConfig, track_dataset


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument("--episodes", type=Path, required=True, help="processed/<material>/episodes")
    parser.add_argument("--out", type=Path, required=True, help="processed/<material>/tracked")
    parser.add_argument("--metrics", type=Path, required=True, help="tracking metrics JSON")
    args = parser.parse_args(argv)
    params = Params.read(args.params)
    cfg = params.section(TrackConfig, "track")
    tracker_cfg = params.section(TrackerConfig, "tracker")
    check_material(args.material, params.materials(), "--material")
    tracker_cfg.hsv_for(args.material)
    run_params = {"material": args.material, **flatten(cfg, "track"), **flatten(tracker_cfg, "tracker")}
    with mlflow_runs.stage_run("track", "data", f"track-{args.material}", run_params, inputs=[args.episodes]) as run:
        result = track_dataset(args.episodes, args.out, cfg, tracker_cfg, args.material)
        metrics = {"material": args.material, **result["metrics"]}
        atomic_write_json(args.metrics, metrics)
        run.log_metrics({f"track/{k}": v for k, v in {**metrics, **result["timings"]}.items() if isinstance(v, int | float)})
        run.log_metrics({f"track/frames_{k}": v for k, v in metrics["frame_quality"].items()})
        run.log_artifact(args.metrics)
        run.log_artifact(args.out / "quality.json")
    m = {**result["metrics"], **result["timings"]}
    err = f", error mean {m['mean_mm']:.2f} / p95 {m['p95_mm']:.2f} / max {m['max_mm']:.2f} mm" if "mean_mm" in m else ""
    fps = f", {m['fps']:.0f} frames/s" if "fps" in m else ""
    print(f"tracked {len(result['kept'])} {args.material} episodes ({len(result['skipped'])} skipped){err}{fps}")
    for s in result["skipped"]:
        print(f"  skipped episode {s['episode']}: {s['reason']}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(run_stage(main))
