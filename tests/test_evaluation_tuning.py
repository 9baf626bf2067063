"""pipeline.evaluation.tuning + stages/tune_baseline.py: the baseline's (k, gain) tuned on TRAINING
goals only, on the real rig with tiny budgets; the test episodes are garbage on disk
and a spy on the goal loader proves that none of them is read."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.core.config import ConfigError, from_mapping
from pipeline.dataset.episodes import episode_path
from pipeline.edges.cli import run_stage
from pipeline.evaluation import protocol
from pipeline.evaluation.config import EvaluationError
from pipeline.evaluation.servo import BaselineConfig, BaselineGrid
from pipeline.evaluation.tuning import apply_selection, point_name, read_selection, tune_baseline
from tests.evalfixtures import BOWS, TINY, arc, tiny_configs, write_goal_folder, write_params

TRAIN_IDS = tuple(range(10))


@pytest.fixture
def tracked(tmp_path: Path) -> Path:
    """Train episodes 0..9 end in the classes a paper sequence needs; the test episodes are garbage."""
    folder = write_goal_folder(tmp_path / "soft" / "tracked", train={k: arc(b) for k, b in zip(TRAIN_IDS, BOWS, strict=True)})
    for k in range(20, 30):
        episode_path(folder, k).write_bytes(b"a test goal: must never be read when tuning")
    return folder


@pytest.fixture
def read_ids(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Every episode id the goal loader reads."""
    seen: list[int] = []
    original = protocol.read_table

    def spy(path: Path, schema: Any) -> Any:
        seen.append(int(Path(path).stem.split("_")[1]))
        return original(path, schema)

    monkeypatch.setattr(protocol, "read_table", spy)
    return seen


GRID = BaselineGrid(k_per_m=(1.0, 10.0), gain=(0.5, 2.0))


@pytest.mark.slow
def test_tuning_evaluates_the_grid_on_selection_goals_only(tmp_path: Path, tracked: Path, read_ids: list[int]) -> None:
    """Without a split.val the selection goals are the training goals: no test episode is opened."""
    cfgs = tiny_configs(selection_protocols=["paper", "inversion"])
    cfg = BaselineConfig(tuning=GRID)
    selection = tune_baseline(cfg, "soft", tracked, cfgs, tmp_path / "points")
    assert read_ids and set(read_ids) <= set(TRAIN_IDS)  # not one test episode opened
    assert selection["goal_split"] == "train" and selection["selection_episodes"] == list(TRAIN_IDS)
    assert selection["grid"] == {"k_per_m": [1.0, 10.0], "gain": [0.5, 2.0]}
    assert [(p["k_per_m"], p["gain"]) for p in selection["points"]] == [(1.0, 0.5), (1.0, 2.0), (10.0, 0.5), (10.0, 2.0)]
    for p in selection["points"]:
        assert set(p["protocols"]) == {"paper", "inversion"} and p["n_goals"] == 16
        assert p["selection_rmse_m"] == pytest.approx(np.mean(list(p["protocols"].values())))
        written = json.loads((tmp_path / "points" / point_name(p["k_per_m"], p["gain"]) / "metrics.json").read_text())
        assert written["goal_split"] == "train" and written["baseline"]["k"] == p["k_per_m"]
        assert {g["episode"] for g in written["protocols"]["paper"]["goals"]} <= set(TRAIN_IDS)
    best = min(selection["points"], key=lambda p: p["selection_rmse_m"])
    assert selection["selected"] == {k: best[k] for k in ("k_per_m", "gain", "selection_rmse_m")}
    assert selection["baseline"]["k"] == best["k_per_m"] and selection["baseline"]["gain"] == best["gain"]
    assert len({p["selection_rmse_m"] for p in selection["points"]}) == 4  # the grid matters
    assert "wall_s" not in json.dumps(selection)  # a DVC output: a function of its inputs only

    tuned = apply_selection(cfg, selection)
    assert (tuned.k, tuned.gain, tuned.damping) == (best["k_per_m"], best["gain"], cfg.damping)


@pytest.mark.slow
def test_tuning_uses_the_validation_goals_where_there_are_some(tmp_path: Path, read_ids: list[int]) -> None:
    """With a split.val (ingest.n_val_episodes > 0) the grid is scored on the validation goals: the
    training episodes are garbage on disk too, and neither they nor the test ones are opened."""
    val_ids = tuple(range(40, 50))
    folder = write_goal_folder(
        tmp_path / "tracked", train={0: arc(0.01)}, val={k: arc(b) for k, b in zip(val_ids, BOWS, strict=True)}
    )
    for k in (0, *range(20, 30)):
        episode_path(folder, k).write_bytes(b"a train or test goal: must never be read when a val split exists")
    cfgs = tiny_configs(selection_protocols=["paper"])
    selection = tune_baseline(BaselineConfig(tuning=BaselineGrid(k_per_m=(1.0, 10.0), gain=(1.0,))), "soft", folder, cfgs)
    assert read_ids and set(read_ids) <= set(val_ids)
    assert selection["goal_split"] == "val" and selection["selection_episodes"] == list(val_ids)
    assert "on val goals" in selection["criterion"] and all(p["n_goals"] == 8 for p in selection["points"])
    path = tmp_path / "sel.json"
    path.write_text(json.dumps(selection))
    assert read_selection(path, "soft")["goal_split"] == "val"


