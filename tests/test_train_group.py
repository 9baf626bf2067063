"""pipeline.train.groups + stages/train.py: a train group's runs on one dataset, the alpha its
``select`` runs take, chosen on selection goals (training goals here, validation goals where the
tracked folder has a split.val), and the incremental model folder.

Real components throughout: a tiny goal-relabelled dataset, real d3rlpy and
stacked training at a tiny budget, real sim evaluations of the candidates on
a tiny tracked folder whose TEST episodes are garbage or missing on disk."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from _numerics import assert_same_or_close, blas_matches_linear

from pipeline.core.config import ConfigError, Params
from pipeline.dataset.episodes import episode_path
from pipeline.edges.cli import run_stage
from pipeline.evaluation import protocol
from pipeline.evaluation.config import EvaluationError
from pipeline.train.config import TD3PlusBCHyperparams
from pipeline.train.export import load_policy
from pipeline.train.groups import TrainGroupConfig, group_runs, load_groups, remove_strays, resolve, reusable
from pipeline.train.runs import (
    NO_SELECTION,
    RETIRED_RUN_FILES,
    SELECT,
    SELECTION_FILE,
    SELECTION_GOALS_FILE,
    TABLE_RUNS_FILE,
    WEIGHTS_FILE,
    Alpha,
    RunSpec,
)
from pipeline.train.selection import choose_alpha, selection_record, selection_source, table_runs
from stages import train as train_stage
from tests.evalfixtures import BOWS, TEST_IDS, TINY, arc, write_goal_folder

REPO = Path(__file__).resolve().parents[1]
TRAIN_IDS = tuple(range(10))  # the selection's goal episodes: the classes a paper sequence needs
GROUP = "soft-2"
LOW, HIGH, SEL = "soft-2x-a1p0-s0", "soft-2x-a3p0-s0", "soft-2x-sel-s1"


def run_entry(alpha: float | str, seed: int = 0, study: str = "unit_group") -> dict[str, Any]:
    return {"study": study, "material": "soft", "ratio": 2, "alpha": alpha, "seed": seed, "strategy": "intra"}


GROUP_RUNS = {LOW: run_entry(1.0), HIGH: run_entry(3.0), SEL: run_entry("select", seed=1)}


# --------------------------------------------------------------------------- unit: the group's rules


def spec(run: str, alpha: Alpha, seed: int, material: str = "soft", ratio: float = 8) -> RunSpec:
    return RunSpec(run=run, material=material, ratio=ratio, alpha=alpha, seed=seed)


def params_of(groups: Any, experiments: dict[str, Any] | None = None) -> Params:
    data: dict[str, Any] = {"materials": ["soft", "elastic"], "experiments": experiments or {}}
    if groups is not None:
        data["train_groups"] = groups
    return Params(data)


SOFT8 = {"soft-8": {"material": "soft", "ratio": 8}}


def soft8(alpha: float | str, seed: int = 0) -> dict[str, Any]:
    return {"material": "soft", "ratio": 8, "alpha": alpha, "seed": seed}


def test_load_groups_keys_are_their_dataset_names() -> None:
    groups = load_groups(params_of({**SOFT8, "elastic-1": {"material": "elastic", "ratio": 1}}))
    assert groups == {"soft-8": TrainGroupConfig("soft", 8), "elastic-1": TrainGroupConfig("elastic", 1)}
    assert groups["soft-8"].name == "soft-8"
    for raw, message in (
        (None, r"^train_groups: missing section"),
        ({}, r"^train_groups: must map group names"),
        ({"soft8": {"material": "soft", "ratio": 8}}, r"^train_groups\.soft8: must be named after its dataset, 'soft-8'"),
        ({"soft-8": {"material": "elastic", "ratio": 8}}, r"^train_groups\.soft-8: must be named after its dataset, 'elastic-8'"),
        ({"soft-8": {"material": "soft", "ratio": 4}}, r"^train_groups\.soft-8: must be named after its dataset, 'soft-4'"),
        ({"soft-8": "soft"}, r"^train_groups\.soft-8: expected a mapping"),
        ({"soft-8": {"material": "steel", "ratio": 8}}, r"^train_groups\.soft-8\.material"),
        ({"soft-8": {"material": "soft", "ratio": 0.5}}, r"^train_groups\.soft-8\.ratio"),
        ({"soft-8": {"material": "soft", "ratio": 8, "alpha": 1.0}}, r"^train_groups\.soft-8\.alpha"),
        ({"../x": {"material": "soft", "ratio": 8}}, r"^train_groups\.\.\./x"),
    ):
        with pytest.raises(ConfigError, match=message):
            load_groups(params_of(raw))


def test_group_runs_splits_fixed_and_select_runs() -> None:
    experiments = {
        "b": soft8(2.5),
        "a": soft8(1.0),
        "s2": soft8("select", 2),
        "s1": soft8("select", 1),
        "e": {"material": "elastic", "ratio": 8, "alpha": 3.0, "seed": 0},
    }
    params = params_of({**SOFT8, "elastic-8": {"material": "elastic", "ratio": 8}}, experiments)
    fixed, select = group_runs(params, "soft-8")
    assert [r.run for r in fixed] == ["a", "b"] and [r.alpha for r in fixed] == [1.0, 2.5]
    assert [r.run for r in select] == ["s1", "s2"] and all(r.selects_alpha and r.alpha == SELECT for r in select)
    assert [r.fixed_alpha for r in fixed] == [1.0, 2.5] and resolve(select[0], 2.0).fixed_alpha == 2.0
    with pytest.raises(ValueError, match="'select' must be resolved"):
        select[0].fixed_alpha  # noqa: B018 (the property raises)
    assert select[0].params()["alpha"] == SELECT  # MLflow's param, as in params.yaml
    assert [r.run for r in group_runs(params, "elastic-8")[0]] == ["e"] and group_runs(params, "elastic-8")[1] == []


def test_group_runs_refusals_name_the_key() -> None:
    for experiments, group, message in (
        # A run whose dataset no group trains: refused from any group, naming the run.
        (
            {"a": soft8(1.0), "lost": {**soft8(1.0), "ratio": 4}},
            "soft-8",
            r"^experiments\.lost: its dataset 'soft-4' has no train group",
        ),
        ({"s1": soft8("select", 1)}, "soft-8", r"^experiments\.s1\.alpha: 'select' needs runs with a numeric alpha"),
        (
            {"a": soft8(1.0), "s1": soft8("select", 1), "t1": soft8("select", 1)},
            "soft-8",
            r"^experiments\.s1\.seed: .*repeat a seed: \[1, 1\]",
        ),
        ({"a": soft8(1.0)}, "soft-4", r"^--group: 'soft-4' is not in train_groups \(known: soft-8\)"),
        ({"a": soft8(None)}, "soft-8", r"^experiments\.a\.alpha: must be a number > 0 or 'select', got null"),
        ({"a": soft8(0.0)}, "soft-8", r"^experiments\.a\.alpha"),
        ({"a": soft8("best")}, "soft-8", r"^experiments\.a\.alpha: must be a number > 0 or 'select', got 'best'"),
    ):
        with pytest.raises(ConfigError, match=message):
            group_runs(params_of(SOFT8, experiments), group)
    empty = params_of({**SOFT8, "soft-4": {"material": "soft", "ratio": 4}}, {"a": soft8(1.0)})
    with pytest.raises(ConfigError, match=r"^train_groups\.soft-4: no experiments run trains on this dataset"):
        group_runs(empty, "soft-4")


FIXED = [spec("a1-s0", 1.0, 0), spec("a1-s1", 1.0, 1), spec("a2-s0", 2.0, 0), spec("a2-s1", 2.0, 1), spec("a3-s0", 3.0, 0)]


def test_choose_alpha_takes_the_lowest_mean_over_seeds() -> None:
    # a1 has the single best seed, a2 the best mean.
    scores = {"a1-s0": 0.1, "a1-s1": 0.5, "a2-s0": 0.25, "a2-s1": 0.26, "a3-s0": 0.4}
    alpha, candidates = choose_alpha(FIXED, scores)
    assert alpha == 2.0
    assert [c["alpha"] for c in candidates] == [1.0, 2.0, 3.0]
    assert candidates[0]["runs"] == ["a1-s0", "a1-s1"] and candidates[0]["selection_rmse_m_mean"] == pytest.approx(0.3)
    assert candidates[1]["selection_rmse_m_by_run"] == {"a2-s0": 0.25, "a2-s1": 0.26} and candidates[1]["n_seeds_scored"] == 2


def test_choose_alpha_ties_go_to_the_smaller_alpha() -> None:
    fixed = [spec("a3", 3.0, 0), spec("a1", 1.0, 0), spec("a2", 2.0, 0)]
    assert choose_alpha(fixed, {"a3": 0.25, "a1": 0.5, "a2": 0.25})[0] == 2.0
    assert choose_alpha(fixed, {"a3": 0.25, "a1": 0.25, "a2": 0.25})[0] == 1.0


def test_choose_alpha_ignores_missing_and_nan_scores() -> None:
    # a1's only good seed is s1 (0.3 alone); a2's scores are all unusable; a3 is worse than 0.3.
    scores = {"a1-s0": float("nan"), "a1-s1": 0.3, "a2-s0": None, "a3-s0": 0.35}  # a2-s1 not scored at all
    alpha, candidates = choose_alpha(FIXED, scores)
    assert alpha == 1.0
    by_alpha = {c["alpha"]: c for c in candidates}
    assert by_alpha[1.0]["selection_rmse_m_by_run"] == {"a1-s1": 0.3} and by_alpha[1.0]["n_seeds_scored"] == 1
    assert by_alpha[2.0]["selection_rmse_m_mean"] is None and by_alpha[2.0]["n_seeds_scored"] == 0
    assert choose_alpha(FIXED, {**scores, "a2-s1": float("inf"), "a3-s0": 0.2})[0] == 3.0
    for unusable in ({}, {r.run: None for r in FIXED}, {r.run: math.nan for r in FIXED}):
        with pytest.raises(ConfigError, match="no candidate run has a usable selection-goal RMSE"):
            choose_alpha(FIXED, unusable)


def test_table_runs_one_per_seed() -> None:
    select = [spec("sel-s2", SELECT, 2), spec("sel-s1", SELECT, 1), spec("sel-s0", SELECT, 0)]
    # Seeds 0 and 1 have a fixed run at the chosen alpha: those win; sel-s2 fills seed 2; other alphas never count.
    assert table_runs(FIXED, select, 2.0) == ["a2-s0", "a2-s1", "sel-s2"]
    assert table_runs(FIXED, select, 3.0) == ["a3-s0", "sel-s1", "sel-s2"]
    assert table_runs(FIXED, [], 1.0) == ["a1-s0", "a1-s1"]
    assert table_runs([spec("x", 0.1 + 0.2, 4)], select[:1], 0.3) == ["sel-s2", "x"]  # alpha compared with isclose
    # Two runs on one seed: one row (fixed before select, then by name).
    twins = [spec("b-s0", 2.0, 0), spec("a-s0", 2.0, 0)]
    assert table_runs(twins, [spec("s-s0", SELECT, 0)], 2.0) == ["a-s0"]


def test_selection_record_with_and_without_select_runs() -> None:
    cfg = TrainGroupConfig("soft", 8)
    select = [spec("sel-s1", SELECT, 1)]
    choice = choose_alpha(FIXED, {"a1-s0": 0.3, "a2-s0": 0.2, "a2-s1": 0.2})
    record = selection_record("soft-8", cfg, FIXED, select, ("paper", "inversion"), choice, [0, 1, 2])
    assert record["alpha"] == 2.0 and record["source"] == selection_source("train") and record["goal_split"] == "train"
    assert record["runs"] == ["a2-s0", "a2-s1"] and record["selected_runs"] == ["sel-s1"]
    assert record["protocols"] == ["paper", "inversion"] and record["selection_episodes"] == [0, 1, 2]
    assert record["candidates"] == choice[1] and (record["material"], record["ratio"]) == ("soft", 8)
    assert "wall" not in json.dumps(record)  # a DVC output: a function of its inputs only
    none = selection_record("soft-8", cfg, FIXED, [], (), None)
    assert (none["alpha"], none["source"], none["runs"], none["candidates"]) == (None, NO_SELECTION, [], [])
    on_val = selection_record("soft-8", cfg, FIXED, select, ("paper",), choice, [7, 8], goal_split="val")
    assert (on_val["goal_split"], on_val["source"], on_val["alpha"]) == ("val", "val-goal evaluations", 2.0)
    assert "on val goals" in on_val["criterion"] and on_val["selection_episodes"] == [7, 8]


def test_reusable_and_remove_strays(tmp_path: Path) -> None:
    model = tmp_path / "g" / "run"
    assert not reusable(model, "abc")
    model.mkdir(parents=True)
    (model / "config.json").write_text(json.dumps({"fingerprint": "abc"}))
    assert not reusable(model, "abc")  # no policy.pt: an unfinished export
    (model / "policy.pt").write_bytes(b"x")
    assert not reusable(model, "abc")  # no weights file: exported before it existed, retrained
    (model / WEIGHTS_FILE).write_bytes(b"x")
    assert reusable(model, "abc") and not reusable(model, "abd")
    (model / "config.json").write_text("{")
    assert not reusable(model, "abc")
    for name in ("old", ".run.staging.1.x"):
        (tmp_path / "g" / name).mkdir()
    (tmp_path / "g" / SELECTION_FILE).write_text("{}")
    for name in (*RETIRED_RUN_FILES, SELECTION_GOALS_FILE):  # an older version's selection-goal cache goes
        (model / name).write_text("{}")
    assert remove_strays(tmp_path / "g", ["run"]) == ["old"]
    assert sorted(p.name for p in (tmp_path / "g").iterdir()) == [".run.staging.1.x", "run", SELECTION_FILE]
    assert sorted(p.name for p in model.iterdir()) == ["config.json", "policy.pt", WEIGHTS_FILE, SELECTION_GOALS_FILE]
    assert remove_strays(tmp_path / "missing", []) == []


# --------------------------------------------------------------------------- the stage, end to end


@pytest.fixture(scope="module")
def tracked(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Train episodes 0..9 end in every class a paper sequence needs; every TEST episode is garbage or missing."""
    folder = tmp_path_factory.mktemp("group-tracked") / "soft" / "tracked"
    write_goal_folder(folder, train={k: arc(b) for k, b in zip(TRAIN_IDS, BOWS, strict=True)})
    for k in TEST_IDS:
        path = episode_path(folder, k)
        if k % 2:
            path.unlink()
        else:
            path.write_bytes(b"a test goal: the alpha selection must never read it")
    return folder


