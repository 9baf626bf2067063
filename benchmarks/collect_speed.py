"""Collection wall time in one process vs sessions in parallel worker processes (prints figures; not a test).

``python benchmarks/collect_speed.py [--params params.yaml] [--material soft] [--episodes 8] [--sessions 2] [--workers 1 2]``

Collects the same ``--episodes`` episodes (``--sessions`` sessions, the
params file's other collect settings: rendering, JPEG, zstd MCAP included)
into a temporary folder once per ``--workers`` value, and prints the wall
time, episodes per minute and the speed-up over the first value. The files
of every run are compared byte for byte with the first run's (they must be
identical: the number of workers only changes the wall time). CPU time
(this process and its workers) over wall time shows how many cores the run
got: on a machine with other load the speed-up is a lower bound.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import tempfile
import time
from pathlib import Path

from pipeline.collect.collection import CollectConfig, collect
from pipeline.core.config import load_section
from pipeline.core.digests import file_digest
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig


def cpu_s() -> float:
    """CPU seconds of this process and its finished children (the worker processes, once joined)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def digests(folder: Path) -> dict[str, str]:
    return {p.name: file_digest(p) for p in sorted(folder.iterdir()) if p.is_file()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--material", default="soft")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--sessions", type=int, default=2)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()

    sim_cfg = load_section(SimConfig, "sim", args.params)
    rig_cfg = load_section(RigConfig, "rig", args.params)
    log_cfg = load_section(LogConfig, "logs", args.params)
    base = dataclasses.replace(
        load_section(CollectConfig, "collect", args.params), n_episodes=args.episodes, sessions=args.sessions, progress=False
    )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}  cpus={os.cpu_count()}  load(1 min)={load:.2f}  "
        f"{args.material}: {args.episodes} episodes in {args.sessions} sessions"
    )
    reference: dict[str, str] | None = None
    first_wall = None
    for workers in args.workers:
        with tempfile.TemporaryDirectory(prefix="collect_speed_") as tmp:
            t0, c0 = time.perf_counter(), cpu_s()
            summary = collect(sim_cfg, rig_cfg, log_cfg, dataclasses.replace(base, workers=workers), args.material, Path(tmp))
            wall, cpu = time.perf_counter() - t0, cpu_s() - c0
            files = digests(Path(tmp))
        sim_s = sum(e["duration_s"] for e in summary["episodes"])
        if reference is None:
            reference, first_wall = files, wall
        same = "identical files" if files == reference else "FILES DIFFER from the first run"
        print(
            f"  workers={workers}: {wall:6.1f} s wall  {60 * args.episodes / wall:5.1f} episodes/min  "
            f"{sim_s / wall:5.1f} x real time  speed-up {first_wall / wall:4.2f}x  CPU {cpu:5.1f} s ({cpu / wall:3.1f} cores)  {same}"
        )


if __name__ == "__main__":
    main()
