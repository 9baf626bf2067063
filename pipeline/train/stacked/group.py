"""Train (or resume) a group of K runs in one process, checkpointing the whole group.

Contract: :func:`train_group` takes one :class:`~pipeline.dataset.relabel.GoalDataset`
and one :class:`~pipeline.train.runs.RunSpec` per run, the shared
:class:`~pipeline.train.config.TD3PlusBCHyperparams` and the :class:`StackedConfig`, and
returns one :class:`pipeline.train.d3rlpy_backend.TrainResult` per run whose ``algo`` is a
d3rlpy ``TD3PlusBC`` (:func:`pipeline.train.stacked.bridge.export_run`), so
:func:`pipeline.train.export.export_model` writes each run's folder as today.

Each run is the run :func:`pipeline.train.d3rlpy_backend.train_policy` would train: the same
initial weights (``d3rlpy.seed(seed)`` then ``make_algo``), the same sampler
(:class:`~pipeline.train.d3rlpy_backend.TransitionSampler` with
``np.random.default_rng(seed)``), and, in fp32, the same random stream and
the same bits (tests/test_stacked.py). Losses are averaged per epoch and per
run as d3rlpy's logger does (the actor's over the steps it updated).

Resumability, with ``train_policy``'s own checkpoint functions
(:func:`pipeline.train.checkpoints.save_checkpoint` / :func:`~pipeline.train.checkpoints.load_checkpoint`,
so the same checks and warnings): every ``checkpoint_every_steps`` one
weights-only file holds every run's networks, targets, batch-norm
statistics, Adam states, torch generator and sampler RNG states and loss
history; then ``latest.json`` (naming a ``step_<n>.pt`` in its own folder
only) is replaced atomically. A group whose fingerprint (every run's
:func:`~pipeline.train.checkpoints.run_fingerprint` in order, the precision, device
kind and ``compile``) matches continues from there and ends bit-identical
to an uninterrupted one; anything unusable is reported with a warning and
the group starts over.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import torch
from d3rlpy.algos import TD3PlusBC

from pipeline.core.digests import arrays_digest, json_digest
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import Workspace
from pipeline.dataset.relabel import GoalDataset
from pipeline.train.checkpoints import load_checkpoint, read_latest, run_fingerprint, save_checkpoint
from pipeline.train.config import TD3PlusBCHyperparams
from pipeline.train.d3rlpy_backend import StepHook, TrainResult, TransitionSampler, observation_stats
from pipeline.train.runs import RunSpec
from pipeline.train.stacked.bridge import export_run, init_trainer
from pipeline.train.stacked.options import StackedConfig, resolve_threads
from pipeline.train.stacked.trainer import LOSS_NAMES, StackedTD3PlusBC


def group_fingerprint(
    cfg: TD3PlusBCHyperparams,
    specs: Sequence[RunSpec],
    workspace: Workspace,
    dataset_digests: Sequence[str],
    trainer: StackedTD3PlusBC,
) -> str:
    """What a group checkpoint must match: every run's fingerprint, in order, and the numerics."""
    what = {
        "runs": [run_fingerprint(cfg, s, workspace, d) for s, d in zip(specs, dataset_digests, strict=True)],
        "precision": trainer.precision,
        "device": trainer.device.type,
        "compile": trainer.options.compile,  # inductor may reorder float operations
    }
    return json_digest(what)  # every value is JSON: the same bytes as plain json.dumps


class _Checkpointable:
    """A group in the shape ``pipeline.train.d3rlpy_backend``'s checkpoint functions read and write of a d3rlpy algo.

    :func:`pipeline.train.checkpoints.save_checkpoint` stores
    ``{k: m.state_dict() for k, m in algo.impl._checkpointer.modules.items()}``
    and :func:`pipeline.train.checkpoints.load_checkpoint` loads them back and calls
    ``algo.set_grad_step``; here the one module is the whole group. So a
    group checkpoint is written, checked (fingerprint, file name, weights-only
    unpickling, step) and reported exactly as a single run's.
    """

    def __init__(self, trainer: StackedTD3PlusBC):
        self.trainer = trainer
        self.impl = SimpleNamespace(_checkpointer=SimpleNamespace(modules={"group": self}))

    def state_dict(self) -> dict[str, Any]:
        return self.trainer.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.trainer.load_state_dict(state)

    def set_grad_step(self, step: int) -> None:
        self.trainer.grad_step = step


def save_group_checkpoint(folder: Path, trainer: StackedTD3PlusBC, state: Mapping[str, Any], meta: Mapping[str, Any]) -> None:
    """One weights-only file for the whole group (:func:`pipeline.train.checkpoints.save_checkpoint`), then ``latest.json``."""
    save_checkpoint(folder, cast(TD3PlusBC, _Checkpointable(trainer)), trainer.grad_step, state, meta)


