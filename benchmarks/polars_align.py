"""Ingest's 20 Hz -> 10 Hz alignment: numpy (``pipeline.ingest.align``) against polars ``join_asof``.

Collects a small real sim recording (or reads ``raw/...`` given as argument), ingests it once
with ``build_episode`` wrapped to keep each episode's buffer, then times, per episode, the
look-ups that ``join_asof`` can do:

* zero-order hold of the commanded poses and of the camera frames (the latest sample at or
  before each 10 Hz grid time: ``np.searchsorted(side="right") - 1`` against
  ``join_asof(strategy="backward")``);
* the nearest ground-truth centreline (a tie goes to the later sample; ``strategy="nearest"``);

and the whole ``build_episode`` for scale. Both paths must give equal index arrays on every
episode (so the same Parquet bytes), else it exits 1. Prints microseconds per episode.

Usage::

    .venv/bin/python benchmarks/polars_align.py [raw/sim/soft] [--episodes 4] [--repeat 200]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

try:
    import polars as pl
except ImportError:
    sys.exit("error: polars is not installed (it left the pins, docs/benchmarks.md): pip install polars==2.2.0")

import pipeline.ingest.ingestion as ingestion
from pipeline.collect.collection import CollectConfig, collect
from pipeline.ingest.align import _clean_series, _hold_index, build_episode
from pipeline.ingest.config import IngestConfig
from pipeline.ingest.quality import Quality
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig


def numpy_indices(grid: np.ndarray, series: dict[str, np.ndarray], gt: np.ndarray) -> dict[str, np.ndarray]:
    out = {name: _hold_index(grid, stamps) for name, stamps in series.items()}
    idx = np.clip(np.searchsorted(gt, grid), 0, len(gt) - 1)
    prev = np.clip(idx - 1, 0, len(gt) - 1)
    out["gt"] = np.where(np.abs(gt[prev] - grid) < np.abs(gt[idx] - grid), prev, idx)
    return out


def polars_indices(grid: np.ndarray, series: dict[str, np.ndarray], gt: np.ndarray) -> dict[str, np.ndarray]:
    left = pl.DataFrame({"t": grid}).set_sorted("t")
    out = {}
    for name, stamps in series.items():
        right = pl.DataFrame({"t": stamps, "i": np.arange(len(stamps))}).set_sorted("t")
        out[name] = left.join_asof(right, on="t", strategy="backward")["i"].fill_null(-1).to_numpy()
    # "nearest" keeps the earlier sample on a tie; align.py keeps the later one: search the
    # reversed (negated) time axis so that the tie goes the same way.
    rev_left = pl.DataFrame({"t": -grid[::-1]}).set_sorted("t")
    rev_right = pl.DataFrame({"t": -gt[::-1], "i": np.arange(len(gt))[::-1]}).set_sorted("t")
    out["gt"] = rev_left.join_asof(rev_right, on="t", strategy="nearest")["i"].to_numpy()[::-1]
    return out


def polars_batched(grids: list[np.ndarray], stamps: list[np.ndarray]) -> np.ndarray:
    """One ``join_asof(by="episode")`` over all episodes' hold look-ups of one topic."""
    left = pl.DataFrame({"ep": np.repeat(np.arange(len(grids)), [len(g) for g in grids]), "t": np.concatenate(grids)})
    right = pl.DataFrame(
        {
            "ep": np.repeat(np.arange(len(stamps)), [len(s) for s in stamps]),
            "t": np.concatenate(stamps),
            "i": np.concatenate([np.arange(len(s)) for s in stamps]),
        }
    )
    return (
        left.join_asof(right.sort("t"), on="t", by="ep", strategy="backward", check_sortedness=False)["i"]
        .fill_null(-1)
        .to_numpy()
    )


def numpy_batched(grids: list[np.ndarray], stamps: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([_hold_index(g, s) for g, s in zip(grids, stamps, strict=True)])


def per_call_us(fn: Any, args: tuple[Any, ...], repeat: int) -> float:
    fn(*args)  # warm-up
    t = time.perf_counter()
    for _ in range(repeat):
        fn(*args)
    return (time.perf_counter() - t) / repeat * 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("source", nargs="?", type=Path)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="polars_align_"))
    source = args.source
    if source is None:
        source = tmp / "raw"
        collect(SimConfig(), RigConfig(), LogConfig(), CollectConfig(n_episodes=args.episodes, progress=False), "soft", source)

    kept: list[tuple[Any, ...]] = []

    def keep(buf: Any, topics: Any, cfg: Any, quality: Any) -> Any:
        kept.append((buf, topics, cfg))
        return build_episode(buf, topics, cfg, quality)

    ingestion.build_episode = keep  # type: ignore[assignment]
    ingestion.ingest_logs(source, tmp / "out", LogConfig(), IngestConfig(n_test_episodes=0, n_val_episodes=0), "soft")

    rows = []
    grids: list[np.ndarray] = []
    colour: list[np.ndarray] = []
    for buf, topics, cfg in kept:
        q = Quality()
        step_ns = int(round(1e9 / cfg.fps))
        grid = np.arange(buf.start_ns, buf.end_ns + 1, step_ns, dtype=np.int64)
        series = {
            t: _clean_series(buf.series[t], q, finite_check=False)[0] for t in (topics.left_cmd, topics.right_cmd, topics.color)
        }
        gt = _clean_series(buf.series[topics.ground_truth], q, finite_check=False)[0]
        a, b = numpy_indices(grid, series, gt), polars_indices(grid, series, gt)
        same = all(np.array_equal(a[k], b[k]) for k in a)
        if not same:
            print(f"error: episode {buf.episode}: polars and numpy indices differ", file=sys.stderr)
            sys.exit(1)
        grids.append(grid)
        colour.append(series[topics.color])
        n_raw = sum(len(v) for v in buf.series.values())
        rows.append(
            (
                len(grid),
                n_raw,
                per_call_us(numpy_indices, (grid, series, gt), args.repeat),
                per_call_us(polars_indices, (grid, series, gt), args.repeat),
                per_call_us(build_episode, (buf, topics, cfg, Quality()), max(args.repeat // 10, 3)),
            )
        )
    if not np.array_equal(numpy_batched(grids, colour), polars_batched(grids, colour)):
        print("error: batched polars and numpy camera indices differ", file=sys.stderr)
        sys.exit(1)
    batched_np = per_call_us(numpy_batched, (grids, colour), args.repeat)
    batched_pl = per_call_us(polars_batched, (grids, colour), args.repeat)
    r = np.array(rows)
    print(f"episodes: {len(rows)}  10 Hz frames/episode: {r[:, 0].mean():.0f}  raw samples/episode: {r[:, 1].mean():.0f}")
    print("index arrays equal on every episode: yes")
    print(f"look-ups numpy (searchsorted): {r[:, 2].mean():8.1f} us/episode")
    print(f"look-ups polars (join_asof):   {r[:, 3].mean():8.1f} us/episode  ({r[:, 3].mean() / r[:, 2].mean():.1f}x numpy)")
    print(
        f"camera hold, all {len(grids)} episodes in one call: numpy {batched_np:.1f} us, "
        f"polars join_asof(by=episode) {batched_pl:.1f} us ({batched_pl / batched_np:.1f}x numpy)"
    )
    print(f"whole build_episode (numpy):   {r[:, 4].mean():8.1f} us/episode")


if __name__ == "__main__":
    main()
