"""pipeline/report/ + stages/report.py on real metric files in tmp_path.

The evaluation files are made by pipeline.evaluation.metrics' own summary
(``summarise`` over GoalScore/SequenceScore) and writer (``write_outputs``),
so they have exactly the format the evaluate stages write (every protocol);
the tracking and training files follow stages/track.py and pipeline/train/d3rlpy_backend.py
(file names from pipeline.train.runs), under ``<models>/<group>/<run>/``, with one
``<models>/<group>/selection.json`` per train group as ``train@<group>``
writes it. Broken inputs are real broken files (absent, truncated JSON, keys
missing).
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import struct
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from pipeline.core.config import ConfigError, Params
from pipeline.core.shape import N_POINTS, curvature_class, rmse, signed_bow
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import run_stage
from pipeline.evaluation.config import EvaluateConfig
from pipeline.evaluation.metrics import EvaluationResult, summarise, write_outputs
from pipeline.evaluation.policies import end_pose_reachability
from pipeline.evaluation.scoring import GoalScore, SequenceScore
from pipeline.report.config import load_report_params
from pipeline.report.inputs import InputPaths, Missing, collect_inputs, read_evaluation, read_rl_choice
from pipeline.report.selection import SELECTION_FILE, RlChoice
from pipeline.report.table1 import selection_text, table1
from pipeline.train.runs import LOSSES_FILE, METRICS_FILE, load_experiments
from stages import report as report_stage

REPO = Path(__file__).resolve().parents[1]
TOL_M = 0.01
PATTERN = ("convex", "concave", "straight", "convex", "concave", "straight", "convex", "concave")

MATERIALS = ("soft", "elastic")  # as params.yaml, which write_params starts from
# The paper's runs plus a second seed of 4x and of Table I's soft setting (seeds of a setting are pooled),
# and a "select" run per Table I group: trained at the alpha its group's train stage chose on selection goals.
EXPERIMENTS = {
    "soft-1x-a2p5-s0": {"study": "aug_sweep", "material": "soft", "ratio": 1, "alpha": 2.5, "seed": 0, "strategy": "intra"},
    "soft-2x-a2p5-s0": {"study": "aug_sweep", "material": "soft", "ratio": 2, "alpha": 2.5, "seed": 0, "strategy": "intra"},
    "soft-4x-a2p5-s0": {"study": "aug_sweep", "material": "soft", "ratio": 4, "alpha": 2.5, "seed": 0, "strategy": "intra"},
    "soft-4x-a2p5-s1": {"study": "aug_sweep", "material": "soft", "ratio": 4, "alpha": 2.5, "seed": 1, "strategy": "intra"},
    "soft-8x-a2p5-s0": {"study": "aug_sweep", "material": "soft", "ratio": 8, "alpha": 2.5, "seed": 0, "strategy": "intra"},
    "soft-8x-a1p0-s0": {"study": "alpha_sweep", "material": "soft", "ratio": 8, "alpha": 1.0, "seed": 0, "strategy": "intra"},
    "soft-8x-a3p0-s0": {"study": "alpha_sweep", "material": "soft", "ratio": 8, "alpha": 3.0, "seed": 0, "strategy": "intra"},
    "soft-8x-a3p0-s1": {"study": "alpha_sweep", "material": "soft", "ratio": 8, "alpha": 3.0, "seed": 1, "strategy": "intra"},
    "elastic-8x-a3p0-s0": {"study": "elastic", "material": "elastic", "ratio": 8, "alpha": 3.0, "seed": 0, "strategy": "intra"},
    # in the alpha sweep's study on purpose: a select run is never a sweep point
    "soft-8x-sel-s2": {"study": "alpha_sweep", "material": "soft", "ratio": 8, "alpha": "select", "seed": 2, "strategy": "intra"},
    "elastic-8x-sel-s1": {
        "study": "elastic",
        "material": "elastic",
        "ratio": 8,
        "alpha": "select",
        "seed": 1,
        "strategy": "intra",
    },
}
GROUPS = ("soft-1", "soft-2", "soft-4", "soft-8", "elastic-8")  # RunSpec.group of the runs above
REPORT = {"rl_groups": {"soft": "soft-8", "elastic": "elastic-8"}, "mode": "sim"}
# What train@<group> chose (on selection goals) for the groups with select runs: Table I's RL runs, by seed.
SELECTIONS = {
    "soft-8": (3.0, ["soft-8x-a3p0-s0", "soft-8x-a3p0-s1", "soft-8x-sel-s2"]),
    "elastic-8": (3.0, ["elastic-8x-a3p0-s0", "elastic-8x-sel-s1"]),
}
TRACKING = {
    "soft": {"material": "soft", "mean_mm": 3.2, "p95_mm": 7.5, "max_mm": 15.1},
    "elastic": {"material": "elastic", "mean_mm": 2.1, "p95_mm": 5.0, "max_mm": 9.9},
}


def run_group(run: str) -> str:
    return load_experiments({run: EXPERIMENTS[run]}, MATERIALS)[run].group


def selection_doc(group: str, alpha: float | None = None, runs: list[str] | None = None) -> dict[str, Any]:
    """A selection.json as train@<group> writes it: candidates (numeric-alpha runs, made-up selection-goal
    RMSEs (on training goals) lowest at the chosen alpha), the chosen alpha and Table I's runs; "no selection" without alpha."""
    specs = {k: v for k, v in load_experiments(EXPERIMENTS, MATERIALS).items() if v.group == group}
    first = next(iter(specs.values()))
    doc: dict[str, Any] = {
        "group": group, "material": first.material, "ratio": first.ratio, "strategy": first.strategy,
        "goal_split": "train", "protocols": ["paper", "inversion"],
    }  # fmt: skip
    if alpha is None:
        return {**doc, "candidates": [], "alpha": None, "source": "no selection", "runs": [], "selected_runs": [], "notes": []}
    candidates = []
    for a in sorted({r.fixed_alpha for r in specs.values() if not r.selects_alpha}):
        names = sorted(r.run for r in specs.values() if r.alpha == a)
        scores = {n: 0.01 * (1 + abs(a - alpha)) for n in names}
        candidates.append(
            {"alpha": a, "runs": names, "selection_rmse_m_by_run": scores,
             "selection_rmse_m_mean": float(np.mean(list(scores.values()))),
             "n_seeds_scored": len(names)}
        )  # fmt: skip
    runs = runs or []
    selected = [n for n, r in specs.items() if r.selects_alpha]  # every select run (trained at alpha)
    return {
        **doc, "candidates": candidates, "alpha": alpha, "source": "train-goal evaluations", "runs": runs,
        "selected_runs": selected, "notes": [],
    }  # fmt: skip


def write_selection(models_dir: Path, group: str, doc: dict[str, Any]) -> Path:
    path = models_dir / group / SELECTION_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def goal_shape(curvature: str, k: int) -> np.ndarray:
    """An 18-point DLO along y at x ~ 0.5, bowed +x (convex), -x (concave) or straight."""
    bow = {"convex": 0.04, "concave": -0.04, "straight": 0.0}[curvature] * (1 + 0.1 * k)
    t = np.linspace(0.0, 1.0, N_POINTS)
    return np.stack([0.5 + bow * np.sin(np.pi * t), np.linspace(0.26, -0.26, N_POINTS)], axis=1)


