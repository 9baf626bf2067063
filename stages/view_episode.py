"""Open one dataset episode in Rerun (LeRobot-style one-command viewer).

``python -m stages.view_episode processed/soft/tracked --episode 3 [--save out.rrd]``

Shows the tracked shape (green), ground truth (blue) and goal (red) strips,
the measured and commanded gripper poses, and the camera image when the
episode (or, for a tracked folder, its ingested sibling) has one. Without
``--save`` it spawns a local viewer; with it, it only writes the file.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.stage import run_stage
from pipeline.viz import write_episode_rrd


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path, help="Parquet episode folder (processed/<material>/tracked or .../episodes)")
    parser.add_argument("--episode", type=int, required=True)
    parser.add_argument("--save", type=Path, help="write this .rrd instead of spawning a viewer")
    args = parser.parse_args(argv)
    counts = write_episode_rrd(args.folder, args.episode, args.save)
    where = args.save if args.save is not None else "viewer"
    print(f"episode {args.episode} of {args.folder} -> {where}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))


if __name__ == "__main__":
    sys.exit(run_stage(main))
