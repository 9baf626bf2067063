"""pipeline.evaluation.config + protocol: the evaluate section, the goal pool read
from real tracked Parquet folders, the goal classes (straight = near the chord,
S-shapes apart) and the four protocols' sequences."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.core.config import ConfigError, from_mapping
from pipeline.core.shape import curvature_class, shape_class, signed_bow
from pipeline.dataset.episodes import TRACKED_EPISODE_SCHEMA, episode_path, write_table
from pipeline.evaluation.config import GOAL_CLASSES, EvaluateConfig, EvaluationError, check_against_logs
from pipeline.evaluation.protocol import (
    goal_classes,
    load_goal_pool,
    make_inversion_sequence,
    make_paper_sequence,
    make_random_sequences,
    make_sequences,
    make_single_sequences,
    sequence_name,
)
from pipeline.rawlog.contract import LogConfig
from tests.evalfixtures import REPO, TEST_IDS, TINY, arc, end_poses, episode_table, s_curve, write_goal_folder


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"hold_s": 1.3}, "evaluate.hold_s"),
        ({"n_shapes": 6}, "evaluate.sequence_pattern"),
        ({"sequence_pattern": ["convex"] * 7 + ["wavy"]}, "evaluate.sequence_pattern[7]"),
        ({"n_random_sequences": 3}, "evaluate.n_random_sequences"),
        ({"straight_tol_m": -0.1}, "evaluate.straight_tol_m"),
        ({"bogus": 1}, "evaluate.bogus"),
        ({"protocols": ["paper", "sideways"]}, "evaluate.protocols[1]"),
        ({"protocols": ["inversion", "random"]}, "evaluate.protocols"),
        ({"selection_protocols": ["paper", "paper"]}, "evaluate.selection_protocols"),
        ({"single_hold_s": 15.3}, "evaluate.single_hold_s"),
        ({"n_single_goals_robot": -1}, "evaluate.n_single_goals_robot"),
        ({"reachable_tol_m": 0.0}, "evaluate.reachable_tol_m"),
        ({"class_shortfall": "ignore"}, "evaluate.class_shortfall"),
        ({"s_shape_ratio": 1.5}, "evaluate.s_shape_ratio"),
    ],
)
def test_config_errors_name_the_key(over: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        from_mapping(EvaluateConfig, {**TINY, **over}, "evaluate")


FOUR = ("paper", "inversion", "random", "single")  # the protocols a synthetic pool (no raw folder) can run


def test_clocks_must_share_ticks() -> None:
    check_against_logs(EvaluateConfig(), LogConfig(), 0.002)
    with pytest.raises(ConfigError, match=r"evaluate.policy_rate_hz: must divide logs.rate_hz=20.0"):
        check_against_logs(EvaluateConfig(policy_rate_hz=3.0), LogConfig(), 0.002)
    with pytest.raises(ConfigError, match=r"logs.rate_hz: not a whole number of 0.003 s physics steps"):
        check_against_logs(EvaluateConfig(), LogConfig(), 0.003)


def test_paper_takes_the_first_goals_in_collection_order_inversion_interleaves_them(tracked: Path) -> None:
    cfg = EvaluateConfig()
    pool = load_goal_pool(tracked, cfg.straight_tol_m)
    assert [g.episode for g in pool] == list(TEST_IDS)
    assert goal_classes(pool) == {"straight": 2, "convex": 4, "concave": 4, "s_shape": 0}
    assert set(goal_classes(pool)) == set(GOAL_CLASSES)
    paper = make_paper_sequence(pool, cfg)
    # the first 2 straight (20, 23), 3 convex (21, 24, 26) and 3 concave (22, 25, 27), in collection order
    assert [g.episode for g in paper.goals] == [20, 21, 22, 23, 24, 25, 26, 27]
    assert paper.name == "paper" and paper.index == 0 and paper.hold_s == cfg.hold_s
    inversion = make_inversion_sequence(pool, cfg)
    assert tuple(g.curvature for g in inversion.goals) == cfg.sequence_pattern
    assert [g.episode for g in inversion.goals] == [21, 22, 20, 24, 25, 23, 26, 27]
    assert inversion.name == "inversion"


def test_straight_means_near_the_chord_everywhere_and_s_shapes_are_their_own_class() -> None:
    s = s_curve(0.05)
    assert abs(signed_bow(s)) < 1e-12 and curvature_class(s, 0.01) == "straight"  # what "straight" used to mean
    assert shape_class(s, 0.01) == "s_shape"
    assert shape_class(arc(0.0), 0.01) == "straight"
    assert shape_class(arc(0.004), 0.01) == "straight"  # 6 mm at the apex: within 1 cm of the chord
    assert shape_class(arc(0.008), 0.01) == "convex"  # 12.5 mm at the apex, mean bow 8 mm
    assert curvature_class(arc(0.008), 0.01) == "straight"
    assert shape_class(arc(0.03), 0.01) == "convex" and shape_class(arc(-0.03), 0.01) == "concave"
    assert shape_class(s_curve(0.004), 0.01) == "straight"
    # a strong bow with a small reverse hook at one end is that bow, not an S
    hooked = arc(-0.08)
    hooked[1, 0] += 0.04  # 1.7 cm beyond the chord, against a 12.5 cm bow
    assert shape_class(hooked, 0.01) == "concave"


def test_s_shapes_are_left_out_of_the_balanced_sequences_but_run_alone(tmp_path: Path) -> None:
    # ids 0..10: an S first, then the default classes; the S has a mean bow of 0 (old "straight")
    shapes = [s_curve(0.05), *(arc(b) for b in (0.0, 0.03, -0.03, 0.004, 0.04, -0.04, 0.05, -0.05, 0.02, -0.02))]
    folder = write_goal_folder(tmp_path / "t", shapes=shapes, ids=tuple(range(11)))
    cfg = EvaluateConfig(
        n_random_sequences=4, orders_per_set=2, single_hold_s=3.0, n_single_goals=0, protocols=FOUR, rollout_seeds=1
    )
    pool = load_goal_pool(folder, cfg.straight_tol_m)
    assert pool[0].curvature == "s_shape" and goal_classes(pool)["s_shape"] == 1
    assert [g.episode for g in make_paper_sequence(pool, cfg).goals] == [1, 2, 3, 4, 5, 6, 7, 8]
    assert 0 not in [g.episode for g in make_inversion_sequence(pool, cfg).goals]
    for seq in make_random_sequences(pool, cfg, 4):
        assert 0 not in [g.episode for g in seq.goals]
    single = make_single_sequences(pool, cfg, len(pool))
    assert [[g.episode for g in s.goals] for s in single] == [[k] for k in range(11)]
    assert [s.name for s in single[:2]] == ["single_000", "single_001"] and {s.hold_s for s in single} == {3.0}
    assert [s.kind for s in make_sequences(pool, cfg, "sim")] == ["paper", "inversion"] + ["random"] * 4 + ["single"] * 11


def test_nearest_s_shapes_stand_in_for_a_class_the_pool_lacks(tmp_path: Path) -> None:
    """As the default collection's pool: no straight goal at all (the rope always sags from its chord)."""
    shapes = [s_curve(0.06), *(arc(b) for b in (0.03, -0.03, 0.04, -0.04, 0.05, -0.05)), s_curve(0.02), s_curve(0.03)]
    folder = write_goal_folder(tmp_path / "t", shapes=shapes, ids=tuple(range(9)))
    pool = load_goal_pool(folder, 0.01)
    assert goal_classes(pool) == {"straight": 0, "convex": 3, "concave": 3, "s_shape": 3}
    stand_in = EvaluateConfig(class_shortfall="s_shape_stand_in")
    paper = make_paper_sequence(pool, stand_in)
    # the two flattest S-shapes (episodes 7 and 8, not 0) stand in for the two straight goals, in collection order
    assert [g.episode for g in paper.goals] == [1, 2, 3, 4, 5, 6, 7, 8]
    assert {g.episode: g.stands_for for g in paper.goals if g.stands_for} == {7: "straight", 8: "straight"}
    assert all(g.curvature == "s_shape" for g in paper.goals if g.stands_for)
    inversion = make_inversion_sequence(pool, stand_in)
    assert [g.episode for g in inversion.goals if g.stands_for == "straight"] == [7, 8]
    with pytest.raises(EvaluationError, match=r"too few straight.*straight: 0/2.*class_shortfall=error"):
        make_paper_sequence(pool, EvaluateConfig())  # the default: no stand-ins


