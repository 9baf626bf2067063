"""pipeline.interop.minari / pipeline.tools.export_minari on tiny tracked datasets: real Minari files in tmp_path."""

from __future__ import annotations

from pathlib import Path

import minari
import numpy as np
import pytest
from _tracked import write_tracked

from pipeline.core.digests import tree_digest
from pipeline.core.mdp import GOAL_SLICE, POSE_SLICE, SHAPE_SLICE
from pipeline.core.provenance import git_commit
from pipeline.core.workspace import poses_to_action
from pipeline.dataset.episodes import SchemaError
from pipeline.dataset.relabel import AugmentConfig, GoalDataset, read_dataset, read_tracked, run_augment
from pipeline.edges.cli import run_stage
from pipeline.interop.env import DloShapeEnv
from pipeline.interop.minari import (
    augmented_id,
    export_augmented,
    export_held_out,
    held_out_id,
    open_dataset,
    ratio_label,
    read_goal_dataset,
    read_held_out,
)
from pipeline.tools import export_minari

TEST_IDS = (8, 9)


@pytest.fixture(scope="module")
def tracked_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tracked(tmp_path_factory.mktemp("soft") / "tracked", test_ids=TEST_IDS)


@pytest.fixture(scope="module", params=["intra", "mixed"])
def exported(
    request: pytest.FixtureRequest, tracked_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Path, str]:
    """(dataset folder, Minari root, dataset id) of a ratio-3 dataset; mixed has multi-episode chains."""
    root = tmp_path_factory.mktemp(f"minari-{request.param}")
    folder = root / "datasets" / "soft-3"
    cfg = AugmentConfig(strategy=request.param, seed=1, min_cut_frames=2)
    run_augment(tracked_dir, folder, "soft", 3, cfg)
    result = export_augmented(folder, tracked_dir, root / "minari")
    assert result.dataset_id == f"dlo/soft-3x-{request.param}-v0" and result.path == root / "minari" / result.dataset_id
    return folder, root / "minari", result.dataset_id


def _load(root: Path, dataset_id: str, monkeypatch: pytest.MonkeyPatch) -> minari.MinariDataset:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return minari.load_dataset(dataset_id)


def _episode_rows(ds: GoalDataset, e: int) -> dict[str, np.ndarray]:
    sel = ds.rows["episode_ids"] == e
    return {k: v[sel] for k, v in ds.rows.items()}


def test_ids() -> None:
    assert augmented_id("soft", 8, "intra") == "dlo/soft-8x-intra-v0"
    assert augmented_id("elastic", 1.5, "mixed", version=2) == "dlo/elastic-1p5x-mixed-v2"
    assert held_out_id("soft") == "dlo/soft-test-v0"
    assert ratio_label(1) == "1x"


def test_episodes_are_the_project_transitions(
    exported: tuple[Path, Path, str], tracked_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder, root, dataset_id = exported
    source = read_dataset(folder)
    tracked = read_tracked(tracked_dir)
    dataset = _load(root, dataset_id, monkeypatch)
    assert dataset.total_episodes == source.n_episodes and dataset.total_steps == source.n_transitions
    env = DloShapeEnv("soft")
    assert dataset.observation_space == env.observation_space and dataset.action_space == env.action_space
    env.close()
    episodes = list(dataset.iterate_episodes())
    metas = list(dataset.storage.get_episode_metadata(range(len(episodes))))
    for e, (ep, meta) in enumerate(zip(episodes, metas, strict=True)):
        rows = _episode_rows(source, e)
        obs, n = ep.observations, len(rows["rewards"])
        assert ep.id == e and len(ep) == n
        for key, arr in obs.items():
            assert arr.dtype == np.float32 and arr.shape[0] == n + 1, key
        # Entries 0..n-1 are the rows' g || s, split with pipeline.core.mdp.
        assert np.array_equal(obs["desired_goal"][:n], rows["observations"][:, GOAL_SLICE])
        assert np.array_equal(obs["achieved_goal"][:n], rows["observations"][:, SHAPE_SLICE])
        assert np.array_equal(obs["observation"][:n, :36], rows["observations"][:, SHAPE_SLICE])
        assert np.array_equal(obs["observation"][:n, 36:], rows["observations"][:, POSE_SLICE])
        # Entry n is the frame the last row leads to, with the same goal.
        src, frame = int(rows["source_ids"][-1]), int(rows["frame_ids"][-1]) + 1
        ep_src = tracked.episodes[src]
        assert np.array_equal(obs["achieved_goal"][n], ep_src.shape[frame].astype(np.float32))
        pose = poses_to_action(ep_src.pose_left[frame], ep_src.pose_right[frame]).astype(np.float32)
        assert np.array_equal(obs["observation"][n, 36:], pose)
        assert np.array_equal(obs["desired_goal"][n], obs["desired_goal"][0])
        assert all(dataset.observation_space.contains({k: v[t] for k, v in obs.items()}) for t in range(n + 1))
        for name in ("actions", "rewards"):
            got = getattr(ep, name)
            assert got.dtype == np.float32 and np.array_equal(got, rows[name]), name
        assert ep.terminations.tolist() == (rows["terminals"] > 0).tolist() == [False] * (n - 1) + [True]
        assert not ep.truncations.any()
        assert ep.rewards[-1] == 0.0  # every episode ends on reaching its goal: a termination
        assert meta["strategy"] == source.episodes["episode_strategy"][e]
        assert (meta["goal_source"], meta["goal_frame"]) == (
            source.episodes["episode_goal_source"][e],
            source.episodes["episode_goal_frame"][e],
        )
        assert np.array_equal(meta["source_ids"], rows["source_ids"]) and np.array_equal(meta["frame_ids"], rows["frame_ids"])


def test_read_back_equals_the_project_dataset(exported: tuple[Path, Path, str]) -> None:
    folder, root, dataset_id = exported
    source, back = read_dataset(folder), read_goal_dataset(open_dataset(root, dataset_id))
    for part in ("rows", "episodes"):
        want, got = getattr(source, part), getattr(back, part)
        assert set(got) == set(want)
        for k in want:
            assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k]), k