BIT_EXACT = blas_matches_linear(32)  # write_params's batch and network: the shapes the probe checks


def write_params(
    folder: Path,
    experiments: dict[str, Any],
    backend: str = "stacked",
    precision: str = "fp32",
    groups: dict[str, Any] | None = None,
    workers: int = 1,
) -> Path:
    """The repository's params.yaml (sim, rig, logs, evaluate) with a tiny train section and these runs.

    ``workers: 1`` by default: the spies of :func:`run_group` see training in this process only.
    One thread per training process, so a run's bits do not depend on ``workers``."""
    data = yaml.safe_load((REPO / "params.yaml").read_text())
    data["train"]["td3plusbc"].update(
        n_steps=20, n_steps_per_epoch=10, checkpoint_every_steps=10, batch_size=32, hidden_units=16, n_layers=2,
    )  # fmt: skip
    data["train"]["execution"].update(torch_threads=1, workers=workers, backend=backend, precision=precision)
    data["evaluate"].update({**TINY, "selection_protocols": ["paper", "inversion"]})
    data["experiments"] = experiments
    data["train_groups"] = groups or {GROUP: {"material": "soft", "ratio": 2}}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@dataclass
class Calls:
    """What one stage run did: the episodes its goal loader read, the runs it trained and evaluated."""

    read: list[int]
    trained: list[str]
    evaluated: list[str]


