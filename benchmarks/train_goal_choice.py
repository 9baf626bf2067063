"""What would selection on TRAINING goals have chosen in a run that selected on validation goals? (prints figures; not a test)

    python benchmarks/train_goal_choice.py --root <a finished default run> [--materials soft elastic] [--baseline]

The default holds out ``ingest.n_val_episodes`` validation episodes and chooses
α (``train@<material>-<ratio>``) and the baseline's (k, gain) (``baseline@<material>``)
on their goals (``goal_split: val``). This asks what the old rule, selection on
the goals of the training episodes, would have chosen in the same run: each
train group's numeric-α candidates (the runs its ``selection.json`` lists) are
scored on the training goals with the same function and protocols every
selection uses (:func:`pipeline.evaluation.tuning.score_on_selection_goals`);
with ``--baseline`` the ``baseline.tuning`` grid is tuned on them too
(:func:`~pipeline.evaluation.tuning.tune_baseline`). The training goals are
reached through a view of the tracked folder without ``split.val`` (episode
files linked), so nothing in the run is changed and no test goal is read.

Prints, per group, each α's validation score (from ``selection.json``) and
training-goal score, and both choices; per material, both baseline choices.
A diagnostic for docs/results.md: nothing here sets a parameter.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.core.config import ConfigError, Params  # noqa: E402
from pipeline.dataset.episodes import read_info  # noqa: E402
from pipeline.evaluation.evaluate import EvaluationConfigs  # noqa: E402
from pipeline.evaluation.policies import read_model_info, trained_source  # noqa: E402
from pipeline.evaluation.servo import BaselineConfig  # noqa: E402
from pipeline.evaluation.tuning import score_on_selection_goals, tune_baseline  # noqa: E402
from pipeline.train.runs import SELECTION_FILE  # noqa: E402


def training_goal_view(tracked: Path, out: Path) -> Path:
    """``tracked`` without its ``split.val``: the selection falls back to ``split.train`` (episode files linked)."""
    info = read_info(tracked)
    if not info["split"].get("val"):
        raise ConfigError(f"{tracked}: no split.val; this run already selected on training goals")
    (out / "meta").mkdir(parents=True)
    split = {k: v for k, v in info["split"].items() if k != "val"}
    (out / "meta" / "info.json").write_text(json.dumps({**info, "split": split}))
    for path in tracked.rglob("episode_*.parquet"):
        link = out / path.relative_to(tracked)
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(path.resolve())
    return out


def alpha_choices(root: Path, group_dir: Path, view: Path, cfgs: EvaluationConfigs, material: str) -> dict[str, Any]:
    selection = json.loads((group_dir / SELECTION_FILE).read_text())
    rows = []
    for cand in selection["candidates"]:
        scores = []
        for run in cand["runs"]:
            model = group_dir / run
            score = score_on_selection_goals(trained_source(run, model, material, read_model_info(model)), view, cfgs)
            scores.append(score["selection_rmse_m"])
        rows.append({"alpha": cand["alpha"], "val": cand["selection_rmse_m_mean"], "train": sum(scores) / len(scores)})
    return {"recorded": selection["alpha"], "goal_split": selection["goal_split"], "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--root", type=Path, required=True, help="a finished run's repo folder (params.yaml, processed/, reports/)"
    )
    parser.add_argument("--materials", nargs="+", default=["soft", "elastic"])
    parser.add_argument("--ratio", type=int, default=8, help="the train group <material>-<ratio> whose alpha is compared")
    parser.add_argument("--baseline", action="store_true", help="also tune the baseline grid on training goals")
    args = parser.parse_args()
    params = Params.read(args.root / "params.yaml")
    cfgs = EvaluationConfigs.from_params(params)
    with tempfile.TemporaryDirectory(prefix="train-goal-view-") as tmp:
        for material in args.materials:
            view = training_goal_view(args.root / "processed" / material / "tracked", Path(tmp) / material)
            group = f"{material}-{args.ratio}"
            got = alpha_choices(args.root, args.root / "processed" / "models" / group, view, cfgs, material)
            print(f"\n{group}: alpha recorded {got['recorded']:g} (on {got['goal_split']} goals)")
            print("| alpha | val-goal RMSE (selection.json) | training-goal RMSE |")
            print("|---|---|---|")
            for r in got["rows"]:
                print(f"| {r['alpha']:g} | {r['val']:.4f} | {r['train']:.4f} |")
            best = min(got["rows"], key=lambda r: (r["train"], r["alpha"]))
            print(f"training goals would choose alpha {best['alpha']:g}")
            if args.baseline:
                recorded = json.loads((args.root / "reports" / "selection" / f"{material}.json").read_text())
                tuned = tune_baseline(params.section(BaselineConfig, "baseline"), material, view, cfgs)
                print(
                    f"baseline-{material}: recorded k {recorded['selected']['k_per_m']:g} gain {recorded['selected']['gain']:g} "
                    f"(on {recorded['goal_split']} goals); training goals: k {tuned['selected']['k_per_m']:g} "
                    f"gain {tuned['selected']['gain']:g} (RMSE {tuned['selected']['selection_rmse_m']:.4f})"
                )


if __name__ == "__main__":
    main()
