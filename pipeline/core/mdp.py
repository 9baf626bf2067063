"""The MDP's observation and action layout (paper eq. 3), defined once.

Observation ``g || s`` (78-D, float): the goal shape ``q^d`` (18 x 2, x/y
interleaved), then the current shape ``q^c`` (18 x 2), then the measured
gripper poses in action order ``[xl, yl, xr, yr, yaw_l, yaw_r]``.

Action (6-D): the commanded gripper poses ``[p_l^d (2) | p_r^d (2) | o_l^d |
o_r^d]`` in the table frame (metres, radians); see
:func:`pipeline.core.workspace.poses_to_action`.

Every producer (augmentation, the env, the evaluation loop) builds
observations with :func:`make_observation`, and every consumer that reads
parts of one (the baseline, the end-pose replay, Minari export) uses
:func:`split_observation`. Light on purpose: numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.shape import N_POINTS
from pipeline.core.workspace import action_to_poses, poses_to_action

SHAPE_DIM = 2 * N_POINTS  # 36
POSE_DIM = 6  # both grippers' (x, y, yaw), in action order
ACTION_DIM = 6
OBS_DIM = 2 * SHAPE_DIM + POSE_DIM  # 78

GOAL_SLICE = slice(0, SHAPE_DIM)
SHAPE_SLICE = slice(SHAPE_DIM, 2 * SHAPE_DIM)
POSE_SLICE = slice(2 * SHAPE_DIM, OBS_DIM)

OBSERVATION_LAYOUT = "[goal shape (36) | shape (36) | p_l (2) | p_r (2) | o_l | o_r]"
ACTION_LAYOUT = "[p_l^d (2) | p_r^d (2) | o_l^d | o_r^d] = [xl, yl, xr, yr, yaw_l, yaw_r]"


@dataclass(frozen=True)
class Observation:
    """One observation split into its parts (shapes are (N_POINTS, 2))."""

    goal: np.ndarray
    shape: np.ndarray
    left: np.ndarray  # (x, y, yaw)
    right: np.ndarray


def make_observation(goal: np.ndarray, shape: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Eq. (3): ``[q^d (36) || q^c (36), p_l (2), p_r (2), o_l, o_r]`` (goal first), float64."""
    return np.concatenate([np.ravel(goal), np.ravel(shape), poses_to_action(left, right)]).astype(np.float64)


def make_observations(goals: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Rows ``g || s`` from goal rows (T, 36) and state rows (T, 42) of :func:`state_rows`."""
    return np.concatenate([np.asarray(goals), np.asarray(states)], axis=-1)


def state_rows(shapes: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The state part ``s`` (T, 42) of T frames: flattened shapes, then the poses in action order."""
    shapes = np.asarray(shapes)
    return np.concatenate([shapes.reshape(shapes.shape[0], SHAPE_DIM), poses_to_action(left, right)], axis=1)


def split_observation(obs: np.ndarray) -> Observation:
    """The parts of one 78-D observation."""
    obs = np.asarray(obs)
    if obs.shape[-1] != OBS_DIM:
        raise ValueError(f"observation has {obs.shape[-1]} values, expected {OBS_DIM} ({OBSERVATION_LAYOUT})")
    left, right = action_to_poses(obs[..., POSE_SLICE])
    return Observation(
        goal=obs[..., GOAL_SLICE].reshape(*obs.shape[:-1], N_POINTS, 2),
        shape=obs[..., SHAPE_SLICE].reshape(*obs.shape[:-1], N_POINTS, 2),
        left=left,
        right=right,
    )
