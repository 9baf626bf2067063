"""Fixtures of the evaluation tests: real tracked goal folders (Parquet), real
model folders (an actor's weights file and config.json, as training exports
them), tiny protocol budgets (1 s holds, 2 random sequences, 2 single goals
held 2 s)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from pipeline.core.config import from_mapping
from pipeline.core.files import atomic_write_bytes, atomic_write_json
from pipeline.core.mdp import OBS_DIM
from pipeline.core.shape import N_POINTS, polyline_length, resample_polyline
from pipeline.core.workspace import Workspace
from pipeline.dataset.episodes import SHAPE, TRACKED_EPISODE_SCHEMA, episode_path, fixed_list, write_table
from pipeline.evaluation.config import EvaluateConfig
from pipeline.evaluation.evaluate import EvaluationConfigs, EvaluationPaths
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig
from pipeline.train.actor import POLICY_KEY, actor_files
from pipeline.train.runs import CONFIG_FILE, WEIGHTS_FILE

# Ten test goals: 2 straight, 4 convex, 4 concave (mean signed bow, m); ids 20..29.
BOWS = (0.0, 0.03, -0.03, 0.004, 0.04, -0.04, 0.05, -0.05, 0.02, -0.02)
TEST_IDS = tuple(range(20, 30))
TINY = {
    "hold_s": 1.0,
    "n_random_sequences": 2,
    "n_random_sequences_robot": 2,
    "orders_per_set": 2,
    "single_hold_s": 2.0,
    "n_single_goals": 2,
    "n_single_goals_robot": 1,
    # the synthetic tracked folders have no raw collection (from_source: tests/test_from_source.py) and
    # no straight goal; one rollout seed unless a test asks for more
    "protocols": ["paper", "inversion", "random", "single"],
    "rollout_seeds": 1,
    "class_shortfall": "s_shape_stand_in",
}
REPO = Path(__file__).resolve().parents[1]
START_LEFT = np.array([0.5, 0.23, 0.0])
START_RIGHT = np.array([0.5, -0.23, 0.0])


def write_params(folder: Path, sections: dict[str, dict[str, Any]]) -> Path:
    """The repository's params.yaml with the given sections merged in, written to ``folder``."""
    data = yaml.safe_load((REPO / "params.yaml").read_text())
    for name, values in sections.items():
        data[name] = {**(data.get(name) or {}), **values}
    path = folder / "params.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def arc(bow_m: float, chord_m: float = 0.46, x_m: float = 0.5) -> np.ndarray:
    """(18, 2) arc from the left (+y) to the right (-y) gripper; mean bow ~ 0.64 * amplitude."""
    s = np.linspace(0.0, 1.0, N_POINTS)
    amp = bow_m / np.mean(np.sin(np.pi * s))
    return np.stack([x_m + amp * np.sin(np.pi * s), 0.5 * chord_m - chord_m * s], axis=1)


def rope_arc(chord_m: float, sign: float, length_m: float = 0.55, x_m: float = 0.5) -> np.ndarray:
    """(18, 2) arc of the rope's own length (0.55 m) over ``chord_m``: a goal the sim can reach."""
    s = np.linspace(0.0, 1.0, 400)

    def shape(amp: float) -> np.ndarray:
        return np.stack([x_m + sign * amp * np.sin(np.pi * s), 0.5 * chord_m - chord_m * s], axis=1)

    lo, hi = 0.0, 0.5
    for _ in range(60):  # bisection on the amplitude: length grows with it
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if polyline_length(shape(mid)) < length_m else (lo, mid)
    return resample_polyline(shape(lo), N_POINTS)


def s_curve(amplitude_m: float, chord_m: float = 0.46, x_m: float = 0.5) -> np.ndarray:
    """(18, 2) S-curve: one full sine period across the chord (mean signed bow 0)."""
    s = np.linspace(0.0, 1.0, N_POINTS)
    return np.stack([x_m + amplitude_m * np.sin(2 * np.pi * s), 0.5 * chord_m - chord_m * s], axis=1)