def goal_scores(errors: list[float], offset: int = 0) -> tuple[GoalScore, ...]:
    """One GoalScore per paper-pattern goal, the reached shape the goal shifted by ``error`` along x (RMSE = error)."""
    out = []
    for j, err in enumerate(errors):
        curv = PATTERN[j % len(PATTERN)]
        goal = goal_shape(curv, j + offset)
        reached = goal + np.array([err, 0.0])
        out.append(
            GoalScore(
                index=j,
                episode=100 + j + offset,
                curvature=curv,
                goal=goal,
                start_shape=goal_shape("straight", 0),
                reached=reached,
                rmse_m=float(rmse(goal, reached)),
                goal_bow_m=signed_bow(goal),
                reached_bow_m=signed_bow(reached),
                reached_curvature=curvature_class(reached, TOL_M),
            )
        )
    return tuple(out)


PROTOCOL_SEQUENCES = {"paper": 1, "inversion": 1, "random": 4, "single": 8}  # sequences per protocol
# Table I's columns per protocol: goals, or whole sequences for the chained protocols (one paper and
# one inversion sequence, four random ones)
N_GOALS = {"paper": 1, "inversion": 1, "random": 4, "single": 8}


def write_evaluation(
    path: Path,
    material: str,
    policy: str,
    paper_errors: list[float],
    random_errors: list[list[float]],
    single_errors: list[float] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict:
    """An evaluation metrics file as pipeline.evaluation.metrics writes it (summarise + write_outputs).

    Inversion scores the paper goals in reverse with the paper errors plus 0.01 m; single scores
    the paper goals alone (``single_errors``, default the paper errors minus a tenth)."""
    inv = [e + 0.01 for e in paper_errors[::-1]]
    scores = [
        SequenceScore("paper", 0, None, None, "ground_truth", Path("paper.mcap"), goal_scores(paper_errors)),
        SequenceScore("inversion", 0, None, None, "ground_truth", Path("inversion.mcap"), goal_scores(inv)),
    ]
    for i, errs in enumerate(random_errors):
        scores.append(
            SequenceScore("random", i + 1, i // 2, i % 2, "ground_truth", Path(f"random_{i:03d}.mcap"), goal_scores(errs, 7))
        )
    singles = single_errors if single_errors is not None else [0.9 * e for e in paper_errors]
    for j, err in enumerate(singles):
        (g,) = goal_scores([err], j)
        scores.append(SequenceScore("single", j + 1, None, None, "ground_truth", Path(f"single_{j:03d}.mcap"), (g,)))
    metrics = {"material": material, "policy": policy, "mode": "sim", "shape_source": "ground_truth", **summarise(scores, TOL_M)}
    if policy.startswith("end_pose_replay"):
        metrics |= end_pose_reachability(metrics, EvaluateConfig())
    return write_outputs(EvaluationResult(metrics, [], scores), path, None, None, {"run": policy, "wall_s": 1.0, **(extra or {})})


def write_from_source_evaluation(path: Path, material: str, policy: str, errors: list[float]) -> dict:
    """A from_source-only evaluation (replay, sim_planner): one goal per sequence, two rollout seeds."""
    scores = []
    for r in (0, 1):
        for j, err in enumerate(errors):
            (g,) = goal_scores([err + 0.0001 * r], j)
            name = f"from_source_{j:03d}" + (f"_r{r}" if r else "")
            scores.append(SequenceScore("from_source", j + 1, None, None, "ground_truth", Path(f"{name}.mcap"), (g,), r))
    metrics = {"material": material, "policy": policy, "mode": "sim", "shape_source": "ground_truth", **summarise(scores, TOL_M)}
    return write_outputs(EvaluationResult(metrics, [], scores), path, None, None, {"run": policy, "wall_s": 1.0})


@dataclass
class Inputs:
    root: Path
    params: Path
    eval_dir: Path
    tracking_dir: Path
    models_dir: Path
    out: Path
    paper: dict[str, list[float]]  # run -> per-shape RMSE of the paper sequence
    random: dict[str, list[list[float]]]
    finals: dict[str, dict]  # run -> final losses written to metrics.json

    def argv(self, out: Path | None = None) -> list[str]:
        return [
            "--params", str(self.params), "--eval", str(self.eval_dir), "--tracking", str(self.tracking_dir),
            "--models", str(self.models_dir), "--out", str(out or self.out),
        ]  # fmt: skip


def build_inputs(root: Path, write_params: Callable[..., Path]) -> Inputs:
    rng = np.random.default_rng(7)
    params = write_params(root, {"experiments": EXPERIMENTS, "report": REPORT})
    eval_dir, tracking_dir, models_dir = root / "reports" / "eval", root / "processed", root / "processed" / "models"
    paper, random, finals = {}, {}, {}
    names = [f"{p}-{m}" for m in ("soft", "elastic") for p in ("baseline", "do_nothing", "end_pose_replay")] + list(EXPERIMENTS)
    scales = {"baseline": 0.044, "do_nothing": 0.09, "end_pose_replay": 0.025}
    for i, name in enumerate(names):
        material = "elastic" if "elastic" in name else "soft"
        scale = scales.get(name.rpartition("-")[0], 0.04 - 0.002 * i)
        paper[name] = [float(v) for v in rng.uniform(0.3, 1.7, 8) * scale]
        random[name] = [[float(v) for v in rng.uniform(0.3, 1.7, 8) * scale] for _ in range(4)]
        write_evaluation(eval_dir / "sim" / f"{name}.json", material, name, paper[name], random[name])
    for material in ("soft", "elastic"):  # the from_source-only references: no paper headline
        for policy, scale in (("replay", 0.002), ("sim_planner", 0.0015)):
            name = f"{policy}-{material}"
            errors = [float(v) for v in rng.uniform(0.3, 1.7, 4) * scale]
            write_from_source_evaluation(eval_dir / "sim" / f"{name}.json", material, name, errors)
    for material, m in TRACKING.items():
        path = tracking_dir / material / "tracking_metrics.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps({**m, "frame_quality": {"ok": 10}}))
    for i, name in enumerate(EXPERIMENTS):
        folder = models_dir / run_group(name) / name
        folder.mkdir(parents=True)
        steps = [20, 40, 60]
        losses = {
            "critic_loss": [1.0 / (i + s) for s in steps],
            "actor_loss": [-0.5 - s / 100 for s in steps],
            "bc_loss": [0.1] * 3,
        }
        finals[name] = {k: v[-1] for k, v in losses.items()}
        (folder / METRICS_FILE).write_text(
            json.dumps({"total_steps": 60, "resumed_from_step": 0, "steps_per_s": 30.0, "wall_s": 2.0, "losses": finals[name]})
        )
        with open(folder / LOSSES_FILE, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step", "epoch", *losses])
            for j, s in enumerate(steps):
                w.writerow([s, j + 1, *(v[j] for v in losses.values())])
    for group in GROUPS:
        alpha, runs = SELECTIONS.get(group, (None, []))
        write_selection(models_dir, group, selection_doc(group, alpha, runs))
    return Inputs(root, params, eval_dir, tracking_dir, models_dir, root / "reports", paper, random, finals)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory, write_params: Callable[..., Path]) -> Inputs:
    return build_inputs(tmp_path_factory.mktemp("inputs"), write_params)


@pytest.fixture
def inputs(pristine: Inputs, tmp_path: Path, store: str) -> Inputs:
    """A private copy of the full input set (tests break files in it)."""
    root = tmp_path / "work"
    shutil.copytree(pristine.root, root)
    moved = {
        k: root / Path(getattr(pristine, k)).relative_to(pristine.root)
        for k in ("params", "eval_dir", "tracking_dir", "models_dir", "out")
    }
    return Inputs(root, paper=pristine.paper, random=pristine.random, finals=pristine.finals, **moved)


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"mean": a.mean(), "std": a.std(), "min": a.min(), "max": a.max()}


FIGURES = (
    "fig5_aug_sweep.png", "fig5_alpha_sweep.png", "fig6_final_shapes.png", "tracking_error.png", "training_curves.png",
    "rmse_vs_steps.png", "per_goal.png", "performance_profile.png",
)  # fmt: skip


# --------------------------------------------------------------------------- the full report


@pytest.mark.slow
def test_report_stage_writes_table_figures_html_and_mlflow_run(inputs: Inputs, store: str, capsys: pytest.CaptureFixture) -> None:
    assert run_stage(report_stage.main, inputs.argv()) == 0
    out = inputs.out

    # Table I: per material, four methods x four protocols, each a cell with a CI; RL pools the seeds
    # its group's selection.json names (numeric runs at the chosen alpha plus the select run).
    table = json.loads((out / "table1.json").read_text())
    assert set(table) == {"soft", "elastic"}
    for material, group in REPORT["rl_groups"].items():
        e = table[material]
        assert set(e) == {
            "runs", "rl_selection", "rl", "baseline", "do_nothing", "end_pose_replay", "replay", "sim_planner",
            "rl_minus_baseline", "rliable", "reachability", "stand_ins", "missing",
        }  # fmt: skip
        rl_runs = SELECTIONS[group][1]
        assert e["runs"] == {
            "rl": rl_runs,
            "baseline": f"baseline-{material}",
            "do_nothing": f"do_nothing-{material}",
            "end_pose_replay": f"end_pose_replay-{material}",
            "replay": f"replay-{material}",
            "sim_planner": f"sim_planner-{material}",
        }
        sel = e["rl_selection"]
        assert (sel["group"], sel["source"], sel["alpha"], sel["runs"]) == (group, "train-goal evaluations", 3.0, rl_runs)
        assert sel["candidates"] == selection_doc(group, *SELECTIONS[group])["candidates"] and sel["notes"] == []
        assert e["missing"] == {}
        for method in ("rl", "baseline", "do_nothing", "end_pose_replay"):
            assert set(e[method]) == {"paper", "inversion", "random", "single", "from_source"}
            assert e[method]["from_source"]["n_goals"] == 0  # these inputs have no from_source evaluation
            for protocol, cell in e[method].items():
                if protocol == "from_source":
                    continue
                assert set(cell) == {
                    "mean",
                    "std",
                    "min",
                    "max",
                    "ci95",
                    "n_seeds",
                    "n_goals",
                    "share_of_do_nothing_removed",
                    "unit",
                    "n_runs",
                    "n_rollout_seeds",
                }
                assert cell["n_seeds"] == (len(rl_runs) if method == "rl" else 1)
                assert (cell["n_runs"], cell["n_rollout_seeds"]) == (cell["n_seeds"], 1)  # one rollout seed each
                assert cell["n_goals"] == N_GOALS[protocol]
                lo, hi = cell["ci95"]
                assert lo <= cell["mean"] <= hi and cell["min"] <= lo and hi <= cell["max"]
        # paper cell = the per-shape RMSEs of the paper protocol, pooled over the seeds
        for method, runs in (("rl", rl_runs), ("baseline", [f"baseline-{material}"])):
            pooled = [v for r in runs for v in inputs.paper[r]]
            assert e[method]["paper"]["mean"] == pytest.approx(np.mean(pooled))
            # the paper cell's values are each seed's sequence mean (chained: whole sequences)
            assert e[method]["paper"]["std"] == pytest.approx(np.std([np.mean(inputs.paper[r]) for r in runs]))
            # random: each goal's mean over its four sequences first, then over goals and seeds
            per_goal = [np.mean([seq[j] for seq in inputs.random[r]]) for r in runs for j in range(8)]
            assert e[method]["random"]["mean"] == pytest.approx(np.mean(per_goal))
        nothing = e["do_nothing"]["paper"]["mean"]
        assert e["rl"]["paper"]["share_of_do_nothing_removed"] == pytest.approx(1 - e["rl"]["paper"]["mean"] / nothing)
        assert e["do_nothing"]["paper"]["share_of_do_nothing_removed"] == pytest.approx(0.0)
        for protocol, diff in e["rl_minus_baseline"].items():
            if protocol == "from_source":
                assert diff["mean"] is None
                continue
            assert diff["mean"] == pytest.approx(e["rl"][protocol]["mean"] - e["baseline"][protocol]["mean"])
            assert diff["ci95"][0] <= diff["mean"] <= diff["ci95"][1]
            assert diff["n_goals"] == N_GOALS[protocol] and diff["n_seeds"] == [len(rl_runs), 1]
        reach = e["reachability"]
        oracle_single = [0.9 * v for v in inputs.paper[f"end_pose_replay-{material}"]]
        assert reach["protocol"] == "single" and reach["tol_m"] == 0.03 and reach["n_goals"] == 8
        assert reach["unreachable"] == [100 + j for j, v in enumerate(oracle_single) if v > 0.03]
        assert reach["n_reachable"] == 8 - len(reach["unreachable"]) and (material == "elastic" or reach["unreachable"])
        assert reach["per_protocol"]["paper"] == {"n_goals": 8, "n_unreachable": len(reach["unreachable"])}
    md = (out / "table1.md").read_text()
    soft_rl = table["soft"]["rl"]["paper"]
    assert (
        f"{soft_rl['mean']:.3f} [{soft_rl['ci95'][0]:.3f}, {soft_rl['ci95'][1]:.3f}] (3 rollouts × 1 sequence, removes" in md
        and "(1 rollout × 1 sequence, removes" in md
    )
    assert "RL − baseline (paired)" in md and "reachability (single protocol" in md
    assert "RL runs: soft-8x-a3p0-s0, soft-8x-a3p0-s1, soft-8x-sel-s2 (train group soft-8, α = 3 chosen by train@soft-8" in md
    assert "missing" not in md
    iqm = table["soft"]["rliable"]["paper"]["iqm"]["rl"]
    assert f"| RL IQM | {iqm['value']:.3f} [{iqm['ci95'][0]:.3f}, {iqm['ci95'][1]:.3f}] (3 runs × 8 goals) |" in md
    assert "| P(RL better than baseline) |" in md
    # deterministic: Table I of the same inputs again is the same, intervals included
    data = collect_inputs(
        load_report_params(Params.read(inputs.params)), InputPaths(inputs.eval_dir, inputs.tracking_dir, inputs.models_dir)
    )
    assert json.loads(json.dumps(table1(data))) == table

    for name in FIGURES:
        w, h = png_size(out / name)
        assert w > 300 and h > 200, name
    assert png_size(out / "fig6_final_shapes.png")[0] > 1000  # 8 goal columns

    assert json.loads((out / "tracking.json").read_text()) == {
        m: {k: v[k] for k in ("mean_mm", "p95_mm", "max_mm")} for m, v in TRACKING.items()
    }

    # dvc plots data: Fig. 5 settings in order, seeds pooled, 8x alpha 2.5 as the 2.5 point.
    aug = read_csv(out / "plots" / "aug_sweep.csv")
    assert [r["ratio"] for r in aug] == ["1", "2", "4", "8"]
    four = inputs.paper["soft-4x-a2p5-s0"] + inputs.paper["soft-4x-a2p5-s1"]
    assert float(aug[2]["rmse_mean"]) == pytest.approx(np.mean(four)) and aug[2]["n_shapes"] == "16" and aug[2]["n_runs"] == "2"
    assert float(aug[0]["baseline_rmse_mean"]) == pytest.approx(np.mean(inputs.paper["baseline-soft"]))
    alpha = read_csv(out / "plots" / "alpha_sweep.csv")
    assert [r["alpha"] for r in alpha] == ["1", "2.5", "3"]
    assert alpha[2]["n_runs"] == "2"  # the select run of the alpha_sweep study is not a sweep point
    assert float(alpha[1]["rmse_mean"]) == pytest.approx(np.mean(inputs.paper["soft-8x-a2p5-s0"]))
    assert len(read_csv(out / "plots" / "aug_sweep_shapes.csv")) == 5 * 8
    curves = read_csv(out / "plots" / "training_curves.csv")
    assert {r["run"] for r in curves} == set(EXPERIMENTS)
    one_curve = [r for r in curves if r["run"] == "soft-1x-a2p5-s0"]
    assert [int(r["step"]) for r in one_curve] == [20, 40, 60]
    assert float(one_curve[-1]["critic_loss"]) == pytest.approx(inputs.finals["soft-1x-a2p5-s0"]["critic_loss"])
    assert read_csv(out / "plots" / "training" / "elastic-8x-a3p0-s0.csv")[0].keys() == {
        "step",
        "actor_loss",
        "bc_loss",
        "critic_loss",
    }

    # Per-goal bars: Table I's RL runs averaged per goal next to the baseline, goals in paper order with their class.
    goals = read_csv(out / "plots" / "per_goal" / "soft.csv")
    rl_runs = SELECTIONS["soft-8"][1]
    assert [(g["episode"], g["class"]) for g in goals] == [(str(100 + j), PATTERN[j]) for j in range(8)]
    assert float(goals[3]["rl_rmse_mean"]) == pytest.approx(np.mean([inputs.paper[r][3] for r in rl_runs]))
    assert float(goals[3]["rl_rmse_max"]) == pytest.approx(max(inputs.paper[r][3] for r in rl_runs))
    assert float(goals[3]["baseline_rmse"]) == pytest.approx(inputs.paper["baseline-soft"][3])
    assert read_csv(out / "plots" / "per_goal" / "soft" / "rl.csv")[3]["rmse"] == goals[3]["rl_rmse_mean"]
    # Performance profile: the share of (seed, goal) RMSEs <= tau, from 0 to 1 over the grid.
    profile = read_csv(out / "plots" / "profile" / "soft.csv")
    assert len(profile) == 101 and set(profile[0]) == {"tau", "rl", "baseline", "do_nothing", "end_pose_replay"}
    assert float(profile[0]["rl"]) == 0.0 and all(float(profile[-1][m]) == 1.0 for m in ("rl", "baseline", "do_nothing"))
    tau = float(profile[50]["tau"])
    pooled = [v for r in rl_runs for v in inputs.paper[r]]
    assert float(profile[50]["rl"]) == pytest.approx(np.mean([v <= tau for v in pooled]))
    # ... rliable's, as Table I's second view has it (pipeline.report.rliable_view)
    assert [float(r["rl"]) for r in profile] == pytest.approx(table["soft"]["rliable"]["paper"]["profile"]["rl"])
    # RMSE at the last gradient step, per run of the material, with the baseline's level.
    steps = read_csv(out / "plots" / "rmse_vs_steps" / "elastic.csv")
    assert [(r["run"], r["step"]) for r in steps] == [("elastic-8x-a3p0-s0", "60"), ("elastic-8x-sel-s1", "60")]
    assert float(steps[0]["rmse_mean"]) == pytest.approx(np.mean(inputs.paper["elastic-8x-a3p0-s0"]))
    assert float(steps[0]["baseline_rmse_mean"]) == pytest.approx(np.mean(inputs.paper["baseline-elastic"]))

    # HTML: self-contained, with Table I, every figure, the per-run table, the params and the commit.
    page = (out / "index.html").read_text()
    # The commit recorded at run time (others may commit or edit meanwhile, so not re-read here).
    manifest = json.loads((out / "report_manifest.json").read_text())
    sha, dirty = manifest["git_commit"], manifest["git_dirty"]
    assert not {"generated_utc", "mlflow_run_id"} & set(manifest)  # a DVC output: a function of its inputs
    kind = subprocess.run(["git", "-C", str(REPO), "cat-file", "-t", sha], capture_output=True, text=True).stdout.strip()
    assert kind == "commit" and isinstance(dirty, bool)
    assert f"{sha} ({'dirty working tree' if dirty else 'clean'})" in page
    assert page.count("data:image/png;base64,") == len(FIGURES) and 'src="http' not in page
    assert f"{soft_rl['mean']:.3f} [{soft_rl['ci95'][0]:.3f}, {soft_rl['ci95'][1]:.3f}]" in page
    assert all(run in page for run in EXPERIMENTS)
    # the per-run table: a select run shows the alpha its group chose, marked as chosen
    assert "<td>soft-8x-sel-s2</td><td>alpha_sweep</td><td>soft</td><td>8x</td><td>3 (selected)</td>" in page
    # the per-run table scrolls in its own box (tests/test_offline_plots.py measures it in Chromium)
    assert re.search(r'<div class="scroll">\s*<table class="runs">', page) and ".scroll{overflow-x:auto" in page
    params_text = page.split('<pre id="params">', 1)[1].split("</pre>", 1)[0]
    assert yaml.safe_load(_unescape(params_text)) == yaml.safe_load(inputs.params.read_text())
    body = re.sub(r"data:image/png;base64,[^\"]+", "", page.split("<body>", 1)[1].split("<h2>Parameters</h2>")[0])
    assert "missing" not in body.lower()

    assert manifest["n_missing"] == 0 and manifest["report"]["rl_groups"] == REPORT["rl_groups"]
    assert manifest["inputs"]["selections"] == dict.fromkeys(GROUPS, "ok")
    assert manifest["table1"]["rl_selection"]["soft"]["runs"] == SELECTIONS["soft-8"][1]

    # MLflow: the report's own run, with the page, figures and tables as artifacts.
    client = mlflow_runs.make_client()
    exp = client.get_experiment_by_name("report")
    (run,) = client.search_runs([exp.experiment_id], filter_string="attributes.run_name = 'report-sim'")
    assert run.info.status == "FINISHED" and run.data.tags["git_commit"] == sha
    assert run.info.run_id not in page and "run <code>report-sim</code>" in page  # found by name, not a per-run id
    assert run.data.metrics["table1/soft/rl_mean"] == pytest.approx(soft_rl["mean"])
    assert run.data.metrics["table1/soft/rl_single_ci_lo"] == pytest.approx(table["soft"]["rl"]["single"]["ci95"][0])
    assert run.data.metrics["table1/soft/rl_alpha"] == 3.0
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"index.html", "table1.json", "table1.md", "tracking.json", "plots", *FIGURES} <= artifacts
    assert "Table I soft" in capsys.readouterr().out