@pytest.fixture(scope="module")
def mlflow_store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}")
        yield


def run_group(params: Path, dataset_dir: Path, tracked: Path, out: Path, goal_split: str = "train") -> tuple[int, Calls]:
    """The stage in-process, with spies on the goal loader, both training backends and the evaluation
    (which must be on ``goal_split`` goals)."""
    import pipeline.evaluation.evaluate as evaluate
    import pipeline.train.groups as groups
    import pipeline.train.stacked as stacked

    calls = Calls([], [], [])
    with pytest.MonkeyPatch.context() as mp:
        read_table, train_group, train_policy = protocol.read_table, stacked.train_group, groups.train_policy
        evaluate_policy = evaluate.evaluate_policy

        def spy_read(path: Path, schema: Any) -> Any:
            calls.read.append(int(Path(path).stem.split("_")[1]))
            return read_table(path, schema)

        def spy_group(datasets: Any, specs: Any, *args: Any, **kwargs: Any) -> Any:
            calls.trained += [s.run for s in specs]
            return train_group(datasets, specs, *args, **kwargs)

        def spy_policy(dataset: Any, cfg: Any, spec: Any, *args: Any, **kwargs: Any) -> Any:
            calls.trained.append(spec.run)
            return train_policy(dataset, cfg, spec, *args, **kwargs)

        def spy_evaluate(source: Any, *args: Any, **kwargs: Any) -> Any:
            assert kwargs.get("goal_split") == goal_split
            calls.evaluated.append(source.name)
            return evaluate_policy(source, *args, **kwargs)

        mp.setattr(protocol, "read_table", spy_read)
        mp.setattr(stacked, "train_group", spy_group)
        mp.setattr(groups, "train_policy", spy_policy)  # GroupTrainer's d3rlpy backend
        mp.setattr(evaluate, "evaluate_policy", spy_evaluate)
        argv = ["--params", str(params), "--group", GROUP, "--dataset", str(dataset_dir)]
        argv += ["--tracked", str(tracked), "--out", str(out)]
        return run_stage(train_stage.main, argv), calls


