"""Alpha selection: each candidate run scored on the selection goals, the lowest mean RMSE chosen."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.core.config import ConfigError, Params, to_dict
from pipeline.core.digests import json_digest
from pipeline.core.errors import DataError
from pipeline.core.files import atomic_write_json
from pipeline.train.groups import TrainGroupConfig
from pipeline.train.runs import NO_SELECTION, SELECTION_GOALS_FILE, RunSpec

log = logging.getLogger("pipeline.train")


def selection_source(goal_split: str) -> str:
    """``selection.json``'s ``source`` for an α chosen on ``goal_split`` goals: ``"val-goal evaluations"``..."""
    return f"{goal_split}-goal evaluations"


def read_selection_goals(model_dir: Path, config_digest: str, goal_split: str) -> dict[str, Any] | None:
    """A candidate's cached selection-goal metrics if they were computed with this evaluation config on this split."""
    try:
        data = json.loads((Path(model_dir) / SELECTION_GOALS_FILE).read_text())
    except (OSError, ValueError):
        return None
    usable = isinstance(data, dict) and data.get("config_digest") == config_digest and data.get("goal_split") == goal_split
    return data if usable else None


def choose_alpha(fixed: Sequence[RunSpec], scores: Mapping[str, float | None]) -> tuple[float, list[dict[str, Any]]]:
    """The α with the lowest mean selection-goal score over its seeds (ties: the smaller α), and every candidate."""
    by_alpha: dict[float, list[RunSpec]] = {}
    for r in fixed:
        by_alpha.setdefault(r.fixed_alpha, []).append(r)
    candidates: list[dict[str, Any]] = []
    for alpha in sorted(by_alpha):
        usable = {r.run: float(s) for r in by_alpha[alpha] if (s := scores.get(r.run)) is not None and math.isfinite(s)}
        candidates.append(
            {
                "alpha": alpha,
                "runs": sorted(r.run for r in by_alpha[alpha]),
                "selection_rmse_m_by_run": usable,
                "selection_rmse_m_mean": sum(usable.values()) / len(usable) if usable else None,
                "n_seeds_scored": len(usable),
            }
        )
    scored = [c for c in candidates if c["selection_rmse_m_mean"] is not None]
    if not scored:
        raise ConfigError("train group: no candidate run has a usable selection-goal RMSE; cannot select alpha")
    best = min(scored, key=lambda c: (c["selection_rmse_m_mean"], c["alpha"]))
    return float(best["alpha"]), candidates


def table_runs(fixed: Sequence[RunSpec], select: Sequence[RunSpec], alpha: float) -> list[str]:
    """Table I's runs: the fixed runs at ``alpha`` and the select runs, one per seed (first name wins), by seed."""
    kept: dict[int, str] = {}
    at_alpha = [r for r in fixed if not r.selects_alpha and math.isclose(r.fixed_alpha, alpha)]
    for r in sorted([*at_alpha, *select], key=lambda r: (r.seed, r.selects_alpha, r.run)):
        kept.setdefault(r.seed, r.run)
    return [kept[s] for s in sorted(kept)]


def selection_record(
    group: str,
    cfg: TrainGroupConfig,
    fixed: Sequence[RunSpec],
    select: Sequence[RunSpec],
    protocols: Sequence[str],
    choice: tuple[float, list[dict[str, Any]]] | None,
    selection_episodes: Sequence[int] = (),
    goal_split: str = "train",
) -> dict[str, Any]:
    """``selection.json``: the candidates' scores on the selection goals (``goal_split``: train, or val
    where the tracked folder has a validation split), the α chosen and Table I's runs (no wall times)."""
    strategy = (fixed or select)[0].strategy
    base = {"group": group, "material": cfg.material, "ratio": cfg.ratio, "strategy": strategy, "goal_split": goal_split}
    if choice is None:
        return {
            **base,
            "protocols": [],
            "candidates": [],
            "alpha": None,
            "source": NO_SELECTION,
            "runs": [],
            "selected_runs": [],
            "notes": [],
        }
    alpha, candidates = choice
    return {
        **base,
        "protocols": list(protocols),
        "selection_episodes": list(selection_episodes),
        "criterion": f"lowest mean over seeds of selection_rmse_m (mean RMSE over the protocols) on {goal_split} goals; ties: smaller alpha",
        "candidates": candidates,
        "alpha": alpha,
        "source": selection_source(goal_split),
        "runs": table_runs(fixed, select, alpha),
        "selected_runs": [r.run for r in select],
        "notes": [],
    }


def selection_configs(params: Params, tracked: Path | None) -> Any:
    """The evaluation sections the selection runs with, checked before any training starts."""
    from pipeline.evaluation.evaluate import EvaluationConfigs

    cfgs = EvaluationConfigs.from_params(params)  # params first: a bad value is reported before missing data
    if tracked is None:
        raise DataError("--tracked: the group has alpha: select runs; their selection needs the tracked folder's selection goals")
    if not (Path(tracked) / "meta" / "info.json").is_file():
        raise DataError(f"--tracked {tracked}: no meta/info.json (run the track stage)")
    return cfgs


def selection_goal_scores(
    params: Params, fixed: Sequence[RunSpec], out: Path, tracked: Path | None
) -> tuple[dict[str, float | None], list[int], tuple[str, ...], str]:
    """Every candidate's ``selection_rmse_m`` on the selection goals (training goals, or validation goals where the
    tracked folder has them; cached in its folder), the goal episodes, the protocols, the goal split."""
    from pipeline.evaluation.config import resolved_config
    from pipeline.evaluation.policies import read_model_info, trained_source
    from pipeline.evaluation.protocol import selection_split
    from pipeline.evaluation.tuning import score_on_selection_goals

    cfgs = selection_configs(params, tracked)
    assert tracked is not None  # selection_configs refuses None
    split = selection_split(Path(tracked))
    config_digest = json_digest(
        {**resolved_config(cfgs.evaluate), "sim": to_dict(cfgs.sim), "rig": to_dict(cfgs.rig), "logs": to_dict(cfgs.logs)}
    )
    scores: dict[str, float | None] = {}
    episodes: list[int] = []
    for spec in fixed:
        model_dir = out / spec.run
        cached = read_selection_goals(model_dir, config_digest, split)
        if cached is None:
            source = trained_source(spec.run, model_dir, spec.material, read_model_info(model_dir))
            score = score_on_selection_goals(source, Path(tracked), cfgs, split=split)
            cached = {
                "config_digest": config_digest,
                **{k: score[k] for k in ("goal_split", "selection_rmse_m", "protocols", "goal_episodes")},
            }
            atomic_write_json(model_dir / SELECTION_GOALS_FILE, cached)
        scores[spec.run] = cached["selection_rmse_m"]
        episodes = list(cached.get("goal_episodes") or episodes)
        log.info("%s: %s-goal RMSE %s", spec.run, split, cached["selection_rmse_m"])
    return scores, episodes, tuple(cfgs.evaluate.selection_protocols), split