def test_protocols_and_their_mode_budgets(tracked: Path) -> None:
    pool = load_goal_pool(tracked, 0.01)
    cfg = EvaluateConfig(
        n_random_sequences=2,
        n_random_sequences_robot=0,
        n_single_goals=3,
        n_single_goals_robot=1,
        protocols=FOUR,
        rollout_seeds=1,
    )
    kinds = [s.kind for s in make_sequences(pool, cfg, "sim")]
    assert kinds == ["paper", "inversion", "random", "random", "single", "single", "single"]
    robot = make_sequences(pool, cfg, "robot")
    assert [s.kind for s in robot] == ["paper", "inversion", "single"] and robot[-1].goals[0].episode == 20
    assert [s.kind for s in make_sequences(pool, cfg, "sim", cfg.protocols_for("train"))] == ["paper", "inversion"]
    assert cfg.protocols_for("test") == FOUR and EvaluateConfig().protocols_for("test") == (*FOUR, "from_source")
    every = make_sequences(
        pool, EvaluateConfig(n_random_sequences=0, n_single_goals=0, rollout_seeds=1), "sim", ["single", "paper"]
    )
    assert [s.kind for s in every] == ["paper"] + ["single"] * 10  # n_single_goals 0: every goal; protocols in fixed order
    assert sequence_name("inversion", 0) == "inversion" and sequence_name("single", 3) == "single_002"


