"""TD3+BC training of the goal-conditioned shape-control policy (paper §IV-A, "Training Procedure").

Contract
--------
Input: a :class:`~pipeline.dataset.relabel.GoalDataset` (``dataset.npz`` written by
the augment stage: 78-D ``g || s`` observations, 6-D desired-pose actions,
``-RMSE`` rewards, terminals). Output (:func:`export_model`) in
``processed/models/<group>/<run>/``:

* ``policy_weights.npz`` and config.json's ``policy`` entry: the greedy actor
  as data (:mod:`pipeline.train.actor`), what evaluation loads;
* ``policy.pt``: TorchScript greedy policy (d3rlpy ``save_policy``,
  :func:`policy_bytes`: the same bytes for the same policy), the deployment
  export; loads with ``torch.jit.load`` alone and maps a batch of raw (N, 78)
  observations to (N, 6) desired poses ``[xl, yl, xr, yr, yaw_l, yaw_r]``
  inside the workspace. Both scalers are inside the graph.
* ``model.d3``: the full d3rlpy model (``d3rlpy.load_learnable``; import
  :mod:`pipeline.train.networks` first so the D2RL encoder type is registered);
* ``config.json``: resolved config, run spec, dataset digest, versions;
* ``metrics.json``: final losses, steps/s, wall time, steps.

Method (paper): TD3+BC (Fujimoto & Gu 2021) in d3rlpy,
``pi = argmax E[lambda Q(s, pi(s, g), g) - (pi(s, g) - a)^2]`` with
``lambda = alpha / mean|Q|``. Actor and critic are D2RL networks (Sinha et
al. 2020, :mod:`pipeline.train.networks`): the input (the state, or state-action for the critic) is
concatenated to the input of every hidden layer; 4 x 256 ReLU layers with
batch norm and 0.5 dropout; Adam (0.9, 0.999, 1e-8), lr 1e-4 for both, batch
256, gamma 0.95, 1e6 steps in the paper. Observations are standardised
(mean/std of the dataset); actions are min-max scaled to [-1, 1] with the
workspace bounds, so the tanh actor can only command poses inside W_k.

Sampling: transitions are drawn uniformly with replacement, as d3rlpy's
``ReplayBuffer.sample_transition_batch`` with its ``BasicTransitionPicker``
does (next observation from the next row, zeros after a terminal), but
vectorised over precomputed arrays: the per-transition Python loop of
d3rlpy costs more than the gradient step of this small network on CPU.

Resumability: every ``checkpoint_every_steps`` the full model (d3rlpy
``save``: networks, target networks, Adam states, scalers), the step count
and the RNG states (torch, sampler) are written, then ``latest.json`` is
replaced atomically. A later call with the same fingerprint (learning
config, run spec, dataset digest, device) continues from there, so a killed run ends with the
same step count, and the same weights, as an uninterrupted one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import d3rlpy
import numpy as np
import torch
from d3rlpy.algos import TD3PlusBC, TD3PlusBCConfig
from d3rlpy.base import LearnableConfigWithShape
from d3rlpy.dataset import TransitionMiniBatch
from d3rlpy.logging import D3RLPyLogger, NoopAdapterFactory
from d3rlpy.optimizers import AdamFactory
from d3rlpy.preprocessing import MinMaxActionScaler, StandardObservationScaler

from pipeline.core.digests import arrays_digest, json_digest
from pipeline.core.mdp import ACTION_DIM, OBS_DIM
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import Workspace
from pipeline.dataset.relabel import GoalDataset
from pipeline.train.checkpoints import (
    load_checkpoint,
    restore_rng,
    rng_state,
    run_fingerprint,
    save_checkpoint,
)
from pipeline.train.config import TD3PlusBCHyperparams, TrainConfig
from pipeline.train.networks import D2RLEncoderFactory
from pipeline.train.runs import RunSpec


def observation_stats(observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean/std for d3rlpy's StandardObservationScaler (it adds eps 1e-3)."""
    obs = np.asarray(observations, dtype=np.float64)
    return obs.mean(axis=0), obs.std(axis=0)