def load_group_checkpoint(folder: Path, fingerprint: str, trainer: StackedTD3PlusBC) -> dict[str, Any] | None:
    """Load the latest group checkpoint into ``trainer`` if it matches ``fingerprint``; its ``state``
    (sampler RNGs, history, wall time), or ``None`` with a warning saying why it was not used."""
    ckpt = load_checkpoint(folder, fingerprint, cast(TD3PlusBC, _Checkpointable(trainer)), str(trainer.device))
    if ckpt is None:
        return None
    if len(ckpt.state.get("samplers", ())) != trainer.n_runs:
        warnings.warn(f"{folder}: unusable checkpoint (it holds another number of runs); starting over", stacklevel=2)
        return None
    return ckpt.state


def _epoch_means(losses: list[torch.Tensor]) -> list[dict[str, float]]:
    """Per run: the mean of each loss over the epoch's steps that have it (NaN marks no actor update)."""
    steps = torch.stack(losses)  # (steps, K, 3)
    # One reduction per run over its own contiguous (steps, 3) block: a reduction over the whole stack sums in
    # an order that depends on K on some CPUs, and a run's numbers must not depend on its group.
    means = [torch.nanmean(steps[:, k].contiguous(), dim=0).tolist() for k in range(steps.shape[1])]
    return [{n: float(v) for n, v in zip(LOSS_NAMES, row, strict=True) if not math.isnan(v)} for row in means]


@dataclass
class _Session:
    """A group trained up to some step in this process: what :func:`train_group` exports and
    :func:`split_group` hands on."""

    trainer: StackedTD3PlusBC
    samplers: list[TransitionSampler]
    rngs: list[np.random.Generator]
    stats: list[tuple[np.ndarray, np.ndarray]]
    digests: list[str]
    history: list[list[dict[str, float]]]
    last: list[dict[str, float]]
    start_step: int
    wall_before: float
    elapsed: float
    meta: dict[str, Any]  # the group checkpoint's latest.json fields, its fingerprint included

    def checkpoint_state(self, runs: Sequence[int]) -> dict[str, Any]:
        """The checkpoint ``state`` of runs ``runs`` (all of them: a group checkpoint's)."""
        return _checkpoint_state(self.rngs, self.history, runs, self.wall_before + self.elapsed)


def _checkpoint_state(
    rngs: Sequence[np.random.Generator], history: Sequence[list[dict[str, float]]], runs: Sequence[int], wall_s: float
) -> dict[str, Any]:
    """A group checkpoint's ``state`` for runs ``runs``: sampler RNG states, loss histories, wall time."""
    return {"samplers": [rngs[k].bit_generator.state for k in runs], "history": [history[k] for k in runs], "wall_s": wall_s}


def _train(
    datasets: Sequence[GoalDataset],
    specs: Sequence[RunSpec],
    cfg: TD3PlusBCHyperparams,
    workspace: Workspace,
    checkpoints: Path,
    options: StackedConfig | None,
    after_step: StepHook | None,
    until: int,
) -> _Session:
    """Train (or resume) every run up to step ``until`` (``cfg.n_steps`` or an epoch boundary before it)."""
    options = options or StackedConfig()
    options.validate()
    if len(datasets) != len(specs) or not specs:
        raise ValueError(f"need one dataset per run, got {len(datasets)} datasets for {len(specs)} runs")
    if options.device == "cpu":
        torch.set_num_threads(resolve_threads(options))
    samplers = [TransitionSampler(ds, workspace) for ds in datasets]
    stats = [observation_stats(s.observations) for s in samplers]
    obs_mean, obs_std = np.stack([m for m, _ in stats]), np.stack([s for _, s in stats])

    def fresh() -> StackedTD3PlusBC:
        return init_trainer(cfg, specs, workspace, obs_mean, obs_std, options)

    trainer = fresh()
    digests = [arrays_digest(ds.rows) for ds in datasets]
    fingerprint = group_fingerprint(cfg, specs, workspace, digests, trainer)
    rngs = [np.random.default_rng(spec.seed) for spec in specs]
    state = load_group_checkpoint(checkpoints, fingerprint, trainer)
    if state is None:
        if any(Path(checkpoints).glob("step_*")):
            trainer = fresh()  # a failed load may have filled part of it
        history: list[list[dict[str, float]]] = [[] for _ in specs]
        wall_before = 0.0
    else:
        for rng, s in zip(rngs, state["samplers"], strict=True):
            rng.bit_generator.state = s
        history = [list(h) for h in state["history"]]
        wall_before = float(state.get("wall_s", 0.0))
    meta = {"fingerprint": fingerprint}
    step = start_step = trainer.grad_step
    epoch: list[torch.Tensor] = []
    last: list[dict[str, float]] = [{} for _ in specs]
    t0 = time.perf_counter()
    epoch_t0, epoch_step0 = t0, step
    bar = progress_bar(
        until, f"train {len(specs)} run(s): {specs[0].run}{', ...' if len(specs) > 1 else ''}", "step", initial=step
    )
    while step < until:
        epoch.append(trainer.update([s.sample(cfg.batch_size, r) for s, r in zip(samplers, rngs, strict=True)]))
        step = trainer.grad_step
        bar.update(1)
        if step % cfg.n_steps_per_epoch == 0 or step == cfg.n_steps:
            now = time.perf_counter()
            rate = (step - epoch_step0) / max(now - epoch_t0, 1e-9)
            last = _epoch_means(epoch)
            for k, means in enumerate(last):
                history[k].append({"step": step, **means, "time_steps_per_s": rate})
            epoch, epoch_t0, epoch_step0 = [], now, step
        if step % cfg.checkpoint_every_steps == 0 and step < cfg.n_steps:
            state = _checkpoint_state(rngs, history, range(len(specs)), wall_before + time.perf_counter() - t0)
            save_group_checkpoint(checkpoints, trainer, state, meta)
        if after_step is not None:
            after_step(step)
    bar.close()
    elapsed = time.perf_counter() - t0
    return _Session(trainer, samplers, rngs, stats, digests, history, last, start_step, wall_before, elapsed, meta)


