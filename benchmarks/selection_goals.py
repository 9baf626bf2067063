"""Does choosing α on training goals pick what the test goals would? Training vs held-out validation goals
(prints figures; not a test).

    # in a copy of the repo: the data_curve profile with 170 episodes (130 train + 40 test), no camera
    python -m pipeline.tools.preset data_curve --in-place      # then set collect.n_episodes: 170
    dvc repro track@soft
    python benchmarks/selection_goals.py --root <copy> --n-train 90 --alphas 0.1 0.3 1 2.5 --seeds 0

Before ``ingest.n_val_episodes`` the default pipeline chose α on the goals of
its own training episodes (``split.train``, ``evaluate.selection_protocols``;
it now chooses on validation goals); the default run of that time chose soft
α = 2.5, the best on training goals and the worst on test goals. The question here is whether that is selection on seen
goals (then goals of held-out *validation* episodes, which no run trains on,
would rank the α values as the test goals do) or noise.

The tracked folder's ``split.train`` is cut in collection order: the first
``--n-train`` episodes are the training episodes (the ``ratio``x dataset is
built from them alone, ``augment`` section as in params.yaml), the rest are
validation episodes; ``split.test`` stays the test pool. Every (α, seed) run
trains with the stacked trainer (the ``train`` section: steps, batch,
network, precision) and is evaluated in the sim with the selection protocols
on three goal sets: its training goals, the validation goals and the test
goals (each through a view folder whose ``split.test`` is that set, so the
three are evaluated alike). Prints each α's score per set (the mean over the
protocols of the mean RMSE: ``selection_rmse_m``), the α each set would
choose, the test score of that choice and the rank correlation of each set's
ranking with the test goals'. Models, views and logs go to ``--work``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from data_curve import evaluate, first_train_episodes, read_setup, train_and_export  # noqa: E402

from pipeline.dataset.episodes import episode_path, read_info  # noqa: E402
from pipeline.dataset.relabel import AugmentConfig, augment_tracked, read_tracked  # noqa: E402
from pipeline.evaluation.policies import trained_source  # noqa: E402
from pipeline.report.inputs import Evaluation  # noqa: E402
from pipeline.train.runs import RunSpec  # noqa: E402

SETS = ("train", "val", "test")


def goal_view(tracked_dir: Path, goal_ids: list[int], out: Path) -> Path:
    """A folder whose ``split.test`` is ``goal_ids`` (episode files linked, metadata otherwise as ``tracked_dir``'s)."""
    info = read_info(tracked_dir)
    (out / "meta").mkdir(parents=True, exist_ok=True)
    (out / "meta" / "info.json").write_text(json.dumps({**info, "split": {"train": [], "test": list(goal_ids)}}))
    for k in goal_ids:
        link = episode_path(out, k)
        if not link.exists():
            link.symlink_to(episode_path(tracked_dir, k).resolve())
    return out


def score(ev: Evaluation) -> float:
    """``selection_rmse_m``: the mean over the protocols of their mean RMSE."""
    return float(np.mean([np.mean([g.rmse_m for g in goals]) for goals in ev.protocols.values()]))


def spearman(a: list[float], b: list[float]) -> float:
    if len(a) < 2:
        return float("nan")  # one candidate: no ranking
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("."), help="the run (its params.yaml and processed/)")
    parser.add_argument("--material", default="soft")
    parser.add_argument("--n-train", type=int, default=90, help="training episodes; the rest of split.train validates")
    parser.add_argument("--ratio", type=float, default=8.0)
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.1, 0.3, 1.0, 2.5])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--steps", type=int, default=None, help="default: train.td3plusbc.n_steps")
    parser.add_argument("--work", type=Path, default=None)
    args = parser.parse_args()
    params, cfg, workspace, cfgs = read_setup(args.root, args.steps, None)  # the selection protocols
    protocols = cfgs.evaluate.protocols
    tracked_dir = args.root / "processed" / args.material / "tracked"
    tracked = read_tracked(tracked_dir)
    if len(tracked.train_ids) <= args.n_train:
        raise SystemExit(
            f"{tracked_dir}: {len(tracked.train_ids)} training episodes leave none to validate at --n-train {args.n_train}"
        )
    work = args.work or Path(tempfile.mkdtemp(prefix="selection-goals-"))
    ids = {
        "train": list(tracked.train_ids[: args.n_train]),
        "val": list(tracked.train_ids[args.n_train :]),
        "test": list(tracked.test_ids),
    }
    views = {
        "train": goal_view(tracked_dir, ids["train"], work / "view-train"),
        "val": goal_view(tracked_dir, ids["val"], work / "view-val"),
        "test": tracked_dir,
    }
    print(f"{tracked_dir}: {len(ids['train'])} training, {len(ids['val'])} validation, {len(ids['test'])} test episodes; "
          f"protocols {', '.join(protocols)}; work in {work}", flush=True)  # fmt: skip

    t0 = time.perf_counter()
    dataset = augment_tracked(first_train_episodes(tracked, args.n_train), args.ratio, params.section(AugmentConfig, "augment"))
    specs = [
        RunSpec(f"{args.material}-a{a:g}-s{s}".replace(".", "p"), args.material, args.ratio, a, s)
        for a in args.alphas
        for s in args.seeds
    ]
    t_data = time.perf_counter() - t0
    models, t_train = train_and_export(dataset, specs, cfg, workspace, work / "models")
    scores: dict[str, dict[str, float]] = {}  # run -> set -> score
    t1 = time.perf_counter()
    for spec in specs:
        source = trained_source(spec.run, models[spec.run], args.material, {})
        scores[spec.run] = {
            name: score(evaluate(source, views[name], work / f"eval-{name}", cfgs, args.material)) for name in SETS
        }
        print(f"  {spec.run}: " + "  ".join(f"{n} {scores[spec.run][n]:.4f}" for n in SETS), flush=True)
    t_eval = time.perf_counter() - t1

    print(f"\n{args.material} {args.ratio:g}x, {dataset.n_episodes} relabelled episodes from {args.n_train} training episodes; "
          f"dataset {t_data:.0f} s, {len(specs)} runs x {cfg.td3plusbc.n_steps} steps ({cfg.execution.precision}) {t_train:.0f} s, "
          f"evaluations {t_eval:.0f} s")  # fmt: skip
    print("selection_rmse_m (m), mean over seeds " + str(args.seeds))
    by_alpha = {a: {n: float(np.mean([scores[s.run][n] for s in specs if s.alpha == a])) for n in SETS} for a in args.alphas}
    print(f"{'alpha':>6} " + " ".join(f"{n:>8}" for n in SETS))
    for a, row in by_alpha.items():
        print(f"{a:6g} " + " ".join(f"{row[n]:8.4f}" for n in SETS))
    test = [by_alpha[a]["test"] for a in args.alphas]
    best_test = min(test)
    for n in SETS:
        chosen = min(args.alphas, key=lambda a, n=n: by_alpha[a][n])
        rho = spearman([by_alpha[a][n] for a in args.alphas], test)
        print(f"chosen on {n:>5} goals: alpha {chosen:g}, test score {by_alpha[chosen]['test']:.4f} "
              f"(best on test {best_test:.4f}); rank correlation with test {rho:+.2f}")  # fmt: skip
    print(json.dumps({"work": str(work), "scores": scores}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
