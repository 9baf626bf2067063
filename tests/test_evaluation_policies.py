"""pipeline.evaluation.policies: loading a trained actor, the model's run spec, and the
two reference policies (unit tests, then a real rollout of each on the sim)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.mdp import make_observation
from pipeline.core.shape import rmse
from pipeline.core.workspace import poses_to_action
from pipeline.evaluation.config import EvaluationError, PolicyError
from pipeline.evaluation.evaluate import evaluate_policy
from pipeline.evaluation.policies import (
    EndPoseReplay,
    do_nothing,
    load_policy,
    read_model_info,
    reference_source,
    train_info,
    trained_source,
)
from pipeline.evaluation.protocol import load_goal_pool
from pipeline.train.runs import WEIGHTS_FILE
from tests.evalfixtures import arc, decode, end_poses, goal_seeking_action, out_paths, save_policy, tiny_configs


def test_policy_file_errors_name_the_file(tmp_path: Path) -> None:
    """Missing, broken or mismatched model files: one PolicyError naming the file (the data checks
    themselves are tests/test_policy_data.py's)."""
    with pytest.raises(PolicyError, match=r"missing[/\\]policy_weights.npz: policy weights not found"):
        load_policy(tmp_path / "missing")
    garbage = save_policy(tmp_path / "garbage")
    (garbage / WEIGHTS_FILE).write_bytes(b"not an npz archive")
    with pytest.raises(PolicyError, match=r"garbage[/\\]policy_weights.npz: sha256 differs"):
        load_policy(garbage)
    no_entry = save_policy(tmp_path / "no_entry")
    (no_entry / "config.json").write_text(json.dumps({"run": {"run": "x"}}))
    with pytest.raises(PolicyError, match=r"no_entry[/\\]config.json: no 'policy' entry"):
        load_policy(no_entry)
    wrong = save_policy(tmp_path / "wrong")
    config = json.loads((wrong / "config.json").read_text())
    config["policy"]["hidden_units"] = 13
    (wrong / "config.json").write_text(json.dumps(config))
    with pytest.raises(
        PolicyError, match=r"wrong[/\\]policy_weights.npz: layer0.weight is float32 \(12, 78\), expected float32 \(13, 78\)"
    ):
        load_policy(wrong)
    ok = save_policy(tmp_path / "ok")
    (ok / "policy.pt").write_bytes(b"never read")
    assert load_policy(ok / "policy.pt").model == ok  # a file names its folder


def test_a_trained_source_loads_its_actor_lazily_and_records_the_run_spec(tmp_path: Path) -> None:
    spec = {"run": "soft-aug8-s0", "material": "soft", "ratio": 8.0, "alpha": 2.5, "seed": 0, "strategy": "intra", "study": "s"}
    model = save_policy(tmp_path / "m", {"run": spec, "mlflow_run_id": "abc", "git": {"commit": "x"}})
    info = read_model_info(model)
    assert info["run_name"] == "soft-aug8-s0" and info["mlflow_run_id"] == "abc" and "git" not in info
    assert train_info(info) == {"ratio": 8.0, "alpha": 2.5, "seed": 0, "study": "s", "strategy": "intra"}
    source = trained_source("soft-aug8-s0", model, "soft", info)
    assert (source.name, source.material, source.info["model"]) == ("soft-aug8-s0", "soft", str(model))
    obs = make_observation(arc(0.03), arc(0.0), np.array([0.5, 0.23, 0.0]), np.array([0.5, -0.23, 0.0]))
    out = source.make([])(obs[None])
    np.testing.assert_allclose(out, goal_seeking_action(obs[None]), atol=1e-6)
    # Towards the goal's end points (tanh squashes them a little inside the workspace).
    np.testing.assert_allclose(out[0, :4], [arc(0.03)[0, 0], arc(0.03)[0, 1], arc(0.03)[17, 0], arc(0.03)[17, 1]], atol=3e-3)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    with pytest.raises(EvaluationError, match=r"bad[/\\]config.json: not valid JSON"):
        read_model_info(tmp_path / "bad")
    assert read_model_info(tmp_path / "none") == {}


def test_do_nothing_returns_the_observed_poses() -> None:
    left, right = np.array([0.41, 0.22, 0.3]), np.array([0.52, -0.18, -0.2])
    obs = np.stack([make_observation(arc(0.03), arc(0.01), left, right), make_observation(arc(0.0), arc(0.0), right, left)])
    out = do_nothing(obs)
    np.testing.assert_array_equal(out[0], poses_to_action(left, right))
    np.testing.assert_array_equal(out[1], poses_to_action(right, left))
    with pytest.raises(ValueError, match=r"do_nothing: expected \(batch, 78\)"):
        do_nothing(obs[:, :70])


def test_end_pose_replay_returns_the_end_poses_of_the_active_goals_episode(tracked: Path) -> None:
    pool = load_goal_pool(tracked, 0.01)
    oracle = EndPoseReplay(pool)
    here = np.array([0.5, 0.23, 0.0]), np.array([0.5, -0.23, 0.0])
    obs = np.stack([make_observation(g.shape, arc(0.0), *here) for g in (pool[3], pool[7], pool[3])])
    out = oracle(obs)
    for row, goal in zip(out, (pool[3], pool[7], pool[3]), strict=True):
        np.testing.assert_array_equal(row, poses_to_action(*end_poses(goal.episode)))
    assert not np.array_equal(out[0], out[1])
    with pytest.raises(PolicyError, match=r"end-pose replay: the goal of observation 0 is none of the pool's goals"):
        oracle(make_observation(arc(0.033), arc(0.0), *here)[None])
    stripped = [type(g)(g.episode, g.shape, g.curvature, g.bow_m) for g in pool[:2]]
    with pytest.raises(PolicyError, match=r"no end poses for the goals of episodes \[20, 21\]"):
        EndPoseReplay(stripped)
    with pytest.raises(PolicyError, match="unknown reference policy 'oracle'"):
        reference_source("oracle", "soft")


@pytest.mark.slow
def test_reference_policies_on_the_protocol(tmp_path: Path, tracked: Path) -> None:
    """A real rollout of each: do_nothing holds the start, the oracle commands each goal's end poses."""
    cfgs = tiny_configs(n_random_sequences=0)
    held = evaluate_policy(reference_source("do_nothing", "soft"), "sim", out_paths(tmp_path, tracked, run="dn"), cfgs)
    assert (held["policy"], held["reference"]) == ("do_nothing-soft", "do_nothing")
    reached = [np.array(f["reached"]) for f in held["final_shapes"]]
    # the DLO stays where it started, up to the soft rope's creep at the start (0.6-0.7 mm/s, docs/rig.md)
    assert max(float(rmse(r, reached[0])) for r in reached) < 5e-3
    for f, value in zip(held["final_shapes"], held["rmse_per_shape"], strict=True):
        assert value == pytest.approx(float(rmse(np.array(f["goal"]), reached[0])), abs=5e-3)

    paths = out_paths(tmp_path, tracked, run="oracle")
    oracle = evaluate_policy(reference_source("end_pose_replay", "soft"), "sim", paths, cfgs)
    assert oracle["policy"] == "end_pose_replay-soft"
    events = [json.loads(m.data) for _, m in decode(paths.log_dir / "paper.mcap")[cfgs.logs.topics.events]]
    active = None
    n_targets = 0
    for e in events:
        if e["type"] == "goal":
            active = e["source_episode"]
        elif e["type"] == "target":
            left, right = end_poses(active)
            np.testing.assert_allclose(e["left"], left, atol=1e-12)
            np.testing.assert_allclose(e["right"], right, atol=1e-12)
            n_targets += 1
    assert n_targets == 8 * 2
    assert oracle["rmse_per_shape"] != held["rmse_per_shape"]

    # Its RMSE per goal, from the straight start with the long hold, is the goal's reachability.
    reach, tol = oracle["reachability"], cfgs.evaluate.reachable_tol_m
    single = {g["episode"]: g["rmse_m"] for g in oracle["protocols"]["single"]["goals"]}
    assert (reach["protocol"], reach["tol_m"], reach["n_goals"]) == ("single", tol, 2)
    assert {g["episode"]: g["rmse_m"] for g in reach["goals"]} == single
    assert reach["unreachable"] == [k for k, v in single.items() if v > tol]
    assert "reachability" not in held