def _unescape(text: str) -> str:
    import html

    return html.unescape(text)


# --------------------------------------------------------------------------- bad input


@pytest.mark.slow
def test_missing_and_broken_inputs_show_as_missing(inputs: Inputs, capsys: pytest.CaptureFixture) -> None:
    sim = inputs.eval_dir / "sim"
    (sim / "soft-2x-a2p5-s0.json").unlink()  # a sweep item never evaluated
    text = (sim / "soft-1x-a2p5-s0.json").read_text()
    (sim / "soft-1x-a2p5-s0.json").write_text(text[: len(text) // 2])  # a run killed mid-write
    broken = json.loads((sim / "elastic-8x-a3p0-s0.json").read_text())
    del broken["rmse_per_shape"]
    (sim / "elastic-8x-a3p0-s0.json").write_text(json.dumps(broken))  # the elastic RL runs of Table I: one broken,
    (sim / "elastic-8x-sel-s1.json").unlink()  # the other never evaluated
    one_seed = json.loads((sim / "soft-4x-a2p5-s1.json").read_text())
    one_seed["rmse_mean"] = "nan"
    (sim / "soft-4x-a2p5-s1.json").write_text(json.dumps(one_seed))  # one of two seeds
    (inputs.tracking_dir / "elastic" / "tracking_metrics.json").unlink()
    (inputs.models_dir / "soft-8" / "soft-8x-a1p0-s0" / "metrics.json").write_text("{not json")
    (inputs.models_dir / "soft-8" / "soft-8x-a1p0-s0" / "losses.csv").write_text("step,critic_loss\n20,abc\n")

    assert run_stage(report_stage.main, inputs.argv()) == 0
    out = inputs.out
    table = json.loads((out / "table1.json").read_text())
    assert all(cell["mean"] is None and cell["n_seeds"] == 0 for cell in table["elastic"]["rl"].values())
    assert table["elastic"]["rl_minus_baseline"]["paper"]["mean"] is None
    assert "missing key 'rmse_per_shape'" in table["elastic"]["missing"]["rl"]
    assert "elastic-8x-sel-s1.json: missing (file not found)" in table["elastic"]["missing"]["rl"]
    assert table["elastic"]["baseline"]["paper"]["mean"] == pytest.approx(np.mean(inputs.paper["baseline-elastic"]))
    assert table["soft"]["missing"] == {}
    md = (out / "table1.md").read_text()
    assert "| missing | missing |" in md and "elastic rl:" in md

    aug = read_csv(out / "plots" / "aug_sweep.csv")
    assert [r["ratio"] for r in aug] == ["4", "8"]  # 1x unreadable, 2x absent
    assert aug[0]["n_runs"] == "1" and float(aug[0]["rmse_mean"]) == pytest.approx(np.mean(inputs.paper["soft-4x-a2p5-s0"]))
    assert json.loads((out / "tracking.json").read_text()).keys() == {"soft"}
    for name in FIGURES:
        png_size(out / name)

    page = (out / "index.html").read_text()
    warn = page.split('<div class="warn">', 1)[1].split("</div>", 1)[0]
    assert "8 input(s) missing or unusable" in warn
    for needle in (
        "soft-2x-a2p5-s0.json</code>: missing (file not found)",
        "elastic-8x-sel-s1.json</code>: missing (file not found)",
        "soft-1x-a2p5-s0.json</code>: not valid JSON",
        "elastic-8x-a3p0-s0.json</code>: missing key &#x27;rmse_per_shape&#x27;",
        "soft-4x-a2p5-s1.json</code>: rmse_mean &#x27;nan&#x27; disagrees",
        "tracking_metrics.json</code>: missing (file not found)",
        "soft-8x-a1p0-s0/metrics.json</code>: not valid JSON",
        "losses.csv</code>: non-numeric value",
    ):
        assert needle in warn, needle
    assert page.count('<td class="missing">') >= 10
    manifest = json.loads((out / "report_manifest.json").read_text())
    assert manifest["n_missing"] == 8 and manifest["inputs"]["evaluations"]["soft-2x-a2p5-s0"].startswith("missing")
    assert "missing evaluation soft-2x-a2p5-s0" in capsys.readouterr().err


def test_nothing_reportable_exits_2_without_outputs(
    tmp_path: Path,
    write_params: Callable[..., Path],
    stage_env: dict,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    params = write_params(tmp_path, {"experiments": EXPERIMENTS, "report": REPORT})
    (tmp_path / "eval" / "sim").mkdir(parents=True)
    (tmp_path / "eval" / "sim" / "baseline-soft.json").write_text("")  # present but empty: still nothing usable
    out = tmp_path / "reports"
    argv = ["--params", str(params), "--eval", str(tmp_path / "eval"), "--tracking", str(tmp_path / "none")]
    argv += ["--models", str(tmp_path / "none"), "--out", str(out)]
    monkeypatch.setenv("MLFLOW_TRACKING_URI", stage_env["MLFLOW_TRACKING_URI"])
    code = run_stage(report_stage.main, argv)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    # evaluations (5 per material + runs), training metrics, curves, tracking, a selection.json per train group
    n_inputs = 2 * 5 + 3 * len(EXPERIMENTS) + 2 + len(GROUPS)
    assert len(lines) == 1 and lines[0].startswith(f"error: nothing to report: none of the {n_inputs} inputs is usable")
    assert "baseline-soft.json: not valid JSON" in lines[0]
    assert not out.exists()


@pytest.mark.parametrize(
    ("report", "message"),
    [
        ({"rl_groups": {"soft": "elastic-8"}}, "report.rl_groups.soft: train group 'elastic-8' trains on elastic, not soft"),
        ({"rl_groups": {"soft": "soft-9"}}, "report.rl_groups.soft: no experiments run is in train group 'soft-9' (groups: "),
        ({"rl_groups": {"soft": "soft-8/x"}}, "report.rl_groups.soft: must be a plain name"),
        ({"rl_groups": {"plastic": "soft-8"}}, "report.rl_groups.plastic: unknown material"),
        ({"rl_groups": {}}, "report.rl_groups: must name the RL train group of at least one material"),
        ({"rl_runs": {"soft": "soft-8x-a3p0-s0"}}, "report.rl_runs: unknown key"),  # the key before train groups
        ({"rl_groups": {"soft": "soft-8"}, "modes": "sim"}, "report.modes: unknown key"),
        ({"rl_groups": {"soft": "soft-8"}, "mode": "real"}, "report.mode: must be one of ['sim', 'robot']"),
        ({"rl_groups": {"soft": "soft-8"}, "aug_sweep": {"studies": []}}, "report.aug_sweep.studies: must name"),
    ],
)
def test_bad_report_params_exit_2_naming_the_key(
    report: dict, message: str, tmp_path: Path, write_params: Callable[..., Path], capsys: pytest.CaptureFixture
) -> None:
    params = write_params(tmp_path, {"experiments": EXPERIMENTS, "report": report})
    argv = ["--params", str(params), "--eval", str(tmp_path), "--tracking", str(tmp_path), "--models", str(tmp_path)]
    assert run_stage(report_stage.main, [*argv, "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.startswith(f"error: {message}")
    assert not (tmp_path / "out").exists()


def test_read_evaluation_checks_contents(tmp_path: Path) -> None:
    path = tmp_path / "e.json"
    good = write_evaluation(path, "soft", "p", [0.01, 0.03, 0.02], [[0.02, 0.02, 0.02]])
    ev = read_evaluation(path, "p", "soft", "sim")
    assert not isinstance(ev, Missing) and ev.stats()["mean"] == pytest.approx(0.02) and len(ev.final_shapes) == 3
    assert ev.final_shapes[1].goal.shape == (N_POINTS, 2) and ev.notes == ()
    assert list(ev.protocols) == ["paper", "inversion", "random", "single"]
    assert [(g.episode, g.sequence, g.position, g.rmse_m) for g in ev.protocols["paper"]] == [
        (100 + j, "paper", j, pytest.approx(v)) for j, v in enumerate([0.01, 0.03, 0.02])
    ]
    older = {k: v for k, v in good.items() if k != "protocols"}  # written before protocols had names
    path.write_text(json.dumps(older))
    old = read_evaluation(path, "p", "soft", "sim")
    assert list(old.protocols) == ["paper"] and [g.episode for g in old.protocols["paper"]] == [100, 101, 102]
    assert "no protocols section" in old.notes[-1]

    def variant(**change: Any) -> Missing | Any:
        path.write_text(json.dumps({**good, **change}))
        return read_evaluation(path, "p", "soft", "sim")

    assert "material is 'elastic'" in variant(material="elastic").reason
    assert "mode is 'robot'" in variant(mode="robot").reason
    assert "not a non-empty list" in variant(rmse_per_shape=[0.01, None, 0.02]).reason
    assert "not a non-empty list" in variant(rmse_per_shape=[]).reason
    assert "rmse_max" in variant(rmse_max=0.5).reason
    no_shapes = variant(final_shapes=[{"goal": [0.0] * 5, "reached": [0.0] * 36}])
    assert not isinstance(no_shapes, Missing) and no_shapes.final_shapes == () and "final_shapes[0]" in no_shapes.notes[0]
    path.write_text("[1, 2]")
    assert "not a JSON object" in read_evaluation(path, "p", "soft", "sim").reason
    assert "file not found" in read_evaluation(tmp_path / "absent.json", "p", "soft", "sim").reason


@pytest.mark.slow
def test_run_without_losses_csv_has_a_missing_curve_even_with_mlflow_losses(
    inputs: Inputs, store: str, capsys: pytest.CaptureFixture
) -> None:
    """The report reads only files DVC tracks: an MLflow train run's loss history is not a fallback."""
    run_name = "soft-1x-a2p5-s0"
    (inputs.models_dir / "soft-1" / run_name / LOSSES_FILE).unlink()
    with mlflow_runs.stage_run("train", "aug_sweep", run_name, {"material": "soft", "ratio": 1, "alpha": 2.5}) as run:
        for step in (20, 40, 60):
            run.log_metrics({"losses/critic_loss": 1.0 / step}, step=step)

    data = collect_inputs(
        load_report_params(Params.read(inputs.params)), InputPaths(inputs.eval_dir, inputs.tracking_dir, inputs.models_dir)
    )
    curve = data.curves[run_name]
    assert isinstance(curve, Missing) and curve.path == inputs.models_dir / "soft-1" / run_name / LOSSES_FILE
    assert curve.reason == "missing (file not found)"
    assert [name for name, v in data.curves.items() if isinstance(v, Missing)] == [run_name]
    assert not isinstance(data.train[run_name], Missing)  # its metrics.json is still read
    assert all(not isinstance(v, Missing) for v in data.evaluations.values())

    assert run_stage(report_stage.main, inputs.argv()) == 0
    curves = read_csv(inputs.out / "plots" / "training_curves.csv")
    assert {r["run"] for r in curves} == set(EXPERIMENTS) - {run_name}
    assert not (inputs.out / "plots" / "training" / f"{run_name}.csv").exists()
    manifest = json.loads((inputs.out / "report_manifest.json").read_text())
    assert manifest["n_missing"] == 1
    curve_path = inputs.models_dir / "soft-1" / run_name / LOSSES_FILE
    assert manifest["inputs"]["curves"][run_name] == f"missing (file not found) ({curve_path})"
    assert f"missing training curve {run_name}" in capsys.readouterr().err


def test_experiment_with_alpha_zero_is_refused_naming_the_key(
    tmp_path: Path, write_params: Callable[..., Path], capsys: pytest.CaptureFixture
) -> None:
    """The report loads experiments with pipeline.train.runs, as train does: TD3+BC needs alpha > 0."""
    experiments = {**EXPERIMENTS, "soft-8x-a0-s0": {**EXPERIMENTS["soft-8x-a3p0-s0"], "alpha": 0}}
    params = write_params(tmp_path, {"experiments": experiments, "report": REPORT})
    with pytest.raises(ConfigError, match=r"^experiments\.soft-8x-a0-s0\.alpha: must be > 0 or 'select', got 0"):
        load_report_params(Params.read(params))

    argv = ["--params", str(params), "--eval", str(tmp_path), "--tracking", str(tmp_path), "--models", str(tmp_path)]
    assert run_stage(report_stage.main, [*argv, "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.startswith("error: experiments.soft-8x-a0-s0.alpha: must be > 0")
    assert not (tmp_path / "out").exists()
    # The same entry with alpha > 0 loads: the refusal is about alpha alone.
    experiments["soft-8x-a0-s0"]["alpha"] = 0.5
    loaded = load_report_params(Params.read(write_params(tmp_path, {"experiments": experiments, "report": REPORT})))
    assert loaded.experiments["soft-8x-a0-s0"].alpha == 0.5


# --------------------------------------------------------------------------- Table I's RL: the train stage's selection


@pytest.mark.slow
def test_table1_pools_exactly_the_runs_of_selection_json(inputs: Inputs, store: str) -> None:
    """train@soft-8 chose alpha 1 on selection goals; on the test goals alpha 3 is best (build_inputs).
    The report follows the file: it pools exactly the runs listed there and chooses nothing itself."""
    runs = ["soft-8x-a1p0-s0", "soft-8x-sel-s2"]
    doc = selection_doc("soft-8", 1.0, runs)
    write_selection(inputs.models_dir, "soft-8", doc)
    test_means = {r: np.mean(inputs.paper[r]) for r in ("soft-8x-a1p0-s0", "soft-8x-a2p5-s0", "soft-8x-a3p0-s0")}
    assert min(test_means, key=test_means.get) == "soft-8x-a3p0-s0"  # the test goals would pick alpha 3

    assert run_stage(report_stage.main, inputs.argv()) == 0
    table = json.loads((inputs.out / "table1.json").read_text())
    soft = table["soft"]
    assert soft["runs"]["rl"] == runs and soft["missing"] == {}
    assert soft["rl_selection"] == {
        "group": "soft-8",
        **{k: doc[k] for k in ("alpha", "ratio", "strategy", "runs", "source", "candidates", "notes")},
    }
    pooled = [v for r in runs for v in inputs.paper[r]]
    assert soft["rl"]["paper"]["mean"] == pytest.approx(np.mean(pooled)) and soft["rl"]["paper"]["n_seeds"] == 2
    assert soft["rl_minus_baseline"]["paper"]["n_seeds"] == [2, 1]
    assert table["elastic"]["runs"]["rl"] == SELECTIONS["elastic-8"][1]  # the other group's file, unchanged
    md = (inputs.out / "table1.md").read_text()
    assert "RL (8x, α=1, 2 seeds)" in md and "RL runs: soft-8x-a1p0-s0, soft-8x-sel-s2 (train group soft-8, α = 1" in md
    page = (inputs.out / "index.html").read_text()
    assert "<td>soft-8x-sel-s2</td><td>alpha_sweep</td><td>soft</td><td>8x</td><td>1 (selected)</td>" in page
    alpha = read_csv(inputs.out / "plots" / "alpha_sweep.csv")
    assert [(r["alpha"], r["n_runs"]) for r in alpha] == [("1", "1"), ("2.5", "1"), ("3", "2")]  # no select run in it
    manifest = json.loads((inputs.out / "report_manifest.json").read_text())
    assert manifest["table1"]["rl_selection"]["soft"]["alpha"] == 1.0


@pytest.mark.parametrize(("damage", "reason"), [("absent", "missing (file not found)"), ("truncated", "not valid JSON")])
@pytest.mark.slow
def test_missing_selection_json_renders_a_missing_rl_cell_naming_the_file(
    damage: str, reason: str, inputs: Inputs, store: str, capsys: pytest.CaptureFixture
) -> None:
    path = inputs.models_dir / "soft-8" / SELECTION_FILE
    if damage == "absent":
        path.unlink()
    else:
        path.write_text(path.read_text()[:40])

    assert run_stage(report_stage.main, inputs.argv()) == 0
    out = inputs.out
    table = json.loads((out / "table1.json").read_text())
    soft = table["soft"]
    assert soft["runs"]["rl"] == [] and all(c["mean"] is None and c["n_seeds"] == 0 for c in soft["rl"].values())
    assert soft["rl_minus_baseline"]["paper"]["mean"] is None
    assert soft["rl_selection"]["alpha"] is None and soft["rl_selection"]["group"] == "soft-8"
    assert set(soft["missing"]) == {"rl"}
    assert soft["missing"]["rl"].startswith(f"selection of train group soft-8: {path}: {reason}")
    assert soft["baseline"]["paper"]["mean"] == pytest.approx(np.mean(inputs.paper["baseline-soft"]))
    assert table["elastic"]["missing"] == {} and table["elastic"]["rl"]["paper"]["n_seeds"] == 2
    md = (out / "table1.md").read_text()
    assert "| RL (8x, no α, 0 seeds) | missing | missing | missing | missing |" in md
    assert f"- soft rl: selection of train group soft-8: {path}: {reason}" in md
    for name in FIGURES:
        png_size(out / name)
    page = (out / "index.html").read_text()
    warn = page.split('<div class="warn">', 1)[1].split("</div>", 1)[0]
    assert "1 input(s) missing or unusable" in warn and f"selection soft-8: <code>{path}</code>: {reason}" in warn
    assert "<td>soft-8x-sel-s2</td><td>alpha_sweep</td><td>soft</td><td>8x</td><td>select</td>" in page
    manifest = json.loads((out / "report_manifest.json").read_text())
    assert manifest["n_missing"] == 1 and manifest["inputs"]["selections"]["soft-8"].startswith("missing")
    client = mlflow_runs.make_client()
    exp_id = client.get_experiment_by_name("report").experiment_id  # the store is shared: this test's run is the last
    run = client.search_runs([exp_id], "attributes.run_name = 'report-sim'", order_by=["attributes.start_time DESC"])[0]
    assert "table1/soft/rl_alpha" not in run.data.metrics and run.data.metrics["table1/elastic/rl_alpha"] == 3.0
    captured = capsys.readouterr()
    assert "Table I soft (RL: none; train group soft-8: its selection is missing" in captured.out
    assert f"missing selection soft-8: {path}" in captured.err


@pytest.mark.slow
def test_selection_json_listing_a_run_not_in_experiments_is_reported(inputs: Inputs) -> None:
    path = write_selection(inputs.models_dir, "soft-8", selection_doc("soft-8", 3.0, ["soft-8x-a3p0-s0", "soft-8x-a3p0-s9"]))
    assert run_stage(report_stage.main, inputs.argv()) == 0
    soft = json.loads((inputs.out / "table1.json").read_text())["soft"]
    why = "runs lists run 'soft-8x-a3p0-s9', which is not in experiments (train group soft-8 has: soft-8x-a2p5-s0, "
    assert soft["missing"]["rl"].startswith(f"selection of train group soft-8: {path}: {why}")
    assert soft["runs"]["rl"] == [] and soft["rl"]["paper"]["mean"] is None  # not the one listed run that exists
    page = _unescape((inputs.out / "index.html").read_text())
    assert f"selection soft-8: <code>{path}</code>: {why}" in page


def _variant(doc: dict[str, Any], change: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in {**doc, **change}.items() if v != "DROP"}


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"group": "soft-4"}, "group is 'soft-4', expected 'soft-8'"),
        ({"material": "elastic"}, "material is 'elastic', expected 'soft'"),
        ({"ratio": 4}, "ratio is 4, expected 8"),
        ({"strategy": "inter"}, "strategy is 'inter', expected 'intra'"),
        (
            {"goal_split": "test"},
            "goal_split is 'test', not 'train' or 'val': the α must be chosen on training or validation goals",
        ),
        ({"goal_split": "DROP"}, "goal_split is None, not 'train' or 'val'"),
        ({"runs": "DROP"}, "missing key 'runs'"),
        ({"alpha": 0}, "alpha is 0, not a number > 0"),
        ({"alpha": "3"}, "alpha is '3', not a number > 0"),
        ({"alpha": None}, "alpha is null but runs lists soft-8x-a3p0-s0"),
        (
            {"alpha": None, "runs": [], "selected_runs": []},
            "alpha is null (nothing chosen) but experiments has select runs in soft-8: soft-8x-sel-s2",
        ),
        ({"runs": []}, "runs is empty although alpha 3 was chosen"),
        ({"runs": "soft-8x-a3p0-s0"}, "runs is not a list of run names"),
        (
            {"runs": ["soft-8x-a3p0-s0", "soft-4x-a2p5-s0"]},
            "runs lists run 'soft-4x-a2p5-s0', which is in train group soft-4, not soft-8",
        ),
        (
            {"runs": ["soft-8x-a1p0-s0", "soft-8x-sel-s2"]},
            "runs lists 'soft-8x-a1p0-s0', which trains at α=1, not the chosen α=3",
        ),
        (
            {"runs": ["soft-8x-a3p0-s0", "soft-8x-a3p0-s0"]},
            "runs lists 'soft-8x-a3p0-s0' and 'soft-8x-a3p0-s0', both seed 0: Table I pools one run per seed",
        ),
        ({"selected_runs": ["soft-8x-a3p0-s1"]}, "selected_runs lists 'soft-8x-a3p0-s1', which is not a select run"),
        (
            {"selected_runs": ["elastic-8x-sel-s1"]},
            "selected_runs lists run 'elastic-8x-sel-s1', which is in train group elastic-8",
        ),
        ({"candidates": [{"alpha": 3.0, "runs": ["nope"]}]}, "candidates[0].runs lists run 'nope', which is not in experiments"),
        ({"candidates": {"3.0": []}}, "candidates is not a list of objects"),
    ],
)
def test_read_rl_choice_checks_the_file_against_experiments(
    change: dict[str, Any], reason: str, tmp_path: Path, write_params: Callable[..., Path]
) -> None:
    params = load_report_params(Params.read(write_params(tmp_path, {"experiments": EXPERIMENTS, "report": REPORT})))
    good = selection_doc("soft-8", *SELECTIONS["soft-8"])
    path = write_selection(tmp_path / "models", "soft-8", _variant(good, change))
    got = read_rl_choice(tmp_path / "models", params, "soft-8")
    assert isinstance(got, Missing) and got.path == path and got.reason.startswith(reason), got


def test_read_rl_choice_reads_what_the_train_stage_chose(tmp_path: Path, write_params: Callable[..., Path]) -> None:
    params = load_report_params(Params.read(write_params(tmp_path, {"experiments": EXPERIMENTS, "report": REPORT})))
    models = tmp_path / "models"
    doc = selection_doc("soft-8", *SELECTIONS["soft-8"])
    write_selection(models, "soft-8", doc)
    choice = read_rl_choice(models, params, "soft-8")
    assert choice == RlChoice(
        "soft", 8.0, "intra", 3.0, tuple(SELECTIONS["soft-8"][1]), "train-goal evaluations", tuple(doc["candidates"])
    )
    assert [c["alpha"] for c in choice.candidates] == [1.0, 2.5, 3.0]
    # chosen on a validation split (ingest.n_val_episodes > 0): as good a file, and Table I's note says so
    write_selection(models, "soft-8", {**doc, "goal_split": "val", "source": "val-goal evaluations"})
    on_val = read_rl_choice(models, params, "soft-8")
    assert isinstance(on_val, RlChoice) and on_val.source == "val-goal evaluations" and on_val.runs == choice.runs
    assert "on validation goals (val-goal evaluations)" in selection_text({"group": "soft-8", **on_val.as_json()})
    # a select run left out of runs (its seed taken by a numeric run at alpha) but in selected_runs: fine
    write_selection(models, "soft-8", selection_doc("soft-8", 3.0, ["soft-8x-a3p0-s0", "soft-8x-a3p0-s1"]))
    fine = read_rl_choice(models, params, "soft-8")
    assert isinstance(fine, RlChoice) and fine.runs == ("soft-8x-a3p0-s0", "soft-8x-a3p0-s1") and fine.notes == ()
    # a select run of experiments the file does not list at all (trained before it was added): a note, not an error
    stale_doc = {**selection_doc("soft-8", 3.0, ["soft-8x-a3p0-s0", "soft-8x-a3p0-s1"]), "selected_runs": []}
    write_selection(models, "soft-8", stale_doc)
    stale = read_rl_choice(models, params, "soft-8")
    assert isinstance(stale, RlChoice) and stale.runs == ("soft-8x-a3p0-s0", "soft-8x-a3p0-s1")
    assert stale.notes == ("select run(s) of experiments not in selection.json: soft-8x-sel-s2 (stale file?)",)
    # a group without select runs: no alpha, no runs, still a valid file
    write_selection(models, "soft-4", selection_doc("soft-4"))
    none = read_rl_choice(models, params, "soft-4")
    assert isinstance(none, RlChoice) and (none.alpha, none.runs, none.source) == (None, (), "no selection")
    assert "file not found" in read_rl_choice(models, params, "soft-2").reason
    (models / "soft-8" / SELECTION_FILE).write_text("[1]")
    assert "not a JSON object" in read_rl_choice(models, params, "soft-8").reason


@pytest.mark.slow
def test_rl_group_without_select_runs_has_a_missing_rl_cell(inputs: Inputs) -> None:
    """report.rl_groups naming a group whose train stage selected nothing (no select runs): said so, no crash."""
    params = yaml.safe_load(inputs.params.read_text())
    params["report"]["rl_groups"]["soft"] = "soft-4"
    inputs.params.write_text(yaml.safe_dump(params))
    assert run_stage(report_stage.main, inputs.argv()) == 0
    soft = json.loads((inputs.out / "table1.json").read_text())["soft"]
    assert soft["runs"]["rl"] == [] and soft["rl"]["paper"]["mean"] is None
    assert soft["missing"]["rl"] == "train group soft-4 chose no RL runs (no selection: it has no select runs)"
    assert soft["rl_selection"]["source"] == "no selection" and soft["rl_selection"]["ratio"] == 4.0
    assert "(train group soft-4 selected no α (no selection))" in (inputs.out / "table1.md").read_text()


@pytest.mark.slow
def test_report_opens_no_selection_goal_evaluation(inputs: Inputs, monkeypatch: pytest.MonkeyPatch) -> None:
    """Table I's alpha is chosen by train@<group>: the report reads no selection-goal evaluation
    (reports/eval/sim-train is not an input any more, even where such files lie) and no flag names one."""
    import builtins
    import pathlib

    decoy = inputs.eval_dir / "sim-train"
    for run in EXPERIMENTS:  # training-goal evaluations that would choose alpha 1 if they were read
        err = 0.01 if "a1p0" in run else 0.05
        write_evaluation(decoy / f"{run}.json", "soft", run, [err] * 8, [[err] * 8] * 4, extra={"goal_split": "train"})
    opened: list[Path] = []
    real_open, real_path_open = builtins.open, pathlib.Path.open

    def spy_open(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if isinstance(file, str | Path) and not set(mode) & set("wax+"):
            opened.append(Path(file).resolve())
        return real_open(file, mode, *args, **kwargs)

    def spy_path_open(self: Path, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if not set(mode) & set("wax+"):
            opened.append(self.resolve())
        return real_path_open(self, mode, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", spy_open)
    monkeypatch.setattr(pathlib.Path, "open", spy_path_open)
    assert run_stage(report_stage.main, inputs.argv()) == 0
    monkeypatch.undo()

    root = inputs.root.resolve()
    evals = inputs.eval_dir.resolve()

    def output(p: Path) -> bool:  # reports/<file>: read back only to log it as an MLflow artifact
        return p.is_relative_to(inputs.out.resolve()) and not p.is_relative_to(evals)

    read = {p for p in opened if p.is_relative_to(root) and not output(p)}
    models, sim = inputs.models_dir.resolve(), evals / "sim"
    expected = {inputs.params.resolve()}
    policies = ("baseline", "do_nothing", "end_pose_replay", "replay", "sim_planner")
    expected |= {sim / f"{p}-{m}.json" for m in ("soft", "elastic") for p in policies}
    expected |= {sim / f"{r}.json" for r in EXPERIMENTS}
    expected |= {models / run_group(r) / r / f for r in EXPERIMENTS for f in (METRICS_FILE, LOSSES_FILE)}
    expected |= {models / g / SELECTION_FILE for g in GROUPS}
    expected |= {(inputs.tracking_dir / m / "tracking_metrics.json").resolve() for m in TRACKING}
    assert read == expected and not any(p.is_relative_to(decoy.resolve()) for p in opened)
    table = json.loads((inputs.out / "table1.json").read_text())
    assert table["soft"]["rl_selection"]["alpha"] == 3.0 and table["soft"]["runs"]["rl"] == SELECTIONS["soft-8"][1]

    # The flag that pointed the report at training-goal evaluations is gone.
    with pytest.raises(SystemExit) as exit_info:
        run_stage(report_stage.main, [*inputs.argv(), "--train-eval", str(decoy)])
    assert exit_info.value.code == 2
    shutil.rmtree(decoy)
    assert run_stage(report_stage.main, inputs.argv()) == 0  # and nothing misses the folder


def _params(folder: Path, source: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(source, folder / "params.yaml")
    return folder / "params.yaml"
