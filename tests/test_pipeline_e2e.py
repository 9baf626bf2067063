"""End to end: `dvc repro` of the tiny profile on a copy of the repo (the
session's shared baseline, tests/tiny_repo.py), then a parameter edit that
must rerun exactly the stages depending on it."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from pipeline.rawlog.contract import LogConfig, LogReader, pose_from_msg
from tests.tiny_repo import VENV_BIN, TinyBaseline, base_env, copy_repo, run

pytestmark = pytest.mark.slow


def ran_stages(output: str) -> set[str]:
    return set(re.findall(r"Running stage '([^']+)'", output))


@pytest.fixture(scope="module")
def tiny_repo(tiny_baseline: TinyBaseline, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str], str]:
    """This module's copy of the session's reproduced tiny baseline (tests/tiny_repo.py)."""
    root = copy_repo(tiny_baseline.root, tmp_path_factory.mktemp("e2e") / "repo")
    return root, base_env(MLFLOW_TRACKING_URI=f"sqlite:///{root}/mlflow.db"), tiny_baseline.output


def test_tiny_profile_runs_every_stage(tiny_repo: tuple[Path, dict[str, str], str]) -> None:
    root, _, output = tiny_repo
    stages = ran_stages(output)
    names = {s.split("@")[0] for s in stages}
    expected = {"collect", "ingest", "track", "augment", "train", "baseline", "evaluate_sim", "evaluate_robot"}
    dvc_stages = set(yaml.safe_load((root / "dvc.yaml").read_text())["stages"])
    assert expected <= names and names == dvc_stages
    params = yaml.safe_load((root / "params.yaml").read_text())
    for material in params["materials"]:
        assert len(list((root / "raw/sim" / material).glob("episode_*.mcap"))) == params["collect"]["n_episodes"]
        info = json.loads((root / "processed" / material / "tracked/meta/info.json").read_text())
        assert len(info["split"]["test"]) == params["ingest"]["n_test_episodes"]
        metrics = json.loads((root / "processed" / material / "tracking_metrics.json").read_text())
        assert metrics["mean_mm"] < 3.0 and metrics["p95_mm"] < 10.0
    for run_name, spec in params["experiments"].items():
        group = f"{spec['material']}-{spec['ratio']}"
        assert (root / "processed/models" / group / run_name / "policy.pt").stat().st_size > 0
        result = json.loads((root / "reports/eval/sim" / f"{run_name}.json").read_text())
        assert len(result["rmse_per_shape"]) == params["evaluate"]["n_shapes"]
        assert 0.0 < result["rmse_mean"] < 0.5
        in_table = run_name in json.loads((root / "processed/models" / group / "table_runs.json").read_text())["runs"]
        table_runs = json.loads((root / "processed/models" / group / "table_runs.json").read_text())["runs"]
        assert table_runs == json.loads((root / "processed/models" / group / "selection.json").read_text())["runs"]
        # Table I's runs run every protocol under every rollout seed; the sweep points the lighter set
        protocols = (
            params["evaluate"]["protocols"] if in_table else params["evaluate"].get("sweep_protocols", ["paper", "inversion"])
        )
        assert set(result["protocols"]) == set(protocols)
        seeds = params["evaluate"]["rollout_seeds"] if in_table else 1
        assert result["rollout_seeds"] == seeds
        assert {g["rollout_seed"] for g in result["protocols"]["paper"]["goals"]} == set(range(seeds))
    for group in params["train_groups"]:
        selection = json.loads((root / "processed/models" / group / "selection.json").read_text())
        select_runs = [
            r for r, s in params["experiments"].items() if s["alpha"] == "select" and f"{s['material']}-{s['ratio']}" == group
        ]
        assert selection["selected_runs"] == select_runs
        for run_name in select_runs:
            config = json.loads((root / "processed/models" / group / run_name / "config.json").read_text())
            assert config["run"]["alpha"] == selection["alpha"]
    for material in params["materials"]:
        chosen = json.loads((root / "reports/selection" / f"{material}.json").read_text())["selected"]
        baseline = json.loads((root / "reports/eval/sim" / f"baseline-{material}.json").read_text())
        assert baseline["selection"]["k_per_m"] == chosen["k_per_m"]
        for policy in ("do_nothing", "end_pose_replay"):
            assert json.loads((root / "reports/eval/sim" / f"{policy}-{material}.json").read_text())["rmse_mean"] > 0
    for run_name in params["robot_runs"]:
        assert json.loads((root / "reports/eval/robot" / f"{run_name}.json").read_text())["mode"] == "robot"
    assert (root / "reports/index.html").stat().st_size > 0
    table = json.loads((root / "reports/table1.json").read_text())
    assert set(table) == set(params["materials"])
    methods = ("rl", "baseline", "do_nothing", "end_pose_replay", "replay", "sim_planner")
    for material, entry in table.items():
        for method in methods:
            for protocol, cell in entry[method].items():
                if cell["n_goals"]:  # every scored cell says how many runs and rollout seeds it pools
                    runs = len(entry["runs"]["rl"]) if method == "rl" else 1
                    counts = (cell["n_runs"], cell["n_rollout_seeds"], cell["n_seeds"])
                    assert counts == (runs, params["evaluate"]["rollout_seeds"], runs * params["evaluate"]["rollout_seeds"]), (
                        material,
                        method,
                        protocol,
                        counts,
                    )


def _poses(log: Path, topics: Any) -> dict[str, list[np.ndarray]]:
    out: dict[str, list[np.ndarray]] = {t: [] for t in (topics.left_pose, topics.right_pose, topics.left_cmd, topics.right_cmd)}
    for m in LogReader(log, topics):
        if m.topic in out:
            out[m.topic].append(pose_from_msg(m.msg))
    return out


def test_every_evaluation_log_keeps_the_stretch_limit(tiny_repo: tuple[Path, dict[str, str], str]) -> None:
    """No log of any policy (trained, servo, references, planner; sim and robot) has grippers farther
    apart than rig.max_gripper_distance_m: commanded or measured."""
    root, _, _ = tiny_repo
    params = yaml.safe_load((root / "params.yaml").read_text())
    limit = params["rig"]["max_gripper_distance_m"]
    topics = LogConfig().topics
    logs = sorted((root / "processed/eval_logs").glob("*/*/*.mcap"))
    policies = {log.parent.name.split("-")[0] for log in logs}
    assert {"baseline", "do_nothing", "end_pose_replay", "replay", "sim_planner"} <= policies and len(logs) > 20
    widest = 0.0
    for log in logs:
        poses = _poses(log, topics)
        for a, b in ((topics.left_pose, topics.right_pose), (topics.left_cmd, topics.right_cmd)):
            d = np.linalg.norm(np.array(poses[a])[:, :2] - np.array(poses[b])[:, :2], axis=1)
            widest = max(widest, float(d.max()))
            assert d.max() <= limit + 1e-9, (log, a, float(d.max()))
    assert widest > limit - 0.01  # the start is at the limit: the check is not vacuous


def test_replay_reaches_its_goals_and_the_planner_bounds_every_policy(tiny_repo: tuple[Path, dict[str, str], str]) -> None:
    """from_source: replaying a goal's recorded commands from its recorded start reaches it within 2 mm
    (rollout seed 0; the rig is deterministic), and the simulator planner is, on average, at least as good
    as every other policy there."""
    root, _, _ = tiny_repo
    params = yaml.safe_load((root / "params.yaml").read_text())
    for material in params["materials"]:

        def goals(name: str) -> list[dict[str, Any]]:
            return json.loads((root / "reports/eval/sim" / f"{name}.json").read_text())["protocols"]["from_source"]["goals"]

        replay = goals(f"replay-{material}")
        assert len(replay) == params["evaluate"]["n_from_source_goals"] * params["evaluate"]["rollout_seeds"]
        for g in replay:
            if g["rollout_seed"] == 0:
                assert g["rmse_m"] <= 0.002, (material, g)
        planner = np.mean([g["rmse_m"] for g in goals(f"sim_planner-{material}")])
        others = [f"{p}-{material}" for p in ("baseline", "do_nothing", "end_pose_replay", "replay")]
        others += [
            r
            for r, s in params["experiments"].items()
            if s["material"] == material and (root / "reports/eval/sim" / f"{r}.json").exists()
        ]
        for name in others:
            result = json.loads((root / "reports/eval/sim" / f"{name}.json").read_text())
            if "from_source" in result["protocols"]:
                assert planner <= np.mean([g["rmse_m"] for g in result["protocols"]["from_source"]["goals"]]) + 1e-12, name


def _leaves(obj: object) -> list[object]:
    return [x for v in obj.values() for x in _leaves(v)] if isinstance(obj, dict) else [obj]


def test_dvc_metrics_show_lists_the_headline_only(tiny_repo: tuple[Path, dict[str, str], str]) -> None:
    """`dvc metrics show` (and so `dvc exp show`) lists reports/headline.json alone, a few dozen numbers:
    per material RL, baseline and do-nothing on each protocol, RL - baseline with its CI, tracking error."""
    root, env, _ = tiny_repo
    shown = json.loads(run([str(VENV_BIN / "dvc"), "metrics", "show", "--json"], root, env).stdout)
    (workspace,) = shown.values()  # DVC 3 keys the workspace as ""
    files = workspace["data"]
    assert set(files) == {"reports/headline.json"}, sorted(files)
    values = _leaves(files["reports/headline.json"]["data"])
    assert len(values) <= 80 and all(isinstance(v, float) for v in values), values
    headline = json.loads((root / "reports/headline.json").read_text())
    table = json.loads((root / "reports/table1.json").read_text())
    params = yaml.safe_load((root / "params.yaml").read_text())
    assert set(headline) == set(params["materials"])
    for material, h in headline.items():
        tracking = json.loads((root / "processed" / material / "tracking_metrics.json").read_text())
        assert (h["tracking_mean_mm"], h["tracking_p95_mm"]) == (tracking["mean_mm"], tracking["p95_mm"])
        assert h["rl_alpha"] == table[material]["rl_selection"]["alpha"] > 0
        for protocol in params["evaluate"]["protocols"]:
            cell = h[protocol]
            for method in ("rl", "baseline", "do_nothing"):
                assert cell[method] == table[material][method][protocol]["mean"] > 0, (material, protocol, method)
            diff = table[material]["rl_minus_baseline"][protocol]
            assert cell["rl_minus_baseline"] == diff["mean"]
            assert cell["rl_minus_baseline_ci_lo"] <= cell["rl_minus_baseline"] <= cell["rl_minus_baseline_ci_hi"]


def test_alpha_edit_reruns_only_dependent_stages(tiny_repo: tuple[Path, dict[str, str], str]) -> None:
    root, env, _ = tiny_repo
    dvc = str(VENV_BIN / "dvc")
    status = json.loads(run([dvc, "status", "--json"], root, env).stdout or "{}")
    assert status == {}, f"pipeline not up to date after repro: {status}"

    params_path = root / "params.yaml"
    params = yaml.safe_load(params_path.read_text())
    edited = "soft-2x-a3p0-s0"
    assert params["experiments"][edited]["alpha"] == 3.0
    params["experiments"][edited]["alpha"] = 3.5
    params_path.write_text(yaml.safe_dump(params, sort_keys=False))

    status = json.loads(run([dvc, "status", "--json"], root, env).stdout)
    # Stale now: every train group (they all read `experiments`; the unchanged
    # ones keep their model folders, see below) and the report, which reads
    # the run's alpha (the alpha-sweep axis). Nothing else depends on it.
    groups = set(params["train_groups"])
    assert set(status) == {f"train@{g}" for g in groups} | {"report"}

    spec = params["experiments"][edited]
    group = f"{spec['material']}-{spec['ratio']}"
    selection_path = root / "processed/models" / group / "selection.json"
    alpha_before = json.loads(selection_path.read_text())["alpha"]
    output = run([dvc, "repro"], root, env, timeout=900)
    rerun = ran_stages(output.stdout + output.stderr)
    alpha_after = json.loads(selection_path.read_text())["alpha"]
    robot_runs = params["robot_runs"]
    # Only the edited run is retrained, so only its evaluation reruns; the select
    # runs of its group follow if the alpha chosen on selection goals moved.
    followers = [edited]
    if alpha_after != alpha_before:
        followers += [
            r for r, s in params["experiments"].items() if s["alpha"] == "select" and f"{s['material']}-{s['ratio']}" == group
        ]
    expected = {f"train@{g}" for g in groups} | {f"evaluate_sim@{r}" for r in followers} | {"report"}
    expected |= {f"evaluate_robot@{r}" for r in followers if r in robot_runs}
    assert rerun == expected
    config = json.loads((root / "processed/models" / group / edited / "config.json").read_text())
    assert config["run"]["alpha"] == 3.5
    assert json.loads(run([dvc, "status", "--json"], root, env).stdout or "{}") == {}


def test_mcap_reader_change_marks_every_scored_stage_dirty(tiny_repo: tuple[Path, dict[str, str], str]) -> None:
    """Evaluation scores come from the MCAP logs decoded by pipeline/rawlog/contract.py's LogReader:
    a change there must make every evaluation (and ingest, which reads the same way) stale."""
    root, env, _ = tiny_repo
    dvc = str(VENV_BIN / "dvc")
    logs = root / "pipeline" / "rawlog" / "contract.py"
    original = logs.read_bytes()
    try:
        logs.write_bytes(original + b"\n# a reader change\n")
        status = json.loads(run([dvc, "status", "--json"], root, env).stdout)
        params = yaml.safe_load((root / "params.yaml").read_text())
        expected = {f"evaluate_sim@{r}" for r in params["experiments"]}
        expected |= {f"evaluate_robot@{r}" for r in params["robot_runs"]}
        expected |= {f"{stage}@{m}" for stage in ("baseline", "ingest", "collect") for m in params["materials"]}
        assert expected <= set(status), f"not marked stale: {sorted(expected - set(status))}"
        for stage in expected:
            changed = [c for c in status[stage] if isinstance(c, dict) and "changed deps" in c]
            assert changed and "pipeline/rawlog/contract.py" in changed[0]["changed deps"], (stage, status[stage])
    finally:
        logs.write_bytes(original)
    assert json.loads(run([dvc, "status", "--json"], root, env).stdout or "{}") == {}