def train_group(
    datasets: Sequence[GoalDataset],
    specs: Sequence[RunSpec],
    cfg: TD3PlusBCHyperparams,
    workspace: Workspace,
    checkpoints: Path,
    options: StackedConfig | None = None,
    after_step: StepHook | None = None,
) -> list[TrainResult]:
    """Train (or resume) every run for ``cfg.n_steps`` gradient steps in total; one result per run, in order.

    ``after_step(step)`` runs after every step and any checkpoint of it (tests inject failures through it).
    """
    run = _train(datasets, specs, cfg, workspace, checkpoints, options, after_step, cfg.n_steps)
    step, trainer = run.trainer.grad_step, run.trainer
    rate = (step - run.start_step) / run.elapsed if run.elapsed > 0 and step > run.start_step else 0.0
    return [
        TrainResult(
            algo=export_run(trainer, k, spec, workspace),
            total_steps=step,
            resumed_from_step=run.start_step,
            losses=dict(run.last[k]),
            history=run.history[k],
            steps_per_s=rate,  # gradient steps of each run per second (all K advance together)
            wall_s=run.wall_before + run.elapsed,
            n_clipped_actions=run.samplers[k].n_clipped,
        )
        for k, spec in enumerate(specs)
    ]


def split_group(
    datasets: Sequence[GoalDataset],
    specs: Sequence[RunSpec],
    cfg: TD3PlusBCHyperparams,
    workspace: Workspace,
    checkpoints: Path,
    at_step: int,
    parts: Sequence[tuple[Sequence[int], Path]],
    options: StackedConfig | None = None,
    after_step: StepHook | None = None,
) -> int:
    """Train (or resume) the group up to ``at_step``, then hand it on in ``parts``: (run indices, folder).

    Each folder gets the checkpoint a group of just those runs would have written at ``at_step``
    (their specs, in that order), so :func:`train_group` on that folder goes on from there and ends
    bit-identical to the whole group trained in one go (each run's numbers never depend on the others).
    A folder whose checkpoint of the same group is already at ``at_step`` or later is left alone (a
    resumed stage keeps the progress made after the split). ``at_step`` must be an epoch boundary
    before ``cfg.n_steps`` (a checkpoint keeps no partial epoch). Returns the step the group resumed
    from (0 when it started fresh).
    """
    if not 0 < at_step < cfg.n_steps or at_step % cfg.n_steps_per_epoch:
        raise ValueError(f"at_step={at_step} must be a multiple of n_steps_per_epoch={cfg.n_steps_per_epoch} below n_steps")
    run = _train(datasets, specs, cfg, workspace, checkpoints, options, after_step, at_step)
    options = options or StackedConfig()
    head = read_latest(Path(checkpoints))
    if head is None or head.get("step") != at_step:  # at_step off the checkpoint interval: a rerun starts here
        save_group_checkpoint(checkpoints, run.trainer, run.checkpoint_state(range(len(specs))), run.meta)
    for runs, folder in parts:
        sub_specs = [specs[k] for k in runs]
        sub = init_trainer(
            cfg,
            sub_specs,
            workspace,
            np.stack([run.stats[k][0] for k in runs]),
            np.stack([run.stats[k][1] for k in runs]),
            options,
        )
        sub.load_state_dict(run.trainer.run_state(runs))
        fingerprint = group_fingerprint(cfg, sub_specs, workspace, [run.digests[k] for k in runs], sub)
        done = read_latest(Path(folder))
        if done is not None and done.get("fingerprint") == fingerprint and int(done.get("step", -1)) >= at_step:
            continue
        save_group_checkpoint(Path(folder), sub, run.checkpoint_state(runs), {"fingerprint": fingerprint})
    return run.start_step
