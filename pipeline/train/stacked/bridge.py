"""d3rlpy <-> stacked run k: weights, target networks, batch-norm statistics and Adam states.

d3rlpy stays the reference and the format (issue 11): every run of a group
starts from the networks :func:`pipeline.train.d3rlpy_backend.make_algo` builds for its
seed (:func:`init_trainer`), and leaves as a d3rlpy ``TD3PlusBC`` again
(:func:`export_run`), which :func:`pipeline.train.export.export_model` writes as
today (``model.d3``, the actor's ``policy_weights.npz``, TorchScript ``policy.pt``).

Module correspondence (d3rlpy 2.8, :mod:`pipeline.train.networks`): ``policy`` /
``targ_policy`` are member 0 of run k of the stacked actor; ``q_funcs[j]`` /
``targ_q_funcs[j]`` are member j of run k of the stacked critics; block i's
``Linear`` / ``BatchNorm1d`` are layer i's weight, bias, batch-norm affine
parameters and running statistics; ``_fc`` is the head. Adam keeps per-tensor
``step``, ``exp_avg`` and ``exp_avg_sq``; the stacked optimiser holds them
over all runs, with one step count for the group.
"""

from __future__ import annotations

import random
from collections.abc import Iterator, Sequence
from typing import Any

import d3rlpy
import numpy as np
import torch
from d3rlpy.algos import TD3PlusBC
from torch import nn

from pipeline.core.workspace import Workspace
from pipeline.train.config import TD3PlusBCHyperparams
from pipeline.train.d3rlpy_backend import make_algo
from pipeline.train.runs import RunSpec
from pipeline.train.stacked.nets import StackedD2RL
from pipeline.train.stacked.options import StackedConfig
from pipeline.train.stacked.trainer import StackedTD3PlusBC

# (stacked tensor, d3rlpy tensor, is a parameter, is a linear weight: stacked (N, in, out), nn.Linear's (out, in))
Pair = tuple[torch.Tensor, torch.Tensor, bool, bool]


def _as_d3rlpy(stacked: torch.Tensor, index: int, linear: bool) -> torch.Tensor:
    """Member ``index`` of a stacked tensor (or of its Adam moments), in the d3rlpy tensor's layout (a view)."""
    return stacked[index].mT if linear else stacked[index]


def _pairs(net: StackedD2RL, model: Any) -> Iterator[Pair]:
    """(stacked, d3rlpy) tensor pairs of one DeterministicPolicy / ContinuousMeanQFunction."""
    for i, block in enumerate(model._encoder.trunk.blocks):
        linear = next(m for m in block if isinstance(m, nn.Linear))
        yield net.weights[i], linear.weight, True, True
        yield net.biases[i], linear.bias, True, False
        if net.batch_norm:
            bn: Any = next(m for m in block if isinstance(m, nn.BatchNorm1d))  # running stats are tensors here
            mean, var = net.bn_stats(i)
            yield net.bn_weights[i], bn.weight, True, False
            yield net.bn_biases[i], bn.bias, True, False
            yield mean, bn.running_mean, False, False
            yield var, bn.running_var, False, False
    yield net.head_weight, model._fc.weight, True, True
    yield net.head_bias, model._fc.bias, True, False


def _members(trainer: StackedTD3PlusBC, algo: TD3PlusBC, k: int) -> Iterator[tuple[StackedD2RL, Any, int, bool]]:
    """(stacked net, d3rlpy module, stack index, is online) for every network of run k."""
    m = algo.impl.modules
    c = trainer.cfg.n_critics
    if len(m.q_funcs) != c:
        raise ValueError(f"d3rlpy algo has {len(m.q_funcs)} critics, the group {c}")
    yield trainer.policy, m.policy, k, True
    yield trainer.targ_policy, m.targ_policy, k, False
    for j in range(c):
        yield trainer.critics, m.q_funcs[j], k * c + j, True
        yield trainer.targ_critics, m.targ_q_funcs[j], k * c + j, False


def _bn_modules(model: nn.Module) -> list[nn.BatchNorm1d]:
    return [m for m in model.modules() if isinstance(m, nn.BatchNorm1d)]


def _check_run(trainer: StackedTD3PlusBC, algo: TD3PlusBC, k: int) -> None:
    if not 0 <= k < trainer.n_runs:
        raise IndexError(f"run {k} not in a group of {trainer.n_runs}")
    if float(algo.config.alpha) != trainer.alphas[k]:
        raise ValueError(f"d3rlpy algo has alpha {algo.config.alpha}, run {k} of the group {trainer.alphas[k]}")


