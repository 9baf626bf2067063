"""Per material and protocol, the non-learned policies of a run folder (reports/eval/sim/*.json):
mean [95% bootstrap CI over rollouts x goals] and the share of do-nothing's error removed, with
pipeline.report.stats (goals as columns in every protocol), and replay's from_source error per rollout seed.

    python benchmarks/reference_table.py <run folder>
"""

import json
import sys
from pathlib import Path

from pipeline.report.stats import cell_stats, goal_matrix, paired_difference

root = Path(sys.argv[1])
for material in ("soft", "elastic"):
    mats = {}
    for pol in ("do_nothing", "baseline", "end_pose_replay", "replay", "sim_planner"):
        path = root / "reports/eval/sim" / f"{pol}-{material}.json"
        if not path.exists():
            continue
        d = json.loads(path.read_text())
        for proto, entry in d["protocols"].items():
            rows = {}
            for g in entry["goals"]:
                rows.setdefault(f"r{g['rollout_seed']}", []).append((g["episode"], g["rmse_m"]))
            mats.setdefault(proto, {})[pol] = goal_matrix(rows)
    for proto, by in mats.items():
        nothing = by.get("do_nothing")
        for pol, x in by.items():
            c = cell_stats(x, 2000, 0)
            share = ""
            if nothing is not None and pol != "do_nothing":
                goals = [g for g in x.goals if g in nothing.goals]
                share = f" removes {100 * (1 - x.restrict(goals).values.mean() / nothing.restrict(goals).values.mean()):.0f}%"
            print(
                f"{material} {proto:12s} {pol:16s} {c['mean']:.4f} [{c['ci95'][0]:.4f}, {c['ci95'][1]:.4f}] ({c['n_seeds']} rollouts x {c['n_goals']} goals){share}"
            )
        if "sim_planner" in by and "baseline" in by:
            d = paired_difference(by["sim_planner"], by["baseline"], 2000, 0)
            print(f"{material} {proto:12s} planner - baseline {d['mean']:+.4f} [{d['ci95'][0]:+.4f}, {d['ci95'][1]:+.4f}]")
    for pol in ("replay",):
        path = root / "reports/eval/sim" / f"{pol}-{material}.json"
        if path.exists():
            g = [x for x in json.loads(path.read_text())["protocols"]["from_source"]["goals"]]
            r0 = [x["rmse_m"] for x in g if x["rollout_seed"] == 0]
            rr = [x["rmse_m"] for x in g if x["rollout_seed"] > 0]
            print(
                f"{material} replay from_source: seed 0 max {max(r0) * 1000:.2f} mm (mean {sum(r0) / len(r0) * 1000:.2f}); seeds > 0 max {max(rr) * 1000:.2f} mm"
            )