def test_every_sequence_runs_under_each_rollout_seed(tracked: Path) -> None:
    pool = load_goal_pool(tracked, 0.01)
    cfg = EvaluateConfig(n_random_sequences=2, n_single_goals=2, protocols=FOUR, rollout_seeds=3, rollout_seeds_robot=1)
    specs = make_sequences(pool, cfg, "sim")
    once = make_sequences(pool, cfg, "sim", rollout_seeds=1)
    assert len(specs) == 3 * len(once)
    assert [s.name for s in specs[: len(once)]] == [s.name for s in once]  # seed 0: the names and goals as before
    assert {s.rollout_seed for s in specs} == {0, 1, 2}
    assert "paper_r2" in {s.name for s in specs} and "single_001_r1" in {s.name for s in specs}
    for r in (1, 2):
        again = [s for s in specs if s.rollout_seed == r]
        assert [[g.episode for g in s.goals] for s in again] == [[g.episode for g in s.goals] for s in once]
    assert len(make_sequences(pool, cfg, "robot")) == len(make_sequences(pool, cfg, "robot", rollout_seeds=1))
    assert cfg.n_rollout_seeds("sim", "val") == cfg.selection_rollout_seeds == 1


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
    robot_cfg = EvaluateConfig(n_random_sequences=6, n_random_sequences_robot=3, orders_per_set=3)
    robot = [s for s in make_sequences(pool, robot_cfg, "robot") if s.kind == "random"]
    assert [[g.episode for g in s.goals] for s in robot] == [[g.episode for g in s.goals] for s in seqs[:3]]


def test_training_goals_only_on_request(tracked: Path) -> None:
    assert [g.episode for g in load_goal_pool(tracked, 0.01, "train")] == [0, 1]
    with pytest.raises(ConfigError, match="--goal-split"):
        load_goal_pool(tracked, 0.01, "validation")


def test_too_few_goals_of_a_class_is_an_error_naming_the_class(tmp_path: Path) -> None:
    folder = write_goal_folder(tmp_path / "t", bows=(0.0, 0.03, 0.04, 0.05, -0.03, -0.04, -0.05), ids=tuple(range(7)))
    pool = load_goal_pool(folder, 0.01)
    with pytest.raises(EvaluationError, match=r"too few straight.*straight: 1/2"):
        make_paper_sequence(pool, EvaluateConfig())
    with pytest.raises(EvaluationError, match=r"too few straight.*1 of them S-shapes"):
        make_inversion_sequence(
            load_goal_pool(write_goal_folder(tmp_path / "s", shapes=[s_curve(0.05)], ids=(3,)), 0.01), EvaluateConfig()
        )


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


@pytest.mark.slow
def test_the_light_modules_import_no_simulator_camera_or_network_code() -> None:
    """The report and viz import config, protocol and scoring: they must stay light."""
    code = (
        "import sys, pipeline.evaluation.config, pipeline.evaluation.protocol, pipeline.evaluation.scoring, pipeline.evaluation.metrics;"
        "print(sorted(m for m in ('mujoco', 'torch', 'cv2', 'rerun', 'open3d', 'mlflow') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"
