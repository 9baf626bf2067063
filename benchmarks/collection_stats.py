"""Collection statistics of the default params, without rendering: episode length, mode counts,
inversion success, and the balanced classes of the test pool (the last 40 episodes' final
ground-truth shapes, classed as evaluation classes goals).

    python benchmarks/collection_stats.py --material soft --out /tmp/collect_soft

Physics and targets do not depend on rendering (``collect.camera``), so the pool's classes are the
default collection's, up to tracking error. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from pipeline.collect.collection import CollectConfig, collect
from pipeline.core.config import load_section
from pipeline.core.shape import chord_excursions, resample_polyline, shape_class
from pipeline.evaluation.config import EvaluateConfig
from pipeline.evaluation.scoring import _centreline_xy
from pipeline.ingest.config import IngestConfig
from pipeline.rawlog.contract import LogConfig, LogReader
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--material", default="soft")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--params", default="params.yaml")
    args = parser.parse_args()
    sim, rig, logs = (load_section(c, s, args.params) for c, s in ((SimConfig, "sim"), (RigConfig, "rig"), (LogConfig, "logs")))
    cc = replace(load_section(CollectConfig, "collect", args.params), camera=False, progress=False)
    ev = load_section(EvaluateConfig, "evaluate", args.params)
    n_test = load_section(IngestConfig, "ingest", args.params).n_test_episodes
    t0 = time.perf_counter()
    summary = collect(sim, rig, logs, cc, args.material, args.out)
    print(f"{args.material}: {cc.n_episodes} episodes in {time.perf_counter() - t0:.0f} s (no rendering)")
    print(f"episode duration (s): {summary['episode_duration_s']}")
    print(f"modes: {summary['mode_counts']}; inversion success {summary['inversion_success']}")
    classes: dict[str, int] = {}
    excursions = []
    for k in range(cc.n_episodes - n_test, cc.n_episodes):
        last = None
        for m in LogReader(args.out / f"episode_{k:06d}.mcap", logs.topics):
            if m.topic == logs.topics.ground_truth:
                last = m
        assert last is not None
        q = resample_polyline(_centreline_xy(last.msg), 18)
        c = shape_class(q, ev.straight_tol_m, ev.s_shape_ratio, ev.straight_sag_m)
        classes[c] = classes.get(c, 0) + 1
        excursions.append(max(chord_excursions(q)))
    print(f"test pool (last {n_test}) classes: {classes}; smallest largest excursion {min(excursions):.4f} m")


if __name__ == "__main__":
    main()