def test_compute_reward_matches_recorded_rewards(exported: tuple[Path, Path, str]) -> None:
    _, root, dataset_id = exported
    env = DloShapeEnv("soft")
    for ep in open_dataset(root, dataset_id).iterate_episodes():
        # r_t scores the state reached after a_t: observation t + 1.
        reward = env.compute_reward(ep.observations["achieved_goal"][1:], ep.observations["desired_goal"][1:], {})
        np.testing.assert_allclose(reward, ep.rewards, atol=2e-6, rtol=0)
    env.close()


def test_metadata_records_source_and_provenance(exported: tuple[Path, Path, str], tracked_dir: Path) -> None:
    folder, root, dataset_id = exported
    meta = open_dataset(root, dataset_id).storage.metadata
    strategy = dataset_id.split("-")[-2]
    assert meta["dataset_id"] == dataset_id and meta["data_format"] == "hdf5"
    assert (meta["material"], meta["ratio"], meta["strategy"], meta["split"]) == ("soft", 3, strategy, "train")
    assert meta["augment"]["strategy"] == strategy and meta["fps"] == 10.0 and meta["policy_rate_hz"] == 2.0
    # tmp paths are not in dvc.lock: content digests.
    assert (meta["source_digest"], meta["source_digest_from"]) == (tree_digest(folder), "content")
    assert meta["tracked_digest"] == tree_digest(tracked_dir)
    assert meta["git_commit"] == git_commit()[0]
    assert "RMSE" in meta["reward"] and "goal" in meta["observation_layout"]