def read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def policies(out: Path) -> dict[str, tuple[bytes, int]]:
    """run -> (policy.pt bytes, mtime in ns) of every run folder."""
    return {p.parent.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(out.glob("*/policy.pt"))}


def check_group(out: Path, tracked: Path, backend: str) -> dict[str, Any]:
    """The outputs of a finished stage with GROUP_RUNS: two candidates, one select run at the chosen alpha."""
    assert sorted(p.name for p in out.iterdir()) == sorted([LOW, HIGH, SEL, SELECTION_FILE, TABLE_RUNS_FILE])  # no MLflow id
    selection = read_json(out / SELECTION_FILE)
    assert read_json(out / TABLE_RUNS_FILE) == {"runs": selection["runs"]}  # what evaluate_sim depends on
    assert selection["group"] == GROUP and selection["goal_split"] == "train" and selection["source"] == selection_source("train")
    assert selection["protocols"] == ["paper", "inversion"]
    candidates = {c["alpha"]: c for c in selection["candidates"]}
    assert set(candidates) == {1.0, 3.0} and candidates[1.0]["runs"] == [LOW] and candidates[3.0]["runs"] == [HIGH]
    scores = {a: c["selection_rmse_m_mean"] for a, c in candidates.items()}
    assert all(0.0 < s < 1.0 for s in scores.values()), scores
    best = min(scores, key=lambda a: (scores[a], a))
    assert selection["alpha"] == best
    chosen = LOW if best == 1.0 else HIGH
    assert selection["runs"] == [chosen, SEL] and selection["selected_runs"] == [SEL]
    # The select run was trained at exactly that alpha, with its own seed, on the group's dataset.
    config = read_json(out / SEL / "config.json")
    assert config["run"]["alpha"] == selection["alpha"] and config["run"]["seed"] == 1 and config["run"]["run"] == SEL
    assert config["train_group"] == GROUP and config["backend"] == backend and config["precision"] == "fp32"
    assert read_json(out / SEL / "metrics.json")["total_steps"] == 20
    assert not (out / SEL / SELECTION_GOALS_FILE).exists()  # not a candidate
    for run, alpha in ((LOW, 1.0), (HIGH, 3.0)):
        assert read_json(out / run / "config.json")["run"]["alpha"] == alpha
        goals = read_json(out / run / SELECTION_GOALS_FILE)
        assert goals["goal_split"] == "train" and goals["goal_episodes"] == list(TRAIN_IDS)
        assert goals["selection_rmse_m"] == candidates[alpha]["selection_rmse_m_by_run"][run]
        assert set(goals["protocols"]) == {"paper", "inversion"}
    obs = torch.zeros(3, 78)
    for run in (LOW, HIGH, SEL):
        assert load_policy(out / run / "policy.pt")(obs).shape == (3, 6)
    return selection


@pytest.fixture(scope="module")
def stacked_group(
    tmp_path_factory: pytest.TempPathFactory, dataset_dir: Path, tracked: Path, mlflow_store: None
) -> tuple[Path, Path, Calls]:
    root = tmp_path_factory.mktemp("group-stacked")
    params = write_params(root, GROUP_RUNS, backend="stacked")
    out = root / "models" / GROUP
    code, calls = run_group(params, dataset_dir, tracked, out)
    assert code == 0
    return params, out, calls


