"""Ingest throughput vs a bare read-and-decode pass with the ``mcap`` reader.

Usage: python benchmarks/ingest_speed.py [raw/sim/soft]
(without an argument a small collection is made in a temp dir first).
Prints MB/s of MCAP and frames/s, and the ratio ingest / bare pass.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from pipeline.collect.collection import CollectConfig, collect
from pipeline.ingest.config import IngestConfig
from pipeline.ingest.ingestion import ingest_logs
from pipeline.ingest.sources import find_log_files
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig


def bare_pass(files: list[Path]) -> tuple[float, int]:
    t = time.perf_counter()
    n = 0
    for path in files:
        with open(path, "rb") as f:
            for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                n += 1
    return time.perf_counter() - t, n


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="ingest_bench_"))
    if len(sys.argv) > 1:
        source = Path(sys.argv[1])
    else:
        source = tmp / "raw"
        collect(SimConfig(), RigConfig(), LogConfig(), CollectConfig(n_episodes=10, progress=False), "soft", source)
    files = find_log_files(source)
    mb = sum(p.stat().st_size for p in files) / 1e6
    # Warm-up (imports, decoder compilation) on one file, excluded from both timings.
    bare_pass(files[:1])
    ingest_logs(files[0], tmp / "warm", LogConfig(), IngestConfig(n_test_episodes=0, n_val_episodes=0), "soft")
    bare_s, n_msgs = bare_pass(files)
    result = ingest_logs(source, tmp / "out", LogConfig(), IngestConfig(n_test_episodes=1, n_val_episodes=0), "soft")
    ingest_s = result["wall_s"]
    frames = result["info"]["total_frames"]
    print(f"files: {len(files)}  MCAP: {mb:.1f} MB  messages: {n_msgs}  frames (10 Hz): {frames}")
    print(f"bare read+decode: {bare_s:.2f} s  ({mb / bare_s:.1f} MB/s)")
    print(f"ingest:           {ingest_s:.2f} s  ({mb / ingest_s:.1f} MB/s, {frames / ingest_s:.0f} frames/s)")
    print(f"ratio ingest / bare pass: {ingest_s / bare_s:.2f}x (target <= 2x)")


if __name__ == "__main__":
    main()
