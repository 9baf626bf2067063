"""Tuning the baseline on selection goals only: never on a test goal (issue 10, "fair tuning").

Berenson's servo has two knobs that matter (:mod:`pipeline.evaluation.servo`): the
rigidity constant ``k`` (per metre) and the servo ``gain``. The paper sets
k = 1 "after a non-exhaustive tuning" without saying on which goals; here
every point of the documented grid ``baseline.tuning`` (k in {1, 3, 10, 30}
/m x gain in {0.5, 1, 2} by default) is evaluated in the sim on the
**selection goals**: the training goals (``split.train`` of the tracked
folder, ``goal_split="train"``), or, where the folder has a validation split
(``ingest.n_val_episodes`` > 0), the held-out validation goals
(``split.val``, ``goal_split="val"``; see
:func:`~pipeline.evaluation.protocol.selection_split`), with
the protocols ``evaluate.selection_protocols`` (paper and inversion by
default: 16 goal windows, ~10 s of CPU per point). The point with the
lowest ``selection_rmse_m`` (the mean over those protocols of their mean
RMSE) is selected; a tie goes to the earlier grid point. The test
evaluation (``stages/baseline.py --selection``) then runs the selected
(k, gain) on the test goals.

Input: a tracked folder (only its ``meta/info.json`` and its selection
episodes are read, through :func:`~pipeline.evaluation.protocol.load_goal_pool`),
the ``baseline`` section and the evaluation sections. Output
(:func:`tune_baseline`, written by the stage as
``reports/selection/<material>.json``): the grid, every point's selection-goal
RMSE per protocol, the selection goals' split and episodes (``goal_split``,
``selection_episodes``), the choice and the resolved config; a pure function of
its inputs (no wall times), so DVC sees an unchanged file as unchanged.
:func:`apply_selection` reads such a file back into a
:class:`~pipeline.evaluation.servo.BaselineConfig`.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pipeline.core.config import to_dict
from pipeline.evaluation.config import SELECTION_SPLITS, EvaluationError, resolved_config
from pipeline.evaluation.evaluate import EvaluationConfigs, EvaluationPaths, evaluate_policy
from pipeline.evaluation.policies import baseline_source
from pipeline.evaluation.protocol import selection_split
from pipeline.evaluation.servo import BaselineConfig

SELECTION_MODE = "sim"  # tuning observes the simulator's state: no tracker in the loop

Evaluate = Callable[..., dict[str, Any]]  # evaluate_policy's signature


def score_on_selection_goals(
    source: Any,
    tracked: Path,
    cfgs: EvaluationConfigs,
    work_dir: Path | None = None,
    evaluate: Evaluate | None = None,
    split: str | None = None,
) -> dict[str, Any]:
    """One candidate (a baseline grid point or a trained α run) scored on the selection goals (training
    goals, or validation goals where the tracked folder has them: :func:`selection_split`), as every
    selection scores them: ``goal_split``, ``selection_rmse_m``, each protocol's mean RMSE and goal
    count, the goal episodes.

    The evaluation's logs and metrics go to ``work_dir`` (a temporary folder, removed afterwards, when None);
    ``evaluate`` defaults to :func:`~pipeline.evaluation.evaluate.evaluate_policy`, looked up at the call;
    ``split``, the folder's :func:`selection_split`, read from it when None (a caller scoring many
    candidates reads it once and passes it)."""
    if evaluate is None:
        from pipeline.evaluation import evaluate as evaluation

        evaluate = evaluation.evaluate_policy
    split = split or selection_split(Path(tracked))
    with tempfile.TemporaryDirectory(prefix=f"{split}-goals-") as scratch:
        root = Path(work_dir) if work_dir is not None else Path(scratch)
        paths = EvaluationPaths(Path(tracked), root / "metrics.json", None, root / "logs")
        metrics = evaluate(source, SELECTION_MODE, paths, cfgs, goal_split=split)
    protocols = metrics.get("protocols") or {}
    return {
        "goal_split": split,
        "selection_rmse_m": metrics.get("selection_rmse_m"),
        "protocols": {p: v.get("mean") for p, v in protocols.items()},
        "n_goals": sum(v.get("n_goals", 0) for v in protocols.values()),
        "goal_episodes": list(metrics.get("goal_episodes", [])),
    }


def point_name(k: float, gain: float) -> str:
    """``k10-g0p5``: a grid point as a file name."""
    return f"k{k:g}-g{gain:g}".replace(".", "p")


def tune_baseline(
    cfg: BaselineConfig,
    material: str,
    tracked: Path,
    cfgs: EvaluationConfigs,
    work_dir: Path | None = None,
    evaluate: Evaluate = evaluate_policy,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Evaluate every grid point on the selection goals and select the lowest mean RMSE.

    Each point's logs and metrics go under ``work_dir/<point>/`` (a
    temporary folder, removed afterwards, when ``work_dir`` is None)."""
    points: list[dict[str, Any]] = []
    episodes: list[int] = []
    split = selection_split(Path(tracked))
    for k, gain in cfg.tuning.points():
        name = point_name(k, gain)
        source = baseline_source(cfg.with_gains(k, gain), cfgs.evaluate.policy_rate_hz, material)
        points_dir = None if work_dir is None else Path(work_dir) / name
        score = score_on_selection_goals(source, tracked, cfgs, points_dir, evaluate, split)
        episodes = score["goal_episodes"]
        points.append(
            {
                "k_per_m": k,
                "gain": gain,
                "selection_rmse_m": score["selection_rmse_m"],
                "protocols": score["protocols"],
                "n_goals": score["n_goals"],
            }
        )
        if progress is not None:
            progress(f"{name}: {split}-goal RMSE {score['selection_rmse_m']:.4f} m")
    usable = [p for p in points if p["selection_rmse_m"] is not None]
    if not usable:
        raise EvaluationError(f"baseline tuning ({material}): no grid point has a {split}-goal RMSE")
    best = min(usable, key=lambda p: p["selection_rmse_m"])  # min keeps the first of equal scores
    return {
        "material": material,
        "mode": SELECTION_MODE,
        "goal_split": split,
        "selection_episodes": episodes,
        "protocols": list(cfgs.evaluate.selection_protocols),
        "criterion": f"lowest selection_rmse_m: mean over the protocols of their mean RMSE on {split} goals",
        "grid": {"k_per_m": list(cfg.tuning.k_per_m), "gain": list(cfg.tuning.gain)},
        "points": points,
        "selected": {"k_per_m": best["k_per_m"], "gain": best["gain"], "selection_rmse_m": best["selection_rmse_m"]},
        "baseline": to_dict(cfg.with_gains(best["k_per_m"], best["gain"])),
        "config": resolved_config(cfgs.evaluate),
    }


def read_selection(path: Path, material: str) -> dict[str, Any]:
    """A selection file of :func:`tune_baseline` for ``material``; EvaluationError names the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise EvaluationError(f"{path}: baseline selection not found (run stages/tune_baseline.py first)") from exc
    except (OSError, ValueError) as exc:
        raise EvaluationError(f"{path}: unreadable baseline selection ({exc})") from exc
    selected = data.get("selected") if isinstance(data, Mapping) else None
    if not isinstance(selected, Mapping) or not {"k_per_m", "gain"} <= set(selected):
        raise EvaluationError(f"{path}: no selected k_per_m and gain")
    if data.get("material") != material:
        raise EvaluationError(f"{path}: a selection for {data.get('material')!r}, not {material!r}")
    if data.get("goal_split") not in SELECTION_SPLITS:
        raise EvaluationError(f"{path}: selected on {data.get('goal_split')!r} goals; only train or val goals may tune")
    return dict(data)


def apply_selection(cfg: BaselineConfig, selection: Mapping[str, Any]) -> BaselineConfig:
    """``cfg`` with the selection's (k, gain)."""
    chosen = selection["selected"]
    return cfg.with_gains(float(chosen["k_per_m"]), float(chosen["gain"]))
