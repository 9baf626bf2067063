"""The Gymnasium goal-conditioned wrapper drives the real sim; registered, it passes check_env."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from pipeline.core.shape import rmse
from pipeline.interop.env import DloShapeEnv
from pipeline.interop.registration import ENV_ID, MAX_EPISODE_STEPS
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig


def test_goal_env_contract_and_reward() -> None:
    env = DloShapeEnv("soft", max_steps=3)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert obs["observation"].shape == (42,) and obs["desired_goal"].shape == (36,)
    assert env.observation_space.contains(obs)
    goal = obs["desired_goal"].astype(np.float64)
    # The generated goal is a reachable, non-straight shape: not the start.
    assert rmse(goal, obs["achieved_goal"].astype(np.float64)) > 0.005
    action = env.action_space.sample()
    obs2, reward, terminated, truncated, info = env.step(action)
    assert reward == env.compute_reward(obs2["achieved_goal"], obs2["desired_goal"], info)
    assert np.isclose(-reward, rmse(goal, obs2["achieved_goal"].astype(np.float64)))
    assert not terminated and not truncated
    # The measured poses move towards the commanded action.
    assert np.linalg.norm(obs2["observation"][36:40] - action[:4]) < np.linalg.norm(obs["observation"][36:40] - action[:4])
    # compute_reward is vectorised, as HER-style relabelling code expects.
    batch = env.compute_reward(np.stack([goal, goal]), np.stack([goal, goal + 0.01]), {})
    assert batch.shape == (2,) and batch[0] == 0.0 and np.isclose(batch[1], -np.sqrt(2) * 0.01)
    env.close()


def test_goal_from_options() -> None:
    env = DloShapeEnv("elastic", max_steps=1)
    straight = np.stack([np.full(18, 0.5), np.linspace(0.275, -0.275, 18)], axis=1).ravel()
    obs, _ = env.reset(seed=1, options={"goal": straight})
    assert np.allclose(obs["desired_goal"], straight)
    # the env starts where every sequence does: the rig's start (grippers at the stretch limit, bowed ~3 cm)
    start = SimRig(SimConfig(), RigConfig(), "elastic")
    start.reset_start()
    assert rmse(start.sim.shape().ravel(), obs["achieved_goal"].astype(np.float64)) < 1e-6
    assert 0.01 < rmse(straight, obs["achieved_goal"].astype(np.float64)) < 0.03
    _, _, _, truncated, _ = env.step(env.action_space.sample())
    assert truncated
    env.close()


@pytest.mark.slow
def test_registered_env_passes_gymnasium_check_env() -> None:
    env = gym.make(ENV_ID, material="soft")
    assert isinstance(env.unwrapped, DloShapeEnv) and env.unwrapped.material == "soft"
    # The spec says when episodes truncate, and it is when the env itself does.
    assert env.spec is not None and env.spec.max_episode_steps == MAX_EPISODE_STEPS == env.unwrapped.max_steps == 20
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # reset determinism, spaces, step API, rgb_array render
    # The one recommendation left: actions are gripper poses in metres and radians, not [-1, 1].
    others = [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)]
    assert not others, others
    env.close()


def test_rescale_action_wrapper_maps_unit_box_onto_the_workspace() -> None:
    """The documented way to a [-1, 1] action space (pipeline/interop/env.py): RescaleAction, affine onto the bounds."""
    env = DloShapeEnv("soft", max_steps=1)
    wrapped = gym.wrappers.RescaleAction(env, -1.0, 1.0)
    lo, hi = env.action_space.low, env.action_space.high
    assert np.all(wrapped.action_space.low == -1.0) and np.all(wrapped.action_space.high == 1.0)
    assert np.allclose(wrapped.action(np.full(6, -1.0, np.float32)), lo) and np.allclose(
        wrapped.action(np.ones(6, np.float32)), hi
    )
    assert np.allclose(wrapped.action(np.zeros(6, np.float32)), (lo + hi) / 2)
    env.close()


@pytest.mark.slow
def test_make_by_module_path_in_a_fresh_interpreter() -> None:
    # gymnasium 1.0 has no entry-point plugins: "module:id" imports the registering module.
    code = (
        "import gymnasium as gym; "
        f"env = gym.make('pipeline.interop.registration:{ENV_ID}', material='elastic'); "
        "print(type(env.unwrapped).__name__, env.unwrapped.material, env.spec.id)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    assert out.split() == ["DloShapeEnv", "elastic", ENV_ID]
