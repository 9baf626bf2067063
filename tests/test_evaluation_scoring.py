"""pipeline.evaluation.scoring + metrics: real MCAP evaluation logs written with the
contract's writer, decoded and scored; the statistics, the protocols section and
the reachability on hand-made scores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.core.errors import DataError
from pipeline.core.shape import N_POINTS, resample_polyline, rmse
from pipeline.evaluation.config import EvaluateConfig, EvaluationError
from pipeline.evaluation.metrics import (
    build_metrics,
    inversion_metrics,
    mlflow_metrics,
    order_sensitivity,
    reachability,
    rmse_stats,
)
from pipeline.evaluation.scoring import GoalScore, SequenceScore, find_sequence_logs, read_sequence_log, score_sequence
from pipeline.rawlog.contract import LogConfig, LogWriter
from tests.evalfixtures import arc

LOGS = LogConfig()
SEC = 1_000_000_000


def write_sequence_log(
    path: Path,
    kind: str,
    index: int,
    goals: list[tuple[int, float]],
    bows_at: dict[int, float],
    end_s: int,
    stand_ins: tuple[int, ...] = (),
    **start: object,
) -> Path:
    """A log whose ground-truth centreline is ``arc(bows_at[t])`` at each whole second t,
    with goal j (source episode, bow) active from second j to j + 1."""
    with LogWriter(path, LOGS) as w:
        w.write_event(0, {"type": "start", "episode": index, "sequence": kind, "policy": "p", "material": "soft", **start})
        for t in range(end_s + 1):
            xy = arc(bows_at[t])
            w.write_centreline(t * SEC, np.column_stack([xy, np.zeros(len(xy))]))
            w.write_pose(LOGS.topics.left_pose, t * SEC, np.array([0.5, 0.23, 0.0]))
            w.write_pose(LOGS.topics.right_pose, t * SEC, np.array([0.5, -0.23, 0.0]))
            if t < len(goals):
                episode, bow = goals[t]
                event = {
                    "type": "goal",
                    "episode": index,
                    "index": t,
                    "source_episode": episode,
                    "shape": arc(bow).ravel().tolist(),
                }
                w.write_event(t * SEC, event | ({"stands_for": "straight"} if episode in stand_ins else {}))
        w.write_event(end_s * SEC, {"type": "end", "episode": index})
        w.commit()
    return path


def test_each_goal_is_scored_at_the_end_of_its_window(tmp_path: Path) -> None:
    # goal 0 (convex) active over [0, 1] s, goal 1 (concave) over [1, 2] s; the shape at 1 s
    # and 2 s is what each window ends on.
    bows = {0: 0.0, 1: 0.02, 2: -0.04}
    path = write_sequence_log(tmp_path / "paper.mcap", "paper", 0, [(21, 0.03), (22, -0.03)], bows, 2, eval_mode="sim")
    log = read_sequence_log(path, LOGS)
    assert (log.kind, log.name, log.policy, log.eval_mode, log.default_source) == ("paper", "paper", "p", "sim", "ground_truth")
    assert [(g.episode, g.start_ns, g.end_ns) for g in log.goals] == [(21, 0, SEC), (22, SEC, 2 * SEC)]
    score = score_sequence(log, 0.01)
    # the logged centreline is resampled to 18 points by arc length; the goal is used as logged
    want = [float(rmse(arc(g), resample_polyline(arc(b), N_POINTS))) for g, b in ((0.03, 0.02), (-0.03, -0.04))]
    np.testing.assert_allclose(score.rmse, want, atol=1e-12)
    assert [g.curvature for g in score.goals] == ["convex", "concave"]
    assert [g.reached_curvature for g in score.goals] == ["convex", "concave"]
    assert [g.inversion_required(0.01) for g in score.goals] == [False, True]  # goal 1 started convex
    assert inversion_metrics(score.goals, 0.01) == {
        "inversion_success": 1.0,
        "inversion_success_required": 1.0,
        "n_inversions_required": 1.0,
    }


def test_metrics_from_a_paper_and_two_random_logs(tmp_path: Path) -> None:
    cfg = EvaluateConfig(n_shapes=2, sequence_pattern=("convex", "concave"))
    goals = [(21, 0.03), (22, -0.03)]
    paths = [
        write_sequence_log(tmp_path / "paper.mcap", "paper", 0, goals, {0: 0.0, 1: 0.03, 2: 0.0}, 2),
        write_sequence_log(tmp_path / "random_000.mcap", "random", 1, goals, {0: 0.0, 1: 0.02, 2: -0.02}, 2, set=0, order=0),
        write_sequence_log(
            tmp_path / "random_001.mcap", "random", 2, goals[::-1], {0: 0.0, 1: -0.01, 2: 0.03}, 2, set=0, order=1
        ),
    ]
    assert find_sequence_logs(tmp_path) == sorted(paths)
    logs = [read_sequence_log(p, LOGS) for p in paths]
    metrics, scores = build_metrics(logs, cfg, "sim", "p", "soft")
    paper = scores[0].rmse
    assert metrics["rmse_per_shape"] == paper.tolist() and metrics["rmse_std"] == pytest.approx(paper.std())
    assert metrics["inversion_success"] == 0.5  # the concave goal ended straight
    rand = metrics["random"]
    assert (rand["n_sequences"], rand["n_sets"]) == (2, 1)
    per_goal = {
        21: [scores[1].goals[0].rmse_m, scores[2].goals[1].rmse_m],
        22: [scores[1].goals[1].rmse_m, scores[2].goals[0].rmse_m],
    }
    assert rand["order_sensitivity"] == pytest.approx(np.mean([np.std(v) for v in per_goal.values()]))
    assert rand["order_sensitivity_sequence"] == pytest.approx(np.std([scores[1].rmse.mean(), scores[2].rmse.mean()]))
    flat = mlflow_metrics({**metrics, "wall_s": 3.0}, "eval_sim")
    assert flat["eval_sim/rmse_mean"] == metrics["rmse_mean"] and flat["eval_sim/rmse_shape_1"] == paper[1]
    assert flat["eval_sim/random_order_sensitivity"] == rand["order_sensitivity"] and flat["eval_sim/wall_s"] == 3.0


def test_protocols_section_per_goal_and_the_oracles_reachability(tmp_path: Path) -> None:
    cfg = EvaluateConfig(n_shapes=2, sequence_pattern=("convex", "concave"))
    goals = [(21, 0.03), (22, -0.03)]
    paths = [
        write_sequence_log(tmp_path / "paper.mcap", "paper", 0, goals, {0: 0.0, 1: 0.03, 2: 0.0}, 2, stand_ins=(22,)),
        write_sequence_log(tmp_path / "inversion.mcap", "inversion", 0, goals[::-1], {0: 0.0, 1: -0.03, 2: 0.02}, 2),
        write_sequence_log(tmp_path / "single_000.mcap", "single", 1, goals[:1], {0: 0.0, 1: 0.029}, 1),
        write_sequence_log(tmp_path / "single_001.mcap", "single", 2, goals[1:], {0: 0.0, 1: 0.03}, 1),
    ]
    metrics, scores = build_metrics([read_sequence_log(p, LOGS) for p in paths], cfg, "sim", "p", "soft")
    protocols = metrics["protocols"]
    assert list(protocols) == ["paper", "inversion", "single"]  # in protocol order, whatever the file order
    paper = protocols["paper"]
    assert [(g["episode"], g["class"], g["sequence"], g["position"]) for g in paper["goals"]] == [
        (21, "convex", "paper", 0),
        (22, "concave", "paper", 1),
    ]
    assert [g["rmse_m"] for g in paper["goals"]] == metrics["rmse_per_shape"]
    assert paper["goals"][1]["stands_for"] == "straight" and "stands_for" not in paper["goals"][0]
    assert [(g["episode"], g["sequence"]) for g in protocols["single"]["goals"]] == [(21, "single_000"), (22, "single_001")]
    assert protocols["inversion"]["n_goals"] == 2 and protocols["inversion"]["n_sequences"] == 1
    assert metrics["selection_rmse_m"] == pytest.approx(np.mean([p["mean"] for p in protocols.values()]))
    flat = mlflow_metrics(metrics, "eval_sim")
    assert flat["eval_sim/single_rmse_mean"] == protocols["single"]["mean"]

    # Reachability: the single protocol's RMSE per goal, flagged against the threshold.
    single = {g["episode"]: g["rmse_m"] for g in protocols["single"]["goals"]}
    assert single[21] < 0.01 < single[22]  # goal 22 (concave) ended convex
    reach = reachability(protocols, 0.01)
    assert (reach["protocol"], reach["tol_m"], reach["n_goals"], reach["n_reachable"]) == ("single", 0.01, 2, 1)
    assert reach["unreachable"] == [22]
    assert [(g["episode"], g["class"], g["rmse_m"], g["reachable"]) for g in reach["goals"]] == [
        (21, "convex", single[21], True),
        (22, "concave", single[22], False),
    ]
    without_single = reachability({k: v for k, v in protocols.items() if k != "single"}, 0.01)
    assert without_single["protocol"] == "paper" and without_single["n_goals"] == 2
    assert reachability({}, 0.01) == {
        "protocol": None,
        "tol_m": 0.01,
        "n_goals": 0,
        "n_reachable": 0,
        "unreachable": [],
        "goals": [],
    }


def test_statistics_of_empty_and_single_order_sets() -> None:
    assert rmse_stats([]) == {"rmse_mean": None, "rmse_std": None, "rmse_min": None, "rmse_max": None}
    assert rmse_stats([0.1, 0.3]) == {
        "rmse_mean": pytest.approx(0.2),
        "rmse_std": pytest.approx(0.1),
        "rmse_min": 0.1,
        "rmse_max": 0.3,
    }
    g = GoalScore(0, 1, "straight", arc(0.0), arc(0.0), arc(0.0), 0.01, 0.0, 0.0, "straight")
    lone = SequenceScore("random", 1, 0, 0, "ground_truth", Path("r.mcap"), (g,))
    assert order_sensitivity([lone]) == {"order_sensitivity": None, "order_sensitivity_sequence": None}
    assert g.sign_reached is None and inversion_metrics([g], 0.01)["inversion_success"] is None


def test_broken_logs_name_the_file(tmp_path: Path) -> None:
    log = tmp_path / "paper.mcap"
    with LogWriter(log, LOGS) as w:
        w.write_event(0, {"type": "start", "episode": 0, "sequence": "paper"})
        w.write_event(0, {"type": "goal", "episode": 0, "index": 0, "source_episode": 7, "shape": [0.5] * 35})
        w.write_event(10, {"type": "end", "episode": 0})
        w.commit()
    with pytest.raises(EvaluationError, match=r"paper.mcap: goal 0 \(test episode 7\): shape has 35 values, expected 36"):
        read_sequence_log(log, LOGS)

    cut = write_sequence_log(tmp_path / "cut" / "paper.mcap", "paper", 0, [(21, 0.03)], {0: 0.0, 1: 0.01}, 1)
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(EvaluationError, match=r"cut[/\\]paper.mcap: (damaged log|no end event)"):
        read_sequence_log(cut, LOGS)

    (tmp_path / "text.mcap").write_text("not a log")
    with pytest.raises(DataError, match=r"text.mcap: not an MCAP file"):
        read_sequence_log(tmp_path / "text.mcap", LOGS)
    with pytest.raises(EvaluationError, match=r"empty: no \*.mcap evaluation logs"):
        (tmp_path / "empty").mkdir()
        find_sequence_logs(tmp_path / "empty")
