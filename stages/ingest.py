"""DVC stage ``ingest@<material>``: raw MCAP logs -> 10 Hz Parquet episodes.

``--source`` defaults to ``raw/sim/<material>``; point it at a folder of a real
rig's recordings (bare MCAP files or ``ros2 bag record -s mcap`` folders).

Console: one line of what was ingested (stdout); on stderr, one line of the
files skipped (counts by reason), one if episodes were renumbered, and one per
skipped episode. Details are in ``<out>/quality.json``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.config import Params, check_material, flatten
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import make_parser, run_stage
from pipeline.ingest.config import IngestConfig
from pipeline.ingest.ingestion import ingest_logs
from pipeline.ingest.quality import summary_lines
from pipeline.ingest.sources import find_log_sources
from pipeline.rawlog.contract import LogConfig


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument("--source", type=Path, help="folder of MCAP logs (default raw/sim/<material>)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    params = Params.read(args.params)
    log_cfg = params.section(LogConfig, "logs")
    cfg = params.section(IngestConfig, "ingest")
    check_material(args.material, params.materials(), "--material")
    source = args.source or Path("raw/sim") / args.material
    find_log_sources(source)  # a missing folder or a link out of it is refused before anything reads it (MLflow digests it)
    run_params = {"material": args.material, "source": str(source), **flatten(cfg, "ingest")}
    with mlflow_runs.stage_run("ingest", "data", f"ingest-{args.material}", run_params, inputs=[source]) as run:
        result = ingest_logs(source, args.out, log_cfg, cfg, args.material)
        info, quality, wall = result["info"], result["quality"], result["wall_s"]
        run.log_metrics(
            {
                "ingest/episodes_kept": len(quality.episodes_kept),
                "ingest/episodes_skipped": len(quality.episodes_skipped),
                "ingest/frames": info["total_frames"],
                "ingest/frames_interpolated": quality.frames_interpolated,
                "ingest/wall_s": wall,
                "ingest/mb_per_s": result["n_bytes"] / 1e6 / wall,
                "ingest/frames_per_s": info["total_frames"] / wall,
            }
        )
        run.log_artifact(args.out / "quality.json")
        run.log_artifact(args.out / "meta" / "info.json")
    print(
        f"ingested {info['total_episodes']} {args.material} episodes ({info['total_frames']} frames, "
        f"{len(quality.episodes_skipped)} skipped) in {wall:.1f} s; split {len(info['split']['train'])} train / "
        + (f"{len(info['split']['val'])} val / " if "val" in info["split"] else "")
        + f"{len(info['split']['test'])} test"
    )
    for line in summary_lines(quality, args.out):
        print(line, file=sys.stderr)
    for skip in quality.episodes_skipped:
        print(f"  skipped episode {skip['episode']} ({skip['file']}): {skip['reason']}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(run_stage(main))