@torch.no_grad()
def import_run(trainer: StackedTD3PlusBC, k: int, algo: TD3PlusBC) -> None:
    """Overwrite run k of ``trainer`` with ``algo``'s networks, targets, BN statistics and Adam states."""
    _check_run(trainer, algo, k)
    m = algo.impl.modules
    for net, model, index, online in _members(trainer, algo, k):
        for stacked, tensor, is_param, linear in _pairs(net, model):
            _as_d3rlpy(stacked, index, linear).copy_(tensor)
            if online and is_param:
                optim = trainer.actor_optim if net is trainer.policy else trainer.critic_optim
                source = (m.actor_optim if net is trainer.policy else m.critic_optim).optim
                _import_adam(optim, stacked, index, linear, source.state.get(tensor, {}))
        bns = _bn_modules(model)
        if bns and bns[0].num_batches_tracked is not None:
            net.get_buffer("bn_batches").copy_(bns[0].num_batches_tracked)


def _import_adam(optim: torch.optim.Optimizer, stacked: torch.Tensor, index: int, linear: bool, source: dict) -> None:
    mine = optim.state.get(stacked, {})
    if not source:
        if mine and float(mine["step"]) != 0.0:
            raise ValueError("an Adam state without steps cannot join a group that has taken steps")
        return
    if not mine:
        mine = {
            "step": source["step"].clone(),
            "exp_avg": torch.zeros_like(stacked, memory_format=torch.preserve_format),
            "exp_avg_sq": torch.zeros_like(stacked, memory_format=torch.preserve_format),
        }
        optim.state[stacked] = mine
    elif float(mine["step"]) != float(source["step"]):
        raise ValueError(f"Adam step {float(source['step'])} differs from the group's {float(mine['step'])}")
    for name in ("exp_avg", "exp_avg_sq"):
        _as_d3rlpy(mine[name], index, linear).copy_(source[name])


@torch.no_grad()
def export_run(trainer: StackedTD3PlusBC, k: int, spec: RunSpec, workspace: Workspace) -> TD3PlusBC:
    """Run k as a d3rlpy TD3PlusBC built by ``make_algo`` (its scalers from the run's statistics), weights and
    Adam states copied in and ``grad_step`` set: ready for :func:`pipeline.train.export.export_model`."""
    with torch.random.fork_rng():  # make_algo initialises weights that are overwritten: leave the global RNG alone
        algo = make_algo(trainer.cfg, spec, workspace, trainer.obs_mean[k], trainer.obs_std[k], trainer.options.device)
    _check_run(trainer, algo, k)
    m = algo.impl.modules
    for net, model, index, online in _members(trainer, algo, k):
        for stacked, tensor, is_param, linear in _pairs(net, model):
            tensor.copy_(_as_d3rlpy(stacked, index, linear))
            mine = trainer.actor_optim.state if net is trainer.policy else trainer.critic_optim.state
            state = mine.get(stacked) if online and is_param else None
            if state:
                target = (m.actor_optim if net is trainer.policy else m.critic_optim).optim
                target.state[tensor] = {
                    "step": state["step"].detach().clone().cpu(),
                    "exp_avg": _as_d3rlpy(state["exp_avg"], index, linear)
                    .to(tensor.device)
                    .clone(memory_format=torch.contiguous_format),
                    "exp_avg_sq": _as_d3rlpy(state["exp_avg_sq"], index, linear)
                    .to(tensor.device)
                    .clone(memory_format=torch.contiguous_format),
                }
        for bn in _bn_modules(model):
            if bn.num_batches_tracked is not None:
                bn.num_batches_tracked.copy_(net.get_buffer("bn_batches"))
    algo.set_grad_step(trainer.grad_step)
    return algo


def init_trainer(
    cfg: TD3PlusBCHyperparams,
    specs: Sequence[RunSpec],
    workspace: Workspace,
    obs_mean: np.ndarray,
    obs_std: np.ndarray,
    options: StackedConfig | None = None,
) -> StackedTD3PlusBC:
    """A fresh group whose run k is, weights and random stream, the run ``pipeline.train.d3rlpy_backend.train_policy`` starts.

    As ``train_policy`` does: ``d3rlpy.seed(seed)``, then ``make_algo``; the
    weights are copied in, and run k's generator continues from the global
    torch state the build left (on CUDA: seeded with the run's seed, as
    d3rlpy's CUDA draws are). The global RNGs are restored afterwards.
    """
    alphas = [s.fixed_alpha for s in specs]  # a select run must be resolved (pipeline.train.groups.resolve) first
    trainer = StackedTD3PlusBC(cfg, alphas, obs_mean, obs_std, workspace, options)
    np_state, py_state = np.random.get_state(), random.getstate()
    try:
        with torch.random.fork_rng():
            for k, spec in enumerate(specs):
                d3rlpy.seed(spec.seed)
                import_run(trainer, k, make_algo(cfg, spec, workspace, obs_mean[k], obs_std[k], trainer.options.device))
                if trainer.device.type == "cpu":
                    trainer.generators[k].set_state(torch.get_rng_state())
                else:
                    trainer.generators[k].manual_seed(spec.seed)
    finally:
        np.random.set_state(np_state)
        random.setstate(py_state)
    return trainer