def make_algo(
    hp: TD3PlusBCHyperparams,
    spec: RunSpec,
    workspace: Workspace,
    obs_mean: np.ndarray,
    obs_std: np.ndarray,
    device: str = "cpu",
) -> TD3PlusBC:
    """A built (not yet trained) d3rlpy TD3+BC with D2RL networks and both scalers (``spec`` at a numeric α),
    on ``device`` (``train.execution.device``)."""
    alpha = spec.fixed_alpha  # a select run must be resolved (pipeline.train.groups.resolve) before training
    encoder = D2RLEncoderFactory(
        hidden_units=hp.hidden_units,
        n_layers=hp.n_layers,
        use_batch_norm=hp.batch_norm,
        dropout_rate=hp.dropout,
    )
    optim = AdamFactory(betas=tuple(hp.adam_betas), eps=hp.adam_eps)
    lo, hi = workspace.action_bounds()
    algo = TD3PlusBCConfig(
        actor_learning_rate=hp.actor_learning_rate,
        critic_learning_rate=hp.critic_learning_rate,
        actor_optim_factory=optim,
        critic_optim_factory=optim,
        actor_encoder_factory=encoder,
        critic_encoder_factory=encoder,
        batch_size=hp.batch_size,
        gamma=hp.gamma,
        tau=hp.tau,
        n_critics=hp.n_critics,
        target_smoothing_sigma=hp.target_smoothing_sigma,
        target_smoothing_clip=hp.target_smoothing_clip,
        alpha=alpha,
        update_actor_interval=hp.update_actor_interval,
        observation_scaler=StandardObservationScaler(mean=np.asarray(obs_mean), std=np.asarray(obs_std)),
        action_scaler=MinMaxActionScaler(minimum=lo, maximum=hi),
    ).create(device=device)
    algo.create_impl((OBS_DIM,), ACTION_DIM)
    return algo


class TransitionSampler:
    """Uniform mini-batches of transitions, as d3rlpy's BasicTransitionPicker builds them.

    Actions are clipped to the workspace bounds: the action scaler maps the
    bounds to [-1, 1], the range of the tanh actor.
    """

    def __init__(self, dataset: GoalDataset, workspace: Workspace):
        rows = dataset.rows
        obs = np.asarray(rows["observations"], dtype=np.float32)
        lo, hi = workspace.action_bounds()
        actions = np.clip(np.asarray(rows["actions"], dtype=np.float64), lo, hi).astype(np.float32)
        terminal = np.asarray(rows["terminals"], dtype=np.float32)
        self.n_clipped = int(np.sum(np.any(actions != np.asarray(rows["actions"], dtype=np.float32), axis=1)))
        after = terminal[:, None] > 0
        self.observations = obs
        self.actions = actions
        self.rewards = np.asarray(rows["rewards"], dtype=np.float32)[:, None]
        self.terminals = terminal[:, None]
        self.next_observations = np.where(after, 0.0, np.roll(obs, -1, axis=0)).astype(np.float32)
        self.next_actions = np.where(after, 0.0, np.roll(actions, -1, axis=0)).astype(np.float32)
        self.intervals = np.ones_like(self.terminals)

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    def batch(self, index: np.ndarray) -> TransitionMiniBatch:
        return TransitionMiniBatch(
            observations=self.observations[index],
            actions=self.actions[index],
            rewards=self.rewards[index],
            next_observations=self.next_observations[index],
            next_actions=self.next_actions[index],
            terminals=self.terminals[index],
            intervals=self.intervals[index],
            transitions=[],
        )

    def sample(self, batch_size: int, rng: np.random.Generator) -> TransitionMiniBatch:
        return self.batch(rng.integers(0, len(self), size=batch_size))


@dataclass(frozen=True)
class TrainResult:
    algo: TD3PlusBC
    total_steps: int
    resumed_from_step: int
    losses: dict[str, float]  # last committed epoch
    history: list[dict[str, float]]  # one entry per committed epoch, across resumes
    steps_per_s: float  # this session
    wall_s: float  # all sessions
    n_clipped_actions: int


StepHook = Callable[[int], None]