@pytest.mark.slow
def test_stage_trains_the_group_and_its_select_run_stacked(stacked_group: tuple[Path, Path, Calls], tracked: Path) -> None:
    _, out, calls = stacked_group
    check_group(out, tracked, "stacked")
    # Fixed runs first (one stacked group), the select run after the evaluations.
    assert calls.trained == [LOW, HIGH, SEL] and calls.evaluated == [LOW, HIGH]


@pytest.mark.slow
def test_stage_trains_the_group_and_its_select_run_d3rlpy(
    tmp_path: Path, dataset_dir: Path, tracked: Path, mlflow_store: None, stacked_group: tuple[Path, Path, Calls]
) -> None:
    params = write_params(tmp_path, GROUP_RUNS, backend="d3rlpy")
    out = tmp_path / "models" / GROUP
    code, calls = run_group(params, dataset_dir, tracked, out)
    assert code == 0 and calls.trained == [LOW, HIGH, SEL]
    selection = check_group(out, tracked, "d3rlpy")
    # fp32 stacked training is d3rlpy's update (bit for bit where the BLAS allows, tests/test_stacked.py):
    # the same policies, the same choice.
    assert_same_or_close(selection, read_json(stacked_group[1] / SELECTION_FILE), BIT_EXACT)
    _, stacked_out, _ = stacked_group
    x = torch.randn(5, 78, generator=torch.Generator().manual_seed(0))
    for run in (LOW, HIGH, SEL):
        torch.testing.assert_close(load_policy(out / run / "policy.pt")(x), load_policy(stacked_out / run / "policy.pt")(x))
    # One finished MLflow run per trained policy, named after it, with the alpha it trained at.
    from pipeline.core.provenance import git_commit
    from pipeline.edges.mlflow_runs import find_run_id, make_client

    for run in (LOW, HIGH, SEL):
        config = read_json(out / run / "config.json")
        tracked_run = make_client().get_run(find_run_id(config["run"]["study"], run, stage="train"))
        # Named after its values (the alpha it trained at, the select run's chosen one), keyed by its key.
        alpha = f"{float(config['run']['alpha']):g}"
        alpha = alpha if "." in alpha else f"{alpha}.0"
        values = f"soft-{config['run']['ratio']:g}x-a{alpha.replace('.', 'p')}-s{config['run']['seed']}"
        assert tracked_run.data.tags["run_key"] == run and tracked_run.info.run_name == values
        assert tracked_run.info.status == "FINISHED"
        assert tracked_run.data.tags["train_group"] == GROUP and tracked_run.data.tags["model_dir"] == str(out / run)
        assert float(tracked_run.data.params["alpha"]) == config["run"]["alpha"]
        # The commit is provenance of the MLflow run, not part of the DVC output: a model folder is a pure
        # function of its code, params and data, so a repro at a later commit matches the committed dvc.lock.
        assert "git_commit" not in config and tracked_run.data.tags["git_commit"] == git_commit()[0]


@pytest.mark.slow
def test_a_validation_split_moves_the_alpha_selection_onto_its_goals(
    tmp_path: Path, dataset_dir: Path, stacked_group: tuple[Path, Path, Calls]
) -> None:
    """The same trained group, now with a tracked folder that has a split.val (ingest.n_val_episodes > 0):
    the candidates are not retrained, their cached training-goal scores are not reused, and the α is chosen
    on the validation goals alone (training and test episodes are garbage on disk)."""
    params, trained, _ = stacked_group
    out = tmp_path / "models" / GROUP
    shutil.copytree(trained, out)
    val_ids = tuple(range(40, 50))
    folder = write_goal_folder(
        tmp_path / "soft" / "tracked", train={0: arc(0.01)}, val={k: arc(b) for k, b in zip(val_ids, BOWS, strict=True)}
    )
    for k in (0, *TEST_IDS):
        episode_path(folder, k).write_bytes(b"not a selection goal when there is a validation split")
    code, calls = run_group(params, dataset_dir, folder, out, goal_split="val")
    assert code == 0
    assert LOW not in calls.trained and HIGH not in calls.trained and calls.evaluated == [LOW, HIGH]
    assert calls.read and set(calls.read) <= set(val_ids)
    selection = read_json(out / SELECTION_FILE)
    assert (selection["goal_split"], selection["source"]) == ("val", "val-goal evaluations")
    assert selection["selection_episodes"] == list(val_ids) and "on val goals" in selection["criterion"]
    for run in (LOW, HIGH):
        goals = read_json(out / run / SELECTION_GOALS_FILE)
        assert goals["goal_split"] == "val" and goals["goal_episodes"] == list(val_ids)
    assert read_json(out / SEL / "config.json")["run"]["alpha"] == selection["alpha"]


