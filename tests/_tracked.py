"""Tiny synthetic tracked datasets (real Parquet, TRACKED_EPISODE_SCHEMA) for tests.

Episode k moves both grippers from where episode k-1 ended (or, at a
session's first episode, from the straight start) to a random target in the
workspace; the shape is an 18-point arc between the grippers
whose bow follows the yaw difference. Not physics, only plausible numbers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.core.files import atomic_write_json
from pipeline.core.shape import N_POINTS
from pipeline.core.workspace import Workspace
from pipeline.dataset.episodes import SHAPE, TRACKED_EPISODE_SCHEMA, episode_path, fixed_list, session_runs, write_table


def synthetic_shape(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(F, 3) x 2 poses -> (F, 36) arc between the grippers."""
    s = np.linspace(0.0, 1.0, N_POINTS)
    a, b = left[:, None, :2], right[:, None, :2]
    chord = b - a
    normal = np.stack([chord[..., 1], -chord[..., 0]], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    bow = 0.1 * (left[:, 2] - right[:, 2])[:, None, None]
    pts = a + s[None, :, None] * chord + bow * np.sin(math.pi * s)[None, :, None] * normal
    return pts.reshape(len(left), -1)


def episode_table(index: int, start: tuple[np.ndarray, np.ndarray], target: tuple[np.ndarray, np.ndarray], n: int) -> pa.Table:
    t = np.linspace(0.0, 1.0, n)[:, None]
    w = t * t * (3 - 2 * t)  # smoothstep: a point-to-point motion
    left = start[0] + w * (target[0] - start[0])
    right = start[1] + w * (target[1] - start[1])
    shape = synthetic_shape(left, right)
    return pa.table(
        {
            "episode_index": pa.array(np.full(n, index), pa.int64()),
            "frame_index": pa.array(np.arange(n), pa.int64()),
            "timestamp": pa.array(np.arange(n) / 10.0),
            "pose_left": fixed_list(left, 3),
            "pose_right": fixed_list(right, 3),
            "cmd_left": fixed_list(np.repeat(target[0][None], n, axis=0), 3),
            "cmd_right": fixed_list(np.repeat(target[1][None], n, axis=0), 3),
            "shape": fixed_list(shape, 36),
            "goal": fixed_list(np.repeat(shape[-1:], n, axis=0), 36),
            "track_quality": pa.array(np.zeros(n, np.int8), pa.int8()),
            "gt_shape": pa.nulls(n, SHAPE),
        }
    )


def write_tracked(
    folder: Path,
    n_episodes: int = 10,
    test_ids: Sequence[int] = (8, 9),
    seed: int = 0,
    frames: tuple[int, int] = (6, 12),
    sessions: Sequence[int] | None = None,
) -> Path:
    """Write ``n_episodes`` consecutive episodes + ``meta/info.json`` into ``folder``.

    ``sessions`` (one per episode) adds each episode's session and the ``sessions`` runs to
    info.json, as ingest writes them; None writes neither (an info.json of one session).
    """
    rng = np.random.default_rng(seed)
    ws = Workspace()
    lo_l, hi_l = ws.pose_bounds("left")
    lo_r, hi_r = ws.pose_bounds("right")
    straight = (np.array([0.5, 0.2, 0.0]), np.array([0.5, -0.2, 0.0]))
    pose = straight
    for k in range(n_episodes):
        if sessions is not None and k > 0 and sessions[k] != sessions[k - 1]:
            pose = straight
        target = (rng.uniform(lo_l, hi_l), rng.uniform(lo_r, hi_r))
        n = int(rng.integers(frames[0], frames[1] + 1))
        write_table(episode_path(folder, k), episode_table(k, pose, target, n), TRACKED_EPISODE_SCHEMA)
        pose = target
    train = [k for k in range(n_episodes) if k not in set(test_ids)]
    info: dict = {"fps": 10, "split": {"train": train, "test": list(test_ids)}}
    if sessions is not None:
        info["sessions"] = session_runs([(k, int(sessions[k])) for k in range(n_episodes)])
        info["episodes"] = [{"episode_index": k, "session": int(sessions[k])} for k in range(n_episodes)]
    atomic_write_json(Path(folder) / "meta" / "info.json", info)
    return Path(folder)