def test_the_selection_split_is_val_only_where_the_folder_lists_validation_episodes(tmp_path: Path, tracked: Path) -> None:
    assert protocol.selection_split(tracked) == "train"
    with pytest.raises(EvaluationError, match=rf"{tracked / 'meta' / 'info.json'}: no usable split.val list"):
        protocol.load_goal_pool(tracked, 0.01, "val")
    folder = write_goal_folder(tmp_path / "with-val", val={40: arc(0.02)})
    assert protocol.selection_split(folder) == "val"
    assert [g.episode for g in protocol.load_goal_pool(folder, 0.01, "val")] == [40]
    (folder / "meta" / "info.json").write_text(json.dumps({"fps": 10}))
    with pytest.raises(EvaluationError, match=r"info.json: no split"):
        protocol.selection_split(folder)


@pytest.mark.slow
def test_select_stage_then_baseline_with_the_selection(
    tmp_path: Path, tracked: Path, read_ids: list[int], monkeypatch: pytest.MonkeyPatch
) -> None:
    from stages import baseline, tune_baseline

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    evaluate = {**TINY, "n_random_sequences": 0, "protocols": ["paper"], "selection_protocols": ["paper"]}
    params = write_params(tmp_path, {"evaluate": evaluate, "baseline": {"tuning": {"k_per_m": [1.0, 30.0], "gain": [1.0]}}})
    out = tmp_path / "reports" / "selection" / "soft.json"
    argv = ["--params", str(params), "--material", "soft", "--tracked", str(tracked), "--out", str(out)]
    assert run_stage(tune_baseline.main, argv) == 0
    assert set(read_ids) <= set(TRAIN_IDS)
    selection = json.loads(out.read_text())
    assert selection["material"] == "soft" and len(selection["points"]) == 2

    # The test evaluation runs the selected (k, gain) on the test goals (now readable ones).
    test_folder = write_goal_folder(tmp_path / "soft" / "clean")
    metrics_path = tmp_path / "reports" / "eval" / "sim" / "baseline-soft.json"
    argv = ["--params", str(params), "--material", "soft", "--tracked", str(test_folder), "--selection", str(out)]
    argv += ["--out", str(metrics_path), "--log-dir", str(tmp_path / "logs")]
    assert run_stage(baseline.main, argv) == 0
    m = json.loads(metrics_path.read_text())
    assert (m["baseline"]["k"], m["baseline"]["gain"]) == (selection["selected"]["k_per_m"], selection["selected"]["gain"])
    assert m["selection"]["selection_episodes"] == list(TRAIN_IDS) and m["goal_split"] == "test"
    assert m["selection"]["goal_split"] == "train"  # tuned on the training goals (no split.val here)


def test_selection_files_are_checked(tmp_path: Path) -> None:
    path = tmp_path / "sel.json"
    with pytest.raises(EvaluationError, match="baseline selection not found"):
        read_selection(path, "soft")
    good = {"material": "soft", "goal_split": "train", "selected": {"k_per_m": 10.0, "gain": 1.0}}
    for change, message in (
        ({"material": "elastic"}, "a selection for 'elastic', not 'soft'"),
        ({"goal_split": "test"}, "only train or val goals may tune"),
        ({"selected": {"k_per_m": 3.0}}, "no selected k_per_m and gain"),
    ):
        path.write_text(json.dumps({**good, **change}))
        with pytest.raises(EvaluationError, match=message):
            read_selection(path, "soft")
    path.write_text(json.dumps(good))
    assert read_selection(path, "soft")["selected"]["k_per_m"] == 10.0


def test_grid_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"baseline.tuning.k_per_m: must list at least one value"):
        from_mapping(BaselineConfig, {"tuning": {"k_per_m": []}}, "baseline")
    with pytest.raises(ConfigError, match=r"baseline.tuning.gain\[1\]: must be >= 0.0"):
        from_mapping(BaselineConfig, {"tuning": {"gain": [1.0, -2.0]}}, "baseline")
    with pytest.raises(ConfigError, match=r"baseline.tuning.gain: lists a value twice"):
        from_mapping(BaselineConfig, {"tuning": {"gain": [1.0, 1.0]}}, "baseline")
    assert BaselineGrid().points()[:2] == [(1.0, 0.5), (1.0, 1.0)] and len(BaselineGrid().points()) == 12