def train_policy(
    dataset: GoalDataset,
    cfg: TrainConfig,
    spec: RunSpec,
    workspace: Workspace,
    checkpoints: Path,
    after_step: StepHook | None = None,
) -> TrainResult:
    """Train (or resume) TD3+BC on ``dataset`` for ``cfg.td3plusbc.n_steps`` gradient steps in total.

    ``after_step`` is called after every step, after any checkpoint of that
    step (tests inject failures through it). d3rlpy's logger adapter is a
    no-op: the train stage logs the returned history to MLflow itself.
    """
    hp = cfg.td3plusbc
    if cfg.execution.torch_threads:
        torch.set_num_threads(cfg.execution.torch_threads)
    # The device changes the numerics: a checkpoint of another device's run is not resumed.
    fingerprint = json_digest(
        {"run": run_fingerprint(hp, spec, workspace, arrays_digest(dataset.rows)), "device": cfg.execution.device}
    )
    sampler = TransitionSampler(dataset, workspace)
    rng = np.random.default_rng(spec.seed)
    d3rlpy.seed(spec.seed)
    algo = make_algo(hp, spec, workspace, *observation_stats(sampler.observations), cfg.execution.device)
    ckpt = load_checkpoint(checkpoints, fingerprint, algo, cfg.execution.device)
    if ckpt is None:
        if any(Path(checkpoints).glob("step_*")):
            # A failed load may have filled some modules: rebuild, exactly as a fresh run does.
            d3rlpy.seed(spec.seed)
            algo = make_algo(hp, spec, workspace, *observation_stats(sampler.observations), cfg.execution.device)
        step, wall_before = 0, 0.0
    else:
        step, wall_before = ckpt.step, float(ckpt.state.get("wall_s", 0.0))
        restore_rng(ckpt.state, rng)
    start_step = step
    logger = D3RLPyLogger(
        algo=algo,
        adapter_factory=NoopAdapterFactory(),
        experiment_name=spec.run,
        n_steps_per_epoch=hp.n_steps_per_epoch,
        with_timestamp=False,
    )
    if ckpt is None:
        # What d3rlpy's fitter logs as params (its save_config), without
        # echoing the whole scaler statistics to the console.
        logger.adapter.write_params(
            LearnableConfigWithShape(observation_shape=(OBS_DIM,), action_size=ACTION_DIM, config=algo.config).serialize_to_dict()
        )
    meta = {"fingerprint": fingerprint}
    # Per-epoch losses survive a resume (kept in the checkpoint state).
    history: list[dict[str, float]] = [] if ckpt is None else list(ckpt.state.get("history", []))
    losses: dict[str, float] = {}
    t0 = time.perf_counter()
    epoch_t0, epoch_step0 = t0, step
    bar = progress_bar(hp.n_steps, f"train {spec.run}", "step", initial=step)
    while step < hp.n_steps:
        with logger.measure_time("step"):
            loss = algo.update(sampler.sample(hp.batch_size, rng))
        for name, value in loss.items():
            logger.add_metric(name, value)
        step += 1
        bar.update(1)
        if step % hp.n_steps_per_epoch == 0 or step == hp.n_steps:
            now = time.perf_counter()
            logger.add_metric("time_steps_per_s", (step - epoch_step0) / max(now - epoch_t0, 1e-9))
            losses = logger.commit(math.ceil(step / hp.n_steps_per_epoch), step)
            history.append({"step": step, **losses})
            epoch_t0, epoch_step0 = now, step
        if step % hp.checkpoint_every_steps == 0 and step < hp.n_steps:
            wall = wall_before + time.perf_counter() - t0
            save_checkpoint(checkpoints, algo, step, {**rng_state(rng, wall), "history": list(history)}, meta)
        if after_step is not None:
            after_step(step)
    elapsed = time.perf_counter() - t0
    bar.close()
    logger.close()
    return TrainResult(
        algo=algo,
        total_steps=step,
        resumed_from_step=start_step,
        losses={k: float(v) for k, v in losses.items()},
        history=history,
        steps_per_s=(step - start_step) / elapsed if elapsed > 0 and step > start_step else 0.0,
        wall_s=wall_before + elapsed,
        n_clipped_actions=sampler.n_clipped,
    )
