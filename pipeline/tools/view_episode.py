"""Open one dataset episode in Rerun (LeRobot-style one-command viewer).

``python -m pipeline.tools.view_episode processed/soft/tracked --episode 3 [--save out.rrd]``

Shows the tracked shape (green), ground truth (blue) and goal (red) strips,
the measured and commanded gripper poses, and the camera image when the
episode (or, for a tracked folder, its ingested sibling) has one. Without
``--save`` it starts a local viewer listening on ``--bind`` (127.0.0.1 unless
asked otherwise: Rerun's own default is every interface) and ``--port``;
with it, it only writes the file.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.edges.cli import add_debug_flag, run_stage
from pipeline.edges.rerun_viz import LOCALHOST, VIEWER_PORT, write_episode_rrd


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="Parquet episode folder (processed/<material>/tracked or .../episodes)")
    parser.add_argument("--episode", type=int, required=True)
    parser.add_argument("--save", type=Path, help="write this .rrd instead of starting a viewer")
    parser.add_argument("--bind", default=LOCALHOST, help="address the viewer listens on (default: %(default)s; 0.0.0.0 for all)")
    parser.add_argument("--port", type=int, default=VIEWER_PORT, help="viewer port (default: %(default)s)")
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    counts = write_episode_rrd(args.folder, args.episode, args.save, args.bind, args.port)
    where = args.save if args.save is not None else f"viewer on {args.bind}:{args.port}"
    print(f"episode {args.episode} of {args.folder} -> {where}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))


if __name__ == "__main__":
    sys.exit(run_stage(main))