def model_files(out: Path) -> dict[str, bytes]:
    """Every file of every run folder, by path relative to ``out``."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.glob("*/*")) if p.is_file()}


@pytest.mark.slow
def test_two_workers_write_the_same_model_folders(
    tmp_path: Path, dataset_dir: Path, tracked: Path, stacked_group: tuple[Path, Path, Calls]
) -> None:
    """train.execution.workers: 2 splits the fixed runs over two processes: every file of every run folder is
    byte-identical to the one-process stage's, and the workers' checkpoints are cleared."""
    _, one_process, _ = stacked_group
    params = write_params(tmp_path / "p", GROUP_RUNS, workers=2)
    out = tmp_path / "models" / GROUP
    code, calls = run_group(params, dataset_dir, tracked, out)
    assert code == 0
    assert calls.trained == [SEL]  # the 2 fixed runs trained in the workers; the lone select run here
    assert model_files(out) == model_files(one_process)
    assert read_json(out / SELECTION_FILE) == read_json(one_process / SELECTION_FILE)
    config = read_json(out / LOW / "config.json")
    assert "workers" not in config["train"] and "torch_threads" not in config["train"]  # execution, not learning
    checkpoints = out.with_name(f"{out.name}.checkpoints")
    assert not [p for p in checkpoints.rglob("*") if p.is_file()]


@pytest.mark.slow
def test_a_failing_worker_names_its_runs(tmp_path: Path, dataset_dir: Path, mlflow_store: None) -> None:
    """A worker that cannot train (its dataset folder vanished after the stage read it) fails the stage
    with one error naming the runs of its part; nothing is exported."""
    import pipeline.train.stacked.parallel as parallel

    broken = tmp_path / "dataset-gone"
    params = write_params(tmp_path / "p", {LOW: run_entry(1.0), HIGH: run_entry(3.0)}, workers=2)
    out = tmp_path / "models" / GROUP
    with pytest.MonkeyPatch.context() as mp:
        real = parallel.train_group_in_workers
        mp.setattr(parallel, "train_group_in_workers", lambda _dir, *a, **k: real(broken, *a, **k))
        argv = ["--params", str(params), "--group", GROUP, "--dataset", str(dataset_dir), "--out", str(out)]
        with pytest.raises(parallel.TrainWorkerError, match=rf"worker of runs {LOW} failed: SchemaError: .*dataset-gone"):
            train_stage.main(argv)
    assert not list(out.glob("*/policy.pt"))


def _children(pid: int) -> set[int]:
    try:
        return {int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()}
    except OSError:
        return set()


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper counts as dead)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.slow
def test_sigkilled_stage_with_workers_resumes_to_the_uninterrupted_result(
    tmp_path: Path, dataset_dir: Path, mlflow_store: None
) -> None:
    """SIGKILL of the stage takes its two training workers down with it; a rerun resumes
    every part from its own checkpoint and writes the uninterrupted run's files."""
    runs = {LOW: run_entry(1.0), HIGH: run_entry(3.0)}

    def params_at(folder: Path) -> Path:
        path = write_params(folder, runs, workers=2)
        data = yaml.safe_load(path.read_text())
        data["train"]["td3plusbc"].update(n_steps=200, n_steps_per_epoch=20, checkpoint_every_steps=20)
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    def argv(params: Path, out: Path) -> list[str]:
        return ["--params", str(params), "--group", GROUP, "--dataset", str(dataset_dir), "--out", str(out)]

    reference = tmp_path / "reference" / GROUP
    assert run_stage(train_stage.main, argv(params_at(tmp_path / "p1"), reference)) == 0

    params, out = params_at(tmp_path / "p2"), tmp_path / "killed" / GROUP
    parts = [out.with_name(f"{out.name}.checkpoints") / "fixed" / f"part-{i}" / "latest.json" for i in (0, 1)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "stages.train", *argv(params, out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    while not all(p.exists() for p in parts) and proc.poll() is None and time.monotonic() < deadline:
        workers |= _children(proc.pid)
        time.sleep(0.02)
    workers |= _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
    steps = [json.loads(p.read_text())["step"] for p in parts]
    assert all(20 <= s < 200 for s in steps), steps
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert workers and not any(_alive(w) for w in workers), "a training worker outlived the stage"
    assert not list(out.glob("*/policy.pt"))

    assert run_stage(train_stage.main, argv(params, out)) == 0
    assert model_files(out) == model_files(reference)


MID = "soft-2x-a2p0-s0"


@pytest.mark.slow
def test_an_odd_group_hands_a_run_over_between_workers(tmp_path: Path, dataset_dir: Path, mlflow_store: None) -> None:
    """3 runs on train.execution.workers: 2 (in bf16 where the CPU has it, the default's numerics): part 0 trains 2
    runs to half way and hands its second to part 1, which trains it on after its own run. Every model
    file is byte-identical to the one-process stage's, uninterrupted, and after a SIGKILL that came
    after the hand-over and a rerun that resumes every part."""
    from pipeline.train.stacked import bf16_supported

    runs = {LOW: run_entry(1.0), MID: run_entry(2.0), HIGH: run_entry(3.0)}
    precision = "bf16" if bf16_supported("cpu") else "fp32"

    def params_at(folder: Path, workers: int) -> Path:
        path = write_params(folder, runs, precision=precision, workers=workers)
        data = yaml.safe_load(path.read_text())
        # 64 units and batch 128: a bf16 run is independent of its group from this size up (tests/test_stacked.py)
        data["train"]["td3plusbc"].update(
            n_steps=200, n_steps_per_epoch=20, checkpoint_every_steps=20, hidden_units=64, batch_size=128
        )
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    def argv(params: Path, out: Path) -> list[str]:
        return ["--params", str(params), "--group", GROUP, "--dataset", str(dataset_dir), "--out", str(out)]

    reference = tmp_path / "reference" / GROUP
    assert run_stage(train_stage.main, argv(params_at(tmp_path / "p1", 1), reference)) == 0
    params = params_at(tmp_path / "p2", 2)
    straight = tmp_path / "straight" / GROUP
    assert run_stage(train_stage.main, argv(params, straight)) == 0
    assert model_files(straight) == model_files(reference)
    assert not [p for p in straight.with_name(f"{GROUP}.checkpoints").rglob("*") if p.is_file()]

    out = tmp_path / "killed" / GROUP
    fixed = out.with_name(f"{out.name}.checkpoints") / "fixed"
    tail = fixed / "part-1" / "tail" / "latest.json"  # written by part 0 at the hand-over
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "stages.train", *argv(params, out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 180
    while not tail.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
    assert json.loads(tail.read_text())["step"] == 100  # the hand-over at half of n_steps
    assert json.loads((fixed / "part-0" / "head" / "latest.json").read_text())["step"] == 100
    assert json.loads((fixed / "part-0" / "latest.json").read_text())["step"] >= 100
    assert not list(out.glob("*/policy.pt"))
    assert run_stage(train_stage.main, argv(params, out)) == 0
    assert model_files(out) == model_files(reference)


def test_handover_step_is_half_way_on_both_intervals() -> None:
    from pipeline.train.stacked.parallel import handover_step

    def cfg(n: int, epoch: int, every: int) -> TD3PlusBCHyperparams:
        return TD3PlusBCHyperparams(n_steps=n, n_steps_per_epoch=epoch, checkpoint_every_steps=every)

    assert handover_step(cfg(8000, 500, 1000)) == 4000
    assert handover_step(cfg(3000, 500, 1000)) == 2000  # 1.5 rounds to 2 intervals
    assert handover_step(cfg(400, 20, 60)) == 180  # a multiple of both
    assert handover_step(cfg(20, 10, 20)) is None  # no multiple of 20 strictly inside


def test_partition_is_contiguous_and_balanced() -> None:
    from pipeline.train.stacked.parallel import partition

    assert partition(5, 2) == [range(0, 3), range(3, 5)]
    assert partition(1, 2) == [range(0, 1)]
    assert partition(4, 3) == [range(0, 2), range(2, 3), range(3, 4)]
    assert [len(p) for p in partition(9, 2)] == [5, 4]


def test_worker_layout_shares_out_the_given_cores(monkeypatch: pytest.MonkeyPatch) -> None:
    """torch_threads 0: no more processes than OMP_NUM_THREADS cores, and their threads between them; n: n each."""
    from pipeline.train.stacked.parallel import worker_layout

    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    shared = worker_layout(9, 2, 0)
    assert [len(p) for p in shared.parts] == [5, 4] and shared.threads == 2
    assert worker_layout(1, 2, 0).threads == 4  # one run: one process takes every core
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert len(worker_layout(9, 2, 0).parts) == 1  # one core: one process
    fixed = worker_layout(9, 3, 2)  # n threads in every process, whatever the cores
    assert len(fixed.parts) == 3 and fixed.threads == 2


@pytest.mark.slow
def test_selection_reads_no_test_episode(stacked_group: tuple[Path, Path, Calls], tracked: Path) -> None:
    """The stage succeeded although every test episode is garbage or missing, and never opened one."""
    _, out, calls = stacked_group
    split = read_json(tracked / "meta" / "info.json")["split"]
    assert split["test"] == list(TEST_IDS) and split["train"] == list(TRAIN_IDS)
    for k in TEST_IDS:  # still unreadable: nothing was repaired behind the test's back
        path = episode_path(tracked, k)
        assert not path.exists() if k % 2 else path.read_bytes().startswith(b"a test goal")
    with pytest.raises(EvaluationError, match="test episode"):  # the test goals really are unusable
        protocol.load_goal_pool(tracked, 0.01, "test")
    assert calls.read and set(calls.read) <= set(TRAIN_IDS)
    selection = read_json(out / SELECTION_FILE)
    assert selection["selection_episodes"] == list(TRAIN_IDS) and not set(selection["selection_episodes"]) & set(split["test"])
    for run in (LOW, HIGH):
        assert not set(read_json(out / run / SELECTION_GOALS_FILE)["goal_episodes"]) & set(split["test"])


@pytest.mark.slow
def test_stage_is_incremental(tmp_path: Path, dataset_dir: Path, tracked: Path, stacked_group: tuple[Path, Path, Calls]) -> None:
    _, first_out, _ = stacked_group
    out = tmp_path / "models" / GROUP
    shutil.copytree(first_out, out, copy_function=shutil.copy2)  # the first run's folder, mtimes kept
    experiments = dict(GROUP_RUNS)
    params = write_params(tmp_path / "p", experiments)
    before, selection = policies(out), read_json(out / SELECTION_FILE)

    # 1. Nothing changed: nothing is trained or evaluated, not one byte or mtime moves.
    code, calls = run_group(params, dataset_dir, tracked, out)
    assert code == 0 and calls.trained == [] and calls.evaluated == []
    assert policies(out) == before and read_json(out / SELECTION_FILE) == selection
    # torch_threads and workers are execution, not learning (not in the fingerprint): still nothing to do.
    data = yaml.safe_load(params.read_text())
    data["train"]["execution"].update(torch_threads=2, workers=2)
    params.write_text(yaml.safe_dump(data, sort_keys=False))
    assert run_group(params, dataset_dir, tracked, out)[1].trained == []

    # 2. The losing candidate's alpha changes: that run alone is retrained and re-evaluated;
    #    the select run follows only if the choice changed.
    winner = LOW if selection["alpha"] == 1.0 else HIGH
    loser = HIGH if winner == LOW else LOW
    experiments[loser] = run_entry(2.0)
    params = write_params(tmp_path / "p", experiments)
    code, calls = run_group(params, dataset_dir, tracked, out)
    assert code == 0 and calls.evaluated == [loser]
    now, selection2 = policies(out), read_json(out / SELECTION_FILE)
    assert now[winner] == before[winner] and now[loser][0] != before[loser][0]
    assert read_json(out / loser / "config.json")["run"]["alpha"] == 2.0
    assert {c["alpha"] for c in selection2["candidates"]} == {selection["alpha"], 2.0}
    moved = selection2["alpha"] != selection["alpha"]
    assert calls.trained == ([loser, SEL] if moved else [loser])
    assert (now[SEL] != before[SEL]) == moved
    assert read_json(out / SEL / "config.json")["run"]["alpha"] == selection2["alpha"]

    # 3. The current winner's alpha changes: the choice must move, so the select run is retrained too.
    winner2 = next(r for r in (LOW, HIGH) if read_json(out / r / "config.json")["run"]["alpha"] == selection2["alpha"])
    other = HIGH if winner2 == LOW else LOW
    experiments[winner2] = run_entry(0.5)
    params = write_params(tmp_path / "p", experiments)
    code, calls = run_group(params, dataset_dir, tracked, out)
    assert code == 0 and calls.trained == [winner2, SEL] and calls.evaluated == [winner2]
    after, selection3 = policies(out), read_json(out / SELECTION_FILE)
    assert selection3["alpha"] != selection2["alpha"] and after[other] == now[other]
    assert after[SEL][0] != now[SEL][0] and read_json(out / SEL / "config.json")["run"]["alpha"] == selection3["alpha"]

    # 4. A run leaves the group: its folder goes; the others stay as they were.
    loser3 = next(r for r in (LOW, HIGH) if read_json(out / r / "config.json")["run"]["alpha"] != selection3["alpha"])
    del experiments[loser3]
    params = write_params(tmp_path / "p", experiments)
    code, calls = run_group(params, dataset_dir, tracked, out)
    assert code == 0 and calls.trained == [] and calls.evaluated == []
    assert not (out / loser3).exists()
    final = policies(out)
    assert set(final) == set(after) - {loser3} and all(final[r] == after[r] for r in final)
    selection4 = read_json(out / SELECTION_FILE)
    assert selection4["alpha"] == selection3["alpha"] and [c["runs"] for c in selection4["candidates"]] == [
        [r for r in (LOW, HIGH) if r != loser3]
    ]


def test_group_without_select_runs_needs_no_tracked_folder(tmp_path: Path, dataset_dir: Path, mlflow_store: None) -> None:
    params = write_params(tmp_path, {LOW: GROUP_RUNS[LOW]})
    out = tmp_path / "models" / GROUP
    argv = ["--params", str(params), "--group", GROUP, "--dataset", str(dataset_dir), "--out", str(out)]
    assert run_stage(train_stage.main, argv) == 0
    selection = read_json(out / SELECTION_FILE)
    assert (selection["alpha"], selection["source"], selection["runs"]) == (None, NO_SELECTION, [])
    assert not (out / LOW / SELECTION_GOALS_FILE).exists()


def test_stage_refusals_name_the_key(
    tmp_path: Path, dataset_dir: Path, mlflow_store: None, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "models" / GROUP
    base = ["--group", GROUP, "--dataset", str(dataset_dir), "--out", str(out)]
    # bf16 is the stacked backend's; d3rlpy trains in fp32.
    params = write_params(tmp_path / "bf16", GROUP_RUNS, backend="d3rlpy", precision="bf16")
    assert run_stage(train_stage.main, ["--params", str(params), *base]) == 2
    err = capsys.readouterr().err
    assert "train.execution.precision" in err and "stacked" in err
    # A checkpoint inside an epoch would make a resumed run log another mean loss for that epoch.
    params = write_params(tmp_path / "ckpt", GROUP_RUNS)
    data = yaml.safe_load(params.read_text())
    data["train"]["td3plusbc"]["checkpoint_every_steps"] = 15
    params.write_text(yaml.safe_dump(data, sort_keys=False))
    assert run_stage(train_stage.main, ["--params", str(params), *base]) == 2
    err = capsys.readouterr().err
    assert "train.td3plusbc.checkpoint_every_steps" in err and "multiple of train.td3plusbc.n_steps_per_epoch=10, got 15" in err
    # A select run needs the tracked folder's selection goals.
    params = write_params(tmp_path / "sel", GROUP_RUNS, backend="d3rlpy")
    assert run_stage(train_stage.main, ["--params", str(params), *base]) == 2
    assert "--tracked" in capsys.readouterr().err
    # A group key that is not its dataset's name.
    params = write_params(tmp_path / "key", GROUP_RUNS, groups={"soft2": {"material": "soft", "ratio": 2}})
    assert run_stage(train_stage.main, ["--params", str(params), *base]) == 2
    assert "train_groups.soft2" in capsys.readouterr().err
    assert not (out / "selection.json").exists()
