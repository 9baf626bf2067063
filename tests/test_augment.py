"""pipeline.dataset.relabel / stages.augment on tiny synthetic tracked datasets."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _tracked import write_tracked

from pipeline.core.config import ConfigError, from_mapping
from pipeline.core.mdp import OBS_DIM
from pipeline.core.shape import rmse
from pipeline.core.workspace import poses_to_action
from pipeline.dataset.episodes import SchemaError, episode_path
from pipeline.dataset.relabel import AugmentConfig, augment_tracked, plan_dataset, read_dataset, read_tracked, run_augment
from pipeline.edges.cli import run_stage
from stages import augment as augment_stage


@pytest.fixture(scope="module")
def tracked_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tracked(tmp_path_factory.mktemp("soft") / "tracked")


def _check_rewards_match_next_rows(rows: dict[str, np.ndarray]) -> None:
    """r_t = -RMSE(goal, shape of row t+1) wherever row t+1 is in the same episode."""
    obs, r, term = rows["observations"], rows["rewards"], rows["terminals"]
    inner = np.flatnonzero(term[:-1] == 0)
    expected = -rmse(obs[inner, :36], obs[inner + 1, 36:72])
    np.testing.assert_allclose(r[inner], expected, atol=1e-6)
    same_goal = np.all(obs[inner, :36] == obs[inner + 1, :36], axis=1)
    assert same_goal.all(), "the goal must be constant within an episode"


def test_originals_follow_the_mdp_formulation(tracked_dir: Path) -> None:
    tracked = read_tracked(tracked_dir)
    ds = augment_tracked(tracked, 1, AugmentConfig())
    rows = ds.rows
    assert ds.n_episodes == len(tracked.train_ids) == 8
    assert ds.n_transitions == sum(tracked.episodes[i].n_frames - 1 for i in tracked.train_ids)
    assert rows["observations"].dtype == np.float32 and rows["observations"].shape == (ds.n_transitions, OBS_DIM)
    assert rows["actions"].shape == (ds.n_transitions, 6)
    for e, src in enumerate(tracked.train_ids):
        ep = tracked.episodes[src]
        sel = rows["episode_ids"] == e
        obs, act, rew, term = (rows[k][sel] for k in ("observations", "actions", "rewards", "terminals"))
        n = ep.n_frames - 1
        assert sel.sum() == n and np.all(rows["source_ids"][sel] == src)
        np.testing.assert_allclose(obs[:, :36], np.repeat(ep.shape[-1:], n, 0), atol=1e-6)  # goal first
        np.testing.assert_allclose(obs[:, 36:72], ep.shape[:n], atol=1e-6)
        np.testing.assert_allclose(obs[:, 72:], poses_to_action(ep.pose_left[:n], ep.pose_right[:n]), atol=1e-6)
        np.testing.assert_allclose(act, poses_to_action(ep.cmd_left[:n], ep.cmd_right[:n]), atol=1e-6)
        np.testing.assert_allclose(rew, -rmse(ep.shape[-1], ep.shape[1:]), atol=1e-6)
        assert term.tolist() == [0.0] * (n - 1) + [1.0]
        assert rew[-1] == pytest.approx(0.0, abs=1e-6)  # reaching the final shape
    assert set(ds.episodes["episode_strategy"]) == {"original"}


def _expected_cut_actions(ep, k: int, relabel_actions: str) -> np.ndarray:  # noqa: ANN001
    """``recorded``: the commanded actions of rows 0..k-1; ``cut_pose``: the pose measured at k on every row."""
    if relabel_actions == "recorded":
        return poses_to_action(ep.cmd_left[:k], ep.cmd_right[:k])
    return np.repeat(poses_to_action(ep.pose_left[k], ep.pose_right[k])[None], k, 0)


@pytest.mark.parametrize("relabel_actions", ["recorded", "cut_pose"])
def test_intra_cuts_at_k_with_recorded_or_cut_pose_actions(tracked_dir: Path, relabel_actions: str) -> None:
    tracked = read_tracked(tracked_dir)
    cfg = AugmentConfig(strategy="intra", seed=1, min_cut_frames=2, relabel_actions=relabel_actions)
    ds = augment_tracked(tracked, 3, cfg)
    assert ds.n_episodes == 3 * 8
    assert int(np.sum(ds.episodes["episode_strategy"] == "intra")) == 16
    _check_rewards_match_next_rows(ds.rows)
    for e in np.flatnonzero(ds.episodes["episode_strategy"] == "intra"):
        sel = ds.rows["episode_ids"] == e
        src, k = int(ds.episodes["episode_goal_source"][e]), int(ds.episodes["episode_goal_frame"][e])
        ep = tracked.episodes[src]
        assert np.all(ds.rows["source_ids"][sel] == src)
        assert 2 <= k < ep.n_frames - 1 and sel.sum() == k
        np.testing.assert_allclose(ds.rows["observations"][sel, :36], np.repeat(ep.shape[k : k + 1], k, 0), atol=1e-6)
        np.testing.assert_allclose(ds.rows["actions"][sel], _expected_cut_actions(ep, k, relabel_actions), atol=1e-6)
        assert ds.rows["rewards"][sel][-1] == pytest.approx(0.0, abs=1e-6)
    # Every training episode seeds two relabels (shuffled passes).
    intra = ds.episodes["episode_strategy"] == "intra"
    assert sorted(np.bincount(ds.episodes["episode_goal_source"][intra]).tolist()) == [2] * 8


def test_inter_concatenates_future_episodes_with_their_own_actions(tracked_dir: Path) -> None:
    tracked = read_tracked(tracked_dir)
    ds = augment_tracked(tracked, 2, AugmentConfig(strategy="inter", max_future_episodes=3))
    _check_rewards_match_next_rows(ds.rows)
    for e in np.flatnonzero(ds.episodes["episode_strategy"] == "inter"):
        sel = ds.rows["episode_ids"] == e
        srcs = ds.rows["source_ids"][sel]
        chain = list(dict.fromkeys(srcs.tolist()))
        assert len(chain) >= 2 and chain == list(range(chain[0], chain[0] + len(chain))) and len(chain) <= 4
        goal_src = int(ds.episodes["episode_goal_source"][e])
        assert goal_src == chain[-1]
        goal = tracked.episodes[goal_src].shape[-1]
        np.testing.assert_allclose(ds.rows["observations"][sel, :36], np.repeat(goal[None], sel.sum(), 0), atol=1e-6)
        for src in chain:
            ep = tracked.episodes[src]
            part = srcs == src
            n = ep.n_frames - 1
            np.testing.assert_allclose(
                ds.rows["actions"][sel][part], poses_to_action(ep.cmd_left[:n], ep.cmd_right[:n]), atol=1e-6
            )
        assert ds.rows["rewards"][sel][-1] == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("strategy", ["inter", "mixed"])
def test_no_chain_crosses_a_session_boundary(tmp_path: Path, strategy: str) -> None:
    sessions = [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2]  # 12 episodes, the last two held out
    folder = write_tracked(tmp_path / "tracked", n_episodes=12, test_ids=(10, 11), sessions=sessions)
    tracked = read_tracked(folder)
    assert dict(tracked.sessions) == dict(enumerate(sessions))
    cfg = AugmentConfig(strategy=strategy, max_future_episodes=3, min_cut_frames=2)
    plans = plan_dataset(tracked, 8, cfg)
    chained = [p for p in plans if p.strategy == strategy]
    assert len(chained) == 7 * 10
    for plan in chained:
        ids = [seg.source for seg in plan.segments]
        assert len(ids) >= 2 and ids == list(range(ids[0], ids[0] + len(ids)))
        assert len({sessions[i] for i in ids}) == 1, (plan.strategy, ids)
    # The last episode of a session has no future in it: it is never a chain's start.
    assert {p.segments[0].source for p in chained} == {0, 1, 2, 3, 5, 6, 7, 8}
    # Without sessions in info.json every episode is session 0 and chains run across episode 4 -> 5.
    plain = read_tracked(write_tracked(tmp_path / "plain", n_episodes=12, test_ids=(10, 11)))
    assert dict(plain.sessions) == {}
    crossing = [p for p in plan_dataset(plain, 8, cfg) if p.strategy == strategy and {4, 5} <= {s.source for s in p.segments}]
    assert crossing


@pytest.mark.parametrize("relabel_actions", ["recorded", "cut_pose"])
def test_mixed_cuts_a_future_episode(tracked_dir: Path, relabel_actions: str) -> None:
    tracked = read_tracked(tracked_dir)
    ds = augment_tracked(tracked, 2, AugmentConfig(strategy="mixed", min_cut_frames=2, relabel_actions=relabel_actions))
    _check_rewards_match_next_rows(ds.rows)
    for e in np.flatnonzero(ds.episodes["episode_strategy"] == "mixed"):
        sel = ds.rows["episode_ids"] == e
        srcs = ds.rows["source_ids"][sel]
        goal_src, k = int(ds.episodes["episode_goal_source"][e]), int(ds.episodes["episode_goal_frame"][e])
        assert srcs[0] < goal_src == srcs[-1]
        ep = tracked.episodes[goal_src]
        assert int(np.sum(srcs == goal_src)) == k < ep.n_frames - 1
        np.testing.assert_allclose(
            ds.rows["actions"][sel][srcs == goal_src], _expected_cut_actions(ep, k, relabel_actions), atol=1e-6
        )
        np.testing.assert_allclose(ds.rows["observations"][sel, :36][0], ep.shape[k], atol=1e-6)


@pytest.mark.parametrize("strategy", ["intra", "inter", "mixed"])
def test_held_out_test_episodes_never_appear(tmp_path: Path, strategy: str) -> None:
    # A test episode in the middle: chains must not bridge it.
    folder = write_tracked(tmp_path / "tracked", n_episodes=10, test_ids=(4, 9), seed=3)
    tracked = read_tracked(folder)
    assert 4 not in tracked.episodes and 9 not in tracked.episodes  # never even read
    ds = augment_tracked(tracked, 4, AugmentConfig(strategy=strategy, min_cut_frames=2))
    test_ids = {4, 9}
    assert not test_ids & set(ds.rows["source_ids"].tolist())
    assert not test_ids & set(ds.episodes["episode_goal_source"].tolist())
    for e in range(ds.n_episodes):
        srcs = set(ds.rows["source_ids"][ds.rows["episode_ids"] == e].tolist())
        assert not ({3, 5} <= srcs), "a chain bridged the held-out episode 4"
    # No goal equals a shape of a test episode (bar its first and last frames,
    # which are the same instants as its neighbours' last and first ones).
    test_shapes = np.concatenate(
        [
            pq.read_table(episode_path(folder, i)).column("shape").combine_chunks().flatten().to_numpy().reshape(-1, 36)[1:-1]
            for i in test_ids
        ]
    )
    goals = np.unique(ds.rows["observations"][:, :36], axis=0)
    d = np.abs(goals[:, None, :] - test_shapes[None].astype(np.float32)).max(axis=-1)
    assert d.min() > 1e-6


def test_deterministic_given_seed(tracked_dir: Path) -> None:
    tracked = read_tracked(tracked_dir)
    a = augment_tracked(tracked, 4, AugmentConfig(strategy="mixed", seed=7))
    b = augment_tracked(tracked, 4, AugmentConfig(strategy="mixed", seed=7))
    c = augment_tracked(tracked, 4, AugmentConfig(strategy="mixed", seed=8))
    for k in a.rows:
        np.testing.assert_array_equal(a.rows[k], b.rows[k])
    assert a.rows["rewards"].shape != c.rows["rewards"].shape or not np.array_equal(a.rows["rewards"], c.rows["rewards"])


def test_config_errors_name_the_key(tracked_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"augment\.strategy"):
        from_mapping(AugmentConfig, {"strategy": "future"}, "augment")
    with pytest.raises(ConfigError, match=r"augment\.ratio"):
        run_augment(tracked_dir, tmp_path / "out", "soft", 0.5, AugmentConfig())
    with pytest.raises(ConfigError, match=r"augment\.min_cut_frames"):
        from_mapping(AugmentConfig, {"min_cut_frames": 0}, "augment")


def test_empty_or_mismatched_tracked_folder_names_the_file(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SchemaError, match="empty"):
        read_tracked(empty)
    folder = write_tracked(tmp_path / "bad", n_episodes=3, test_ids=(2,))
    bad = episode_path(folder, 1)
    pq.write_table(pq.read_table(bad).drop(["goal"]), bad)
    with pytest.raises(SchemaError, match=str(bad)):
        read_tracked(folder)


def test_validation_episodes_never_enter_the_dataset(tmp_path: Path) -> None:
    """split.val (ingest.n_val_episodes) is held out like split.test: not read, and an episode listed in
    both split.train and split.val is refused, naming the file and both splits."""
    folder = write_tracked(tmp_path / "tracked", n_episodes=6, test_ids=(5,))
    info_path = folder / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "split": {"train": [0, 1, 2], "val": [3, 4], "test": [5]}}))
    for k in (3, 4):
        episode_path(folder, k).write_bytes(b"a validation episode: augmentation must never read it")
    tracked = read_tracked(folder)
    assert tracked.train_ids == (0, 1, 2) and set(tracked.episodes) == {0, 1, 2}
    assert augment_tracked(tracked, 2, AugmentConfig(strategy="inter", max_future_episodes=3)).n_episodes == 6
    info_path.write_text(json.dumps({**info, "split": {"train": [0, 1, 2, 3], "val": [3, 4], "test": [5]}}))
    with pytest.raises(SchemaError, match=rf"{info_path}: episodes \[3\] are in both split.train and split.val"):
        read_tracked(folder)


def test_read_dataset_rejects_mismatched_npz(tmp_path: Path, tracked_dir: Path) -> None:
    out = tmp_path / "ds"
    run_augment(tracked_dir, out, "soft", 2, AugmentConfig())
    assert read_dataset(out).n_transitions > 0
    with np.load(out / "dataset.npz") as npz:
        data = dict(npz)
    data["observations"] = data["observations"][:, :70]
    np.savez(out / "dataset.npz", **data)
    with pytest.raises(SchemaError, match=r"dataset\.npz.*observations"):
        read_dataset(out)


@pytest.mark.slow
def test_stage_cli_writes_dataset_stats_config(
    tracked_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    params = tmp_path / "params.yaml"
    params.write_text(
        "materials: [soft]\naugment:\n  strategy: intra\n  seed: 0\n  min_cut_frames: 2\n  max_future_episodes: 3\n"
    )
    out = tmp_path / "datasets" / "soft-4"

    def cli(ratio: str = "4", tracked: Path = tracked_dir, *extra: str) -> list[str]:
        return [
            "--params",
            str(params),
            "--material",
            "soft",
            "--ratio",
            ratio,
            "--tracked",
            str(tracked),
            "--out",
            str(out),
            *extra,
        ]

    argv = cli()
    assert run_stage(augment_stage.main, argv) == 0
    ds = read_dataset(out)
    stats = json.loads((out / "stats.json").read_text())
    config = json.loads((out / "config.json").read_text())
    assert stats["n_episodes"] == ds.n_episodes == 32
    assert stats["n_transitions"] == ds.n_transitions
    assert stats["reward_max"] == pytest.approx(float(ds.rows["rewards"].max()))
    assert stats["reward_min"] <= stats["reward_mean"] <= stats["reward_max"] <= 0.0
    assert stats["mean_episode_length"] == pytest.approx(ds.n_transitions / 32)
    assert stats["source_episodes"] == list(range(8)) and stats["excluded_test_episodes"] == [8, 9]
    assert config["augment"] == {
        "strategy": "intra",
        "seed": 0,
        "min_cut_frames": 2,
        "max_future_episodes": 3,
        "relabel_actions": "recorded",
    }
    assert config["ratio"] == 4 and config["material"] == "soft"

    from pipeline.edges.mlflow_runs import find_run_id, make_client

    run = make_client().get_run(find_run_id("datasets", "soft-4", stage="augment"))
    assert run.data.params["ratio"] == "4" and run.data.params["strategy"] == "intra"
    assert run.data.metrics["dataset/n_episodes"] == 32

    capsys.readouterr()
    assert run_stage(augment_stage.main, cli("0.5")) == 2
    assert "augment.ratio" in capsys.readouterr().err
    assert run_stage(augment_stage.main, cli("4", tracked_dir, "--strategy", "sideways")) == 2
    assert "augment.strategy" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run_stage(augment_stage.main, cli("4", empty)) == 2
    assert str(empty) in capsys.readouterr().err


@pytest.mark.parametrize(("column", "value"), [("shape", np.nan), ("pose_left", np.inf), ("cmd_right", -np.inf)])
def test_non_finite_tracked_values_are_refused_naming_the_episode(
    tmp_path: Path, store: str, capsys: pytest.CaptureFixture[str], column: str, value: float
) -> None:
    """NaN tracked shapes used to become NaN observations in dataset.npz, which train then refused."""
    folder = write_tracked(tmp_path / "tracked", n_episodes=4, test_ids=(3,))
    path = episode_path(folder, 2)
    table = pq.read_table(path)
    values = np.array(table.column(column).to_pylist())
    values[[1, 4], 0] = value
    index = table.schema.get_field_index(column)
    pq.write_table(
        table.set_column(index, table.schema.field(index), pa.array(values.tolist(), table.schema.field(index).type)), path
    )
    out = tmp_path / "datasets" / "soft-2"
    expected = f"{path}: episode 2: {column} is not finite (NaN or inf) at frame(s) 1, 4"
    with pytest.raises(SchemaError, match=f"^{re.escape(expected)}$"):
        run_augment(folder, out, "soft", 2, AugmentConfig())
    argv = ["--params", str(Path(__file__).resolve().parents[1] / "params.yaml"), "--material", "soft", "--ratio", "2"]
    assert run_stage(augment_stage.main, [*argv, "--tracked", str(folder), "--out", str(out)]) == 2
    assert [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")] == [f"error: {expected}"]
    assert not out.exists()
