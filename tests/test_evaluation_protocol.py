"""pipeline.evaluation.config + protocol: the evaluate section, the goal pool read
from real tracked Parquet folders, and the paper and random sequences."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.config import ConfigError, from_mapping
from pipeline.episodes import TRACKED_EPISODE_SCHEMA, episode_path, write_table
from pipeline.evaluation.config import CLASSES, EvaluateConfig, EvaluationError, check_against_logs
from pipeline.evaluation.protocol import (
    goal_classes,
    load_goal_pool,
    make_paper_sequence,
    make_random_sequences,
    make_sequences,
    sequence_name,
)
from pipeline.logs import LogConfig
from tests.evalfixtures import REPO, TEST_IDS, TINY, arc, end_poses, episode_table, write_goal_folder


@pytest.fixture
def tracked(tmp_path: Path) -> Path:
    return write_goal_folder(tmp_path / "soft" / "tracked")


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"hold_s": 1.3}, "evaluate.hold_s"),
        ({"n_shapes": 6}, "evaluate.sequence_pattern"),
        ({"sequence_pattern": ["convex"] * 7 + ["wavy"]}, "evaluate.sequence_pattern[7]"),
        ({"n_random_sequences": 3}, "evaluate.n_random_sequences"),
        ({"straight_tol_m": -0.1}, "evaluate.straight_tol_m"),
        ({"bogus": 1}, "evaluate.bogus"),
    ],
)
def test_config_errors_name_the_key(over: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        from_mapping(EvaluateConfig, {**TINY, **over}, "evaluate")


def test_clocks_must_share_ticks() -> None:
    check_against_logs(EvaluateConfig(), LogConfig(), 0.002)
    with pytest.raises(ConfigError, match=r"evaluate.policy_rate_hz: must divide logs.rate_hz=20.0"):
        check_against_logs(EvaluateConfig(policy_rate_hz=3.0), LogConfig(), 0.002)
    with pytest.raises(ConfigError, match=r"logs.rate_hz: not a whole number of 0.003 s physics steps"):
        check_against_logs(EvaluateConfig(), LogConfig(), 0.003)


def test_paper_sequence_takes_the_first_goals_per_class_in_pattern_order(tracked: Path) -> None:
    cfg = EvaluateConfig()
    pool = load_goal_pool(tracked, cfg.straight_tol_m)
    assert [g.episode for g in pool] == list(TEST_IDS)
    assert goal_classes(pool) == {"straight": 2, "convex": 4, "concave": 4}
    assert set(goal_classes(pool)) == set(CLASSES)
    paper = make_paper_sequence(pool, cfg)
    assert tuple(g.curvature for g in paper.goals) == cfg.sequence_pattern
    # first 2 straight (20, 23), first 3 convex (21, 24, 26), first 3 concave (22, 25, 27) by id
    assert [g.episode for g in paper.goals] == [21, 22, 20, 24, 25, 23, 26, 27]
    assert paper.name == "paper" and paper.index == 0


def test_goals_carry_the_poses_that_ended_their_episode(tracked: Path) -> None:
    for goal in load_goal_pool(tracked, 0.01):
        left, right = end_poses(goal.episode)
        np.testing.assert_array_equal(goal.end_left, left)
        np.testing.assert_array_equal(goal.end_right, right)


def test_random_sequences_are_balanced_seeded_and_grouped_in_order_sets(tracked: Path) -> None:
    cfg = EvaluateConfig(n_random_sequences=6, orders_per_set=3)
    pool = load_goal_pool(tracked, cfg.straight_tol_m)
    seqs = make_random_sequences(pool, cfg, 6)
    assert [s.index for s in seqs] == [1, 2, 3, 4, 5, 6] and seqs[0].name == "random_000"
    assert sequence_name("random", 6) == "random_005" and sequence_name("paper", 0) == "paper"
    for s in seqs:
        assert sorted(g.curvature for g in s.goals) == sorted(cfg.sequence_pattern)
        assert len({g.episode for g in s.goals}) == 8  # no goal twice in a sequence
    for set_index in (0, 1):
        members = [s for s in seqs if s.set_index == set_index]
        assert [s.order_index for s in members] == [0, 1, 2]
        assert len({tuple(sorted(g.episode for g in s.goals)) for s in members}) == 1  # same set
        assert len({tuple(g.episode for g in s.goals) for s in members}) > 1  # different orders
    again = make_random_sequences(pool, cfg, 6)
    assert [[g.episode for g in s.goals] for s in again] == [[g.episode for g in s.goals] for s in seqs]
    other = make_random_sequences(pool, EvaluateConfig(n_random_sequences=6, orders_per_set=3, seed=1), 6)
    assert [[g.episode for g in s.goals] for s in other] != [[g.episode for g in s.goals] for s in seqs]
    # robot mode runs a prefix of the very same sequences
    robot = make_sequences(pool, EvaluateConfig(n_random_sequences=6, n_random_sequences_robot=3, orders_per_set=3), "robot")
    assert [[g.episode for g in s.goals] for s in robot[1:]] == [[g.episode for g in s.goals] for s in seqs[:3]]


def test_train_goals_only_on_request(tracked: Path) -> None:
    assert [g.episode for g in load_goal_pool(tracked, 0.01, "train")] == [0, 1]
    with pytest.raises(ConfigError, match="--goal-split"):
        load_goal_pool(tracked, 0.01, "validation")


def test_too_few_goals_of_a_class_is_an_error_naming_the_class(tmp_path: Path) -> None:
    folder = write_goal_folder(tmp_path / "t", bows=(0.0, 0.03, 0.04, 0.05, -0.03, -0.04, -0.05), ids=tuple(range(7)))
    pool = load_goal_pool(folder, 0.01)
    with pytest.raises(EvaluationError, match=r"too few straight.*straight: 1/2"):
        make_paper_sequence(pool, EvaluateConfig())


def test_malformed_goals_name_the_episode(tmp_path: Path) -> None:
    nan_folder = write_goal_folder(tmp_path / "nan")
    bad = arc(0.03)
    bad[4, 0] = np.nan
    write_table(episode_path(nan_folder, 23), episode_table(23, bad), TRACKED_EPISODE_SCHEMA)
    with pytest.raises(EvaluationError, match=r"episode_000023.parquet \(goal of test episode 23\): shape has non-finite"):
        load_goal_pool(nan_folder, 0.01)

    short = write_goal_folder(tmp_path / "short")
    pq.write_table(episode_table(24, arc(0.03), goal_width=34), episode_path(short, 24))
    with pytest.raises(EvaluationError, match=r"goal of test episode 24: .*episode_000024.parquet: column 'goal' has type"):
        load_goal_pool(short, 0.01)

    missing = write_goal_folder(tmp_path / "missing")
    episode_path(missing, 25).unlink()
    with pytest.raises(EvaluationError, match=r"episode_000025.parquet: test episode 25 listed in split.test is missing"):
        load_goal_pool(missing, 0.01)


def test_the_light_modules_import_no_simulator_camera_or_network_code() -> None:
    """The report and viz import config, protocol and scoring: they must stay light."""
    code = (
        "import sys, pipeline.evaluation.config, pipeline.evaluation.protocol, pipeline.evaluation.scoring;"
        "print(sorted(m for m in ('mujoco', 'torch', 'cv2', 'rerun', 'open3d', 'mlflow') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"