def test_held_out_episodes_with_their_final_shape_as_goal(
    tracked_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    result = export_held_out(tracked_dir, "soft", tmp_path)
    test = read_held_out(read_tracked(tracked_dir))
    dataset = _load(tmp_path, "dlo/soft-test-v0", monkeypatch)
    assert result.n_episodes == dataset.total_episodes == len(TEST_IDS)
    assert dataset.storage.metadata["split"] == "test" and dataset.storage.metadata["strategy"] == "original"
    metas = list(dataset.storage.get_episode_metadata(range(len(TEST_IDS))))
    for ep, meta, k in zip(dataset.iterate_episodes(), metas, TEST_IDS, strict=True):
        recorded = test.episodes[k]
        n = recorded.n_frames - 1
        assert meta["strategy"] == "original" and np.all(meta["source_ids"] == k) and len(ep) == n
        assert np.array_equal(ep.observations["desired_goal"], np.repeat(recorded.shape[-1:], n + 1, 0).astype(np.float32))
        assert np.array_equal(ep.observations["achieved_goal"], recorded.shape.astype(np.float32))
        commanded = poses_to_action(recorded.cmd_left[:n], recorded.cmd_right[:n]).astype(np.float32)
        assert np.array_equal(ep.actions, commanded)
        assert ep.terminations[-1] and ep.rewards[-1] == 0.0


def test_recover_environment_is_the_sim_env(exported: tuple[Path, Path, str], tracked_dir: Path) -> None:
    _, root, dataset_id = exported
    dataset = open_dataset(root, dataset_id)
    env = dataset.recover_environment()
    assert isinstance(env.unwrapped, DloShapeEnv) and env.unwrapped.material == "soft"
    assert env.observation_space == dataset.observation_space and env.action_space == dataset.action_space
    ep = dataset[0]
    obs, _ = env.reset(seed=0, options={"goal": ep.observations["desired_goal"][0]})
    assert np.array_equal(obs["desired_goal"], ep.observations["desired_goal"][0])
    obs, reward, terminated, truncated, _ = env.step(ep.actions[0])
    assert env.observation_space.contains(obs) and reward < 0 and not terminated and not truncated
    env.close()
    # The evaluation env draws its goals from the held-out test episodes.
    eval_env = dataset.recover_environment(eval_env=True)
    test = read_held_out(read_tracked(tracked_dir))
    assert np.array_equal(eval_env.unwrapped.goals, np.stack([test.episodes[k].shape[-1] for k in TEST_IDS]))
    eval_env.close()


def test_export_replaces_and_refuses_another_tracked_folder(tracked_dir: Path, tmp_path: Path) -> None:
    folder = tmp_path / "datasets" / "soft-2"
    run_augment(tracked_dir, folder, "soft", 2, AugmentConfig(min_cut_frames=2))
    first = export_augmented(folder, tracked_dir, tmp_path / "minari")
    again = export_augmented(folder, tracked_dir, tmp_path / "minari")
    assert again == first and open_dataset(tmp_path / "minari", first.dataset_id).total_steps == first.n_steps
    other = write_tracked(tmp_path / "other" / "tracked", test_ids=TEST_IDS, seed=1)
    with pytest.raises(SchemaError, match="tracked folder it was built from|does not hold"):
        export_augmented(folder, other, tmp_path / "minari")
    assert open_dataset(tmp_path / "minari", first.dataset_id).total_steps == first.n_steps  # the old one is kept
    assert not [p for p in (tmp_path / "minari" / "dlo").iterdir() if p.name.startswith(".")]  # no staging left


def test_cli_exports_and_reports_errors_in_one_line(
    tracked_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "datasets" / "soft-1"
    run_augment(tracked_dir, folder, "soft", 1, AugmentConfig())
    root = tmp_path / "minari"
    argv = ["--material", "soft", "--tracked", str(tracked_dir), "--dataset", str(folder), "--test", "--root", str(root)]
    assert run_stage(export_minari.main, argv) == 0
    out = capsys.readouterr().out
    assert "dlo/soft-1x-intra-v0: 8 episodes" in out and "dlo/soft-test-v0: 2 episodes" in out
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert set(minari.list_local_datasets()) == {"dlo/soft-1x-intra-v0", "dlo/soft-test-v0"}
    assert run_stage(export_minari.main, [*argv[:1], "elastic", *argv[2:]]) == 2
    assert "its material is 'soft', not --material 'elastic'" in capsys.readouterr().err
    assert run_stage(export_minari.main, ["--material", "soft", "--tracked", str(tmp_path / "nope"), "--test"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "nope" in err[0]


def test_d3rlpy_trains_the_same_from_the_minari_copy(exported: tuple[Path, Path, str], tmp_path: Path) -> None:
    from pipeline.core.workspace import Workspace
    from pipeline.train.config import RunExecution, TD3PlusBCHyperparams, TrainConfig
    from pipeline.train.d3rlpy_backend import train_policy
    from pipeline.train.runs import RunSpec

    folder, root, dataset_id = exported
    hp = TD3PlusBCHyperparams(
        n_steps=6, n_steps_per_epoch=3, checkpoint_every_steps=99, batch_size=16, hidden_units=16, n_layers=2
    )
    cfg = TrainConfig(hp, RunExecution(backend="d3rlpy", precision="fp32", torch_threads=1, workers=1))
    spec = RunSpec(run="tiny", material="soft", ratio=3, alpha=2.5, seed=0, strategy="intra", study="unit")
    own = train_policy(read_dataset(folder), cfg, spec, Workspace(), tmp_path / "own")
    copy = train_policy(read_goal_dataset(open_dataset(root, dataset_id)), cfg, spec, Workspace(), tmp_path / "copy")

    def losses(history: list[dict[str, float]]) -> list[dict[str, float]]:
        return [{k: v for k, v in h.items() if not k.startswith("time_")} for h in history]

    assert losses(own.history) == losses(copy.history) and len(own.history) == 2
    for a, b in zip(own.algo.impl.modules.policy.parameters(), copy.algo.impl.modules.policy.parameters(), strict=True):
        assert a.equal(b)


@pytest.mark.slow  # an MLflow store and two exports: a few seconds
def test_stage_exports_the_same_bytes_twice_without_commit(
    tracked_dir: Path, tmp_path: Path, store: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """stages/export_minari.py (dvc.yaml's export_minari@<material>): both datasets, no git commit in the
    metadata, and a second run into another folder writes identical files (a DVC output is a function of its deps)."""
    from stages import export_minari as export_stage

    folder = tmp_path / "datasets" / "soft-2"
    run_augment(tracked_dir, folder, "soft", 2, AugmentConfig(min_cut_frames=2))

    def files(out: Path) -> dict[str, bytes]:
        argv = ["--material", "soft", "--dataset", str(folder), "--tracked", str(tracked_dir), "--out", str(out)]
        assert run_stage(export_stage.main, argv) == 0, capsys.readouterr().err
        return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}

    first, second = files(tmp_path / "a"), files(tmp_path / "b")
    assert "dlo/soft-2x-intra-v0/data/main_data.hdf5" in first and "dlo/soft-test-v0/data/main_data.hdf5" in first
    assert first == second
    meta = open_dataset(tmp_path / "a", "dlo/soft-2x-intra-v0").storage.metadata
    assert "git_commit" not in meta and meta["source_digest"] == tree_digest(folder, "md5")
    assert meta["source_digest_from"] == "content"
    capsys.readouterr()
    bad = ["--material", "soft", "--dataset", str(tmp_path / "nope"), "--tracked", str(tracked_dir), "--out", str(tmp_path / "c")]
    assert run_stage(export_stage.main, bad) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "nope" in lines[0]


@pytest.mark.slow  # a fresh interpreter: the only way to see what `import pipeline` alone registers
def test_model_d3_loads_with_plain_load_learnable_after_import_pipeline(tracked_dir: Path, tmp_path: Path) -> None:
    """A model.d3 trained (tiny budget) on the Minari copy reloads in a new process with
    ``import pipeline`` and ``d3rlpy.load_learnable`` only, and predicts as the trained one;
    ``import pipeline`` loads neither torch nor d3rlpy."""
    import subprocess
    import sys
    import textwrap

    from pipeline.core.workspace import Workspace
    from pipeline.train.config import RunExecution, TD3PlusBCHyperparams, TrainConfig
    from pipeline.train.d3rlpy_backend import train_policy
    from pipeline.train.export import export_model, final_metrics
    from pipeline.train.runs import RunSpec

    folder = tmp_path / "datasets" / "soft-2"
    run_augment(tracked_dir, folder, "soft", 2, AugmentConfig(min_cut_frames=2))
    root = tmp_path / "minari"
    dataset = read_goal_dataset(open_dataset(root, export_augmented(folder, tracked_dir, root).dataset_id))
    hp = TD3PlusBCHyperparams(
        n_steps=4, n_steps_per_epoch=2, checkpoint_every_steps=99, batch_size=16, hidden_units=16, n_layers=2
    )
    cfg = TrainConfig(hp, RunExecution(backend="d3rlpy", precision="fp32", torch_threads=1, workers=1))
    spec = RunSpec(run="tiny", material="soft", ratio=2, alpha=2.5, seed=0, strategy="intra", study="unit")
    result = train_policy(dataset, cfg, spec, Workspace(), tmp_path / "ckpt")
    out = tmp_path / "model"
    export_model(out, result, {"run": "tiny"}, final_metrics(result))
    obs = dataset.rows["observations"][:5]
    np.save(tmp_path / "obs.npy", obs)
    script = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        import pipeline
        assert "torch" not in sys.modules and "d3rlpy" not in sys.modules, "import pipeline must stay light"
        import d3rlpy
        algo = d3rlpy.load_learnable({str(out / "model.d3")!r})
        np.save({str(tmp_path / "act.npy")!r}, algo.predict(np.load({str(tmp_path / "obs.npy")!r})))
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    np.testing.assert_allclose(np.load(tmp_path / "act.npy"), result.algo.predict(obs), atol=1e-6)
