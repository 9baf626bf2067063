"""Does ``replay`` reproduce every recorded goal? (prints figures; not a test)

``python benchmarks/replay_check.py [--material soft] [--episodes 40] [--work /tmp/replay_check]``

Runs the real stages in ``--work`` on this checkout's ``params.yaml`` with a short collection
(``--episodes``, no camera, tracked from the sim's ground truth): ``collect``, ``ingest``,
``track``, then ``baseline --policy replay`` on the ``from_source`` protocol with every test
episode as a goal, one rollout seed. Per goal it prints the source episode's mode and duration
(``collect.json``) and the replay's final RMSE to its goal, then how many are within
``--tol-mm`` (the issue's 2 mm); with ``--rollout-seeds K`` also each perturbed seed's mean and max. The rig is deterministic, so a miss is a recorded command the 2 Hz replay sends late
or a hold that ends after the source episode did (the soft rope creeps, docs/rig.md).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.tools.preset import deep_merge  # noqa: E402


def overrides(n_episodes: int, material: str, rollout_seeds: int) -> dict:
    n_test = n_episodes // 2
    return {
        "materials": [material],
        "collect": {"n_episodes": n_episodes, "camera": False, "progress": False},
        "ingest": {"n_test_episodes": n_test, "n_val_episodes": 0, "require_camera": False},
        "track": {"source": "ground_truth"},
        "evaluate": {
            "protocols": ["paper", "from_source"],
            "class_shortfall": "s_shape_stand_in",
            "n_from_source_goals": n_test,
            "rollout_seeds": rollout_seeds,
        },
    }


def run(cmd: list[str], cwd: Path, env: dict[str, str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--material", default="soft")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--work", type=Path, default=Path("/tmp/replay_check"))
    ap.add_argument("--tol-mm", type=float, default=2.0)
    ap.add_argument("--rollout-seeds", type=int, default=1, help="seeds > 0 perturb the start (evaluate.perturb_qvel)")
    args = ap.parse_args()
    m, work = args.material, args.work
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    params = deep_merge(yaml.safe_load((REPO / "params.yaml").read_text()), overrides(args.episodes, m, args.rollout_seeds))
    (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    env = dict(os.environ, PYTHONPATH=str(REPO), MUJOCO_GL=os.environ.get("MUJOCO_GL", "osmesa"))
    env.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{work / 'mlflow.db'}")
    py = sys.executable
    times = {
        "collect": run([py, "-m", "stages.collect", "--material", m, "--out", f"raw/sim/{m}"], work, env),
        "ingest": run(
            [py, "-m", "stages.ingest", "--material", m, "--source", f"raw/sim/{m}", "--out", f"processed/{m}"], work, env
        ),
        "track": run(
            [py, "-m", "stages.track", "--material", m, "--episodes", f"processed/{m}/episodes"]
            + ["--out", f"processed/{m}/tracked", "--metrics", f"processed/{m}/tracking_metrics.json"],
            work,
            env,
        ),
        "replay": run(
            [py, "-m", "stages.baseline", "--material", m, "--mode", "sim", "--tracked", f"processed/{m}/tracked"]
            + ["--raw", f"raw/sim/{m}", "--policy", "replay", "--out", "replay.json", "--log-dir", "logs"],
            work,
            env,
        ),
    }
    collect = json.loads((work / f"raw/sim/{m}/collect.json").read_text())
    episodes = {e["episode"]: e for e in collect["episodes"]}
    metrics = json.loads((work / "replay.json").read_text())
    goals = metrics["protocols"]["from_source"]["goals"]
    print(
        f"{m}: {args.episodes} episodes, {len(goals)} from_source goals; stage wall s: "
        + ", ".join(f"{k} {v:.0f}" for k, v in times.items())
    )
    errors = []
    for r in sorted({g["rollout_seed"] for g in goals if g["rollout_seed"] > 0}):
        e_r = 1000 * np.array([g["rmse_m"] for g in goals if g["rollout_seed"] == r])
        print(f"  rollout seed {r} (start perturbed): mean {e_r.mean():.3f} mm, max {e_r.max():.3f} mm")
    goals = [g for g in goals if g["rollout_seed"] == 0]
    for g in goals:
        e = episodes[g["episode"]]
        err = 1000 * g["rmse_m"]
        errors.append(err)
        print(f"  episode {g['episode']:4d} {e['mode']:9s} duration {e['duration_s']:5.2f} s  replay {err:6.3f} mm")
    errors_a = np.array(errors)
    ok = int(np.sum(errors_a <= args.tol_mm))
    print(
        f"replay final RMSE mm: mean {errors_a.mean():.3f} max {errors_a.max():.3f}; within {args.tol_mm} mm: {ok}/{len(errors_a)}"
    )
    return 0 if ok == len(errors_a) else 1


if __name__ == "__main__":
    raise SystemExit(main())