def end_poses(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distinct gripper poses that end episode k (what the end-pose replay must command)."""
    return np.array([0.45 + 0.001 * k, 0.2, 0.01 * k]), np.array([0.46 + 0.001 * k, -0.2, -0.01 * k])


def episode_table(k: int, goal: np.ndarray, n: int = 3, goal_width: int = 36) -> pa.Table:
    left = np.repeat(START_LEFT[None], n, axis=0)
    right = np.repeat(START_RIGHT[None], n, axis=0)
    left[-1], right[-1] = end_poses(k)
    flat = np.repeat(np.ravel(goal)[None], n, axis=0)
    return pa.table(
        {
            "episode_index": pa.array(np.full(n, k), pa.int64()),
            "frame_index": pa.array(np.arange(n), pa.int64()),
            "timestamp": pa.array(np.arange(n) / 10.0),
            "pose_left": fixed_list(left, 3),
            "pose_right": fixed_list(right, 3),
            "cmd_left": fixed_list(left, 3),
            "cmd_right": fixed_list(right, 3),
            "shape": fixed_list(np.repeat(arc(0.0).ravel()[None], n, axis=0), 36),
            "goal": fixed_list(flat[:, :goal_width] if goal_width <= 36 else flat, goal_width),
            "track_quality": pa.array(np.zeros(n, np.int8), pa.int8()),
            "gt_shape": pa.nulls(n, SHAPE),
        }
    )


def write_goal_folder(
    folder: Path,
    bows: tuple[float, ...] = BOWS,
    ids: tuple[int, ...] = TEST_IDS,
    shapes: list[np.ndarray] | None = None,
    train: dict[int, np.ndarray] | None = None,
    val: dict[int, np.ndarray] | None = None,
) -> Path:
    """A tracked folder whose split.test episodes end in the given arcs (or ``shapes``), and
    its train episodes (``train``: id -> goal; default two, ids 0 and 1); with ``val``, a split.val."""
    train = train if train is not None else {0: arc(0.01), 1: arc(0.01)}
    for k, goal in {**train, **(val or {})}.items():
        write_table(episode_path(folder, k), episode_table(k, goal), TRACKED_EPISODE_SCHEMA)
    goals = shapes if shapes is not None else [arc(b) for b in bows]
    for k, goal in zip(ids, goals, strict=True):
        write_table(episode_path(folder, k), episode_table(k, goal), TRACKED_EPISODE_SCHEMA)
    split = {"train": sorted(train), **({"val": sorted(val)} if val else {}), "test": list(ids)}
    atomic_write_json(folder / "meta" / "info.json", {"fps": 10, "split": split})
    return folder


def _goal_seeking_targets() -> np.ndarray:
    """(6, 78): the poses a goal-seeking policy aims at, linear in the observation: the grippers
    at the goal's end points, yaw 4x the goal's bow (mean x of the goal less its end points' mean x)."""
    g = np.zeros((6, OBS_DIM))
    g[0, 0], g[1, 1], g[2, 2 * (N_POINTS - 1)], g[3, 2 * (N_POINTS - 1) + 1] = 1.0, 1.0, 1.0, 1.0
    bow = np.zeros(OBS_DIM)
    bow[0 : 2 * N_POINTS : 2] = 1.0 / N_POINTS
    bow[0] -= 0.5
    bow[2 * (N_POINTS - 1)] -= 0.5
    g[4], g[5] = 4.0 * bow, -4.0 * bow
    return g


def goal_seeking_actor() -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A real D2RL actor (one hidden layer of 12 ReLUs, no batch norm) whose pre-tanh output is the
    goal-seeking target in the action scaler's [-1, 1]: ``relu(s) - relu(-s) = s``. So it maps
    (B, 78) -> (B, 6) inside the workspace, towards the goal (:func:`goal_seeking_action`)."""
    lo, hi = Workspace().action_bounds()
    eps = 1e-3
    a = 2.0 * _goal_seeking_targets() / (hi - lo)[:, None] * (1.0 + eps)  # z = x / (1 + eps): mean 0, std 1
    c = -(hi + lo) / (hi - lo)
    f32 = np.float32
    arrays = {
        "observation_mean": np.zeros(OBS_DIM, f32),
        "observation_std": np.ones(OBS_DIM, f32),
        "action_minimum": lo.astype(f32),
        "action_maximum": hi.astype(f32),
        "layer0.weight": np.concatenate([a, -a]).astype(f32),
        "layer0.bias": np.concatenate([c, -c]).astype(f32),
        "head.weight": np.concatenate([np.eye(6), -np.eye(6)], axis=1).astype(f32),
        "head.bias": np.zeros(6, f32),
    }
    spec = {
        "observation_dim": OBS_DIM,
        "action_dim": 6,
        "hidden_units": 12,
        "n_layers": 1,
        "activation": "relu",
        "dense_input": True,
        "batch_norm": False,
        "batch_norm_eps": 1e-5,
        "observation_scaler": "standard",
        "observation_scaler_eps": eps,
        "action_scaler": "min_max",
        "output": "tanh",
    }
    return spec, arrays


def goal_seeking_action(observations: np.ndarray) -> np.ndarray:
    """What :func:`goal_seeking_actor` computes, in float64."""
    lo, hi = Workspace().action_bounds()
    t = 2.0 * (np.asarray(observations) @ _goal_seeking_targets().T - lo) / (hi - lo) - 1.0
    return lo + (hi - lo) * (np.tanh(t) + 1.0) / 2.0


def save_policy(folder: Path, info: dict[str, Any] | None = None) -> Path:
    """A model folder as training exports it (weights file, config.json with ``info`` and the actor's
    ``policy`` entry) holding :func:`goal_seeking_actor`; no policy.pt, which evaluation never reads."""
    weights, entry = actor_files(*goal_seeking_actor())
    atomic_write_bytes(folder / WEIGHTS_FILE, weights)
    atomic_write_json(folder / CONFIG_FILE, {**(info or {}), POLICY_KEY: entry})
    return folder


def tiny_cfg(**over: Any) -> EvaluateConfig:
    return from_mapping(EvaluateConfig, {"workers": 1, **TINY, **over}, "evaluate")  # in this process unless asked


def tiny_configs(sim_cfg: SimConfig | None = None, **over: Any) -> EvaluationConfigs:
    """Default sim, rig and log sections with the tiny protocol."""
    return EvaluationConfigs(sim_cfg or SimConfig(), RigConfig(), LogConfig(), tiny_cfg(**over))


def out_paths(tmp_path: Path, tracked: Path | None, mode: str = "sim", run: str = "soft-aug8-s0") -> EvaluationPaths:
    return EvaluationPaths(
        tracked,
        tmp_path / "reports" / "eval" / mode / f"{run}.json",
        tmp_path / "reports" / "rerun" / mode / f"{run}.rrd",
        tmp_path / "eval_logs" / mode / run,
    )


def decode(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """All messages of an MCAP file via mcap + mcap_ros2 directly (not our reader)."""
    out: dict[str, list[tuple[int, Any]]] = {}
    with open(path, "rb") as f:
        for _, channel, message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, msg))
    return out
