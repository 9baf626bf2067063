"""TD3+BC training of the goal-conditioned shape-control policy (paper §IV-A, "Training Procedure").

Contract
--------
Input: a :class:`~pipeline.augment.GoalDataset` (``dataset.npz`` written by
the augment stage: 78-D ``g || s`` observations, 6-D desired-pose actions,
``-RMSE`` rewards, terminals). Output (:func:`export_model`) in
``processed/models/<group>/<run>/``:

* ``policy.pt``: TorchScript greedy policy (d3rlpy ``save_policy``,
  :func:`policy_bytes`: the same bytes for the same policy); loads
  with ``torch.jit.load`` alone and maps a batch of raw (N, 78) observations
  to (N, 6) desired poses ``[xl, yl, xr, yr, yaw_l, yaw_r]`` inside the
  workspace. Both scalers are inside the graph.
* ``model.d3``: the full d3rlpy model (``d3rlpy.load_learnable``; import
  :mod:`pipeline.networks` first so the D2RL encoder type is registered);
* ``config.json``: resolved config, run spec, dataset digest, versions;
* ``metrics.json``: final losses, steps/s, wall time, steps.

Method (paper): TD3+BC (Fujimoto & Gu 2021) in d3rlpy,
``pi = argmax E[lambda Q(s, pi(s, g), g) - (pi(s, g) - a)^2]`` with
``lambda = alpha / mean|Q|``. Actor and critic are D2RL networks (Sinha et
al. 2020, :mod:`pipeline.networks`): the input (the state, or state-action for the critic) is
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
replaced atomically. A later call with the same fingerprint (config, run
spec, dataset digest) continues from there, so a killed run ends with the
same step count, and the same weights, as an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import pickle
import platform
import random
import re
import shutil
import tempfile
import time
import warnings
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import d3rlpy
import numpy as np
import torch
from d3rlpy.algos import TD3PlusBC, TD3PlusBCConfig
from d3rlpy.base import LearnableConfigWithShape
from d3rlpy.dataset import TransitionMiniBatch
from d3rlpy.logging import D3RLPyLogger, LoggerAdapter, LoggerAdapterFactory, NoopAdapterFactory
from d3rlpy.optimizers import AdamFactory
from d3rlpy.preprocessing import MinMaxActionScaler, StandardObservationScaler

from pipeline.augment import GoalDataset
from pipeline.config import check, check_range, to_dict
from pipeline.experiment import StageRun
from pipeline.files import atomic_write, atomic_write_bytes, atomic_write_json, staged_dir
from pipeline.layout import ACTION_DIM, OBS_DIM
from pipeline.networks import D2RLEncoderFactory
from pipeline.progress import progress_bar
from pipeline.runs import CONFIG_FILE, LOSSES_FILE, METRICS_FILE, MODEL_FILE, POLICY_FILE, RunSpec
from pipeline.workspace import Workspace

LATEST = "latest.json"
BACKENDS = ("d3rlpy", "stacked")
PRECISIONS = ("fp32", "bf16", "auto")  # pipeline.stacked.options.PRECISIONS


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class TrainConfig:
    """The ``train`` section of params.yaml (hyperparameters shared by all runs)."""

    n_steps: int = 3000  # gradient steps (paper: 1e6)
    n_steps_per_epoch: int = 500  # losses are averaged and logged once per epoch
    checkpoint_every_steps: int = 1000  # full-model checkpoint interval: a multiple of n_steps_per_epoch
    batch_size: int = 256
    gamma: float = 0.95  # paper's hyperparameter search
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    hidden_units: int = 256  # D2RL width
    n_layers: int = 4  # D2RL depth
    batch_norm: bool = True
    dropout: float = 0.5  # 0 disables dropout
    tau: float = 0.005  # TD3 target update rate (d3rlpy default)
    n_critics: int = 2
    target_smoothing_sigma: float = 0.2
    target_smoothing_clip: float = 0.5
    update_actor_interval: int = 2  # TD3 delayed policy update
    device: str = "cpu"  # cpu | cuda | cuda:N
    torch_threads: int = 1  # 0: every core this process may use (stacked); d3rlpy: torch's default
    workers: int = 1  # stacked on CPU: processes a group's runs are split over (pipeline.stacked.parallel)
    keep_checkpoints: bool = False  # keep checkpoints/ after a finished run
    backend: str = "d3rlpy"  # d3rlpy: one run at a time; stacked: a group's runs in one process (pipeline.stacked)
    precision: str = "fp32"  # stacked only: fp32 (bit-identical to d3rlpy) | bf16 | auto (bf16 where native)

    def validate(self, prefix: str = "train") -> None:
        for name in ("n_steps", "n_steps_per_epoch", "checkpoint_every_steps", "batch_size", "hidden_units"):
            check(getattr(self, name) >= 1, f"{prefix}.{name}", f"must be >= 1, got {getattr(self, name)}")
        for name in ("n_layers", "n_critics", "update_actor_interval"):
            check(getattr(self, name) >= 1, f"{prefix}.{name}", f"must be >= 1, got {getattr(self, name)}")
        check_range(self.gamma, f"{prefix}.gamma", 0.0, 1.0)
        check(self.gamma < 1.0, f"{prefix}.gamma", "must be < 1")
        for name in ("actor_lr", "critic_lr", "adam_eps", "tau"):
            check_range(getattr(self, name), f"{prefix}.{name}", 0.0)
            check(getattr(self, name) > 0, f"{prefix}.{name}", "must be > 0")
        check_range(self.tau, f"{prefix}.tau", hi=1.0)
        for i, beta in enumerate(self.adam_betas):
            check_range(beta, f"{prefix}.adam_betas[{i}]", 0.0)
            check(beta < 1.0, f"{prefix}.adam_betas[{i}]", f"must be < 1, got {beta}")
        check_range(self.dropout, f"{prefix}.dropout", 0.0)
        check(self.dropout < 1.0, f"{prefix}.dropout", f"must be < 1, got {self.dropout}")
        check_range(self.target_smoothing_sigma, f"{prefix}.target_smoothing_sigma", 0.0)
        check_range(self.target_smoothing_clip, f"{prefix}.target_smoothing_clip", 0.0)
        check(
            re.fullmatch(r"cpu|cuda(:\d+)?", self.device) is not None,
            f"{prefix}.device",
            f"must be cpu, cuda or cuda:N, got {self.device!r}",
        )
        check(self.torch_threads >= 0, f"{prefix}.torch_threads", f"must be >= 0, got {self.torch_threads}")
        check(self.workers >= 1, f"{prefix}.workers", f"must be >= 1, got {self.workers}")
        check(self.backend in BACKENDS, f"{prefix}.backend", f"must be one of {list(BACKENDS)}, got {self.backend!r}")
        check(self.precision in PRECISIONS, f"{prefix}.precision", f"must be one of {list(PRECISIONS)}, got {self.precision!r}")
        check(
            self.backend == "stacked" or self.precision == "fp32",
            f"{prefix}.precision",
            f"{self.precision!r} needs backend 'stacked' (d3rlpy trains in fp32)",
        )
        # A checkpoint keeps the committed epochs' loss means, not a half epoch's losses: resumed from
        # inside an epoch, that epoch's logged mean would cover only its second part (losses.csv, MLflow).
        check(
            self.checkpoint_every_steps % self.n_steps_per_epoch == 0,
            f"{prefix}.checkpoint_every_steps",
            f"must be a multiple of {prefix}.n_steps_per_epoch={self.n_steps_per_epoch}, got {self.checkpoint_every_steps}"
            " (a run resumed inside an epoch would log a different mean loss for that epoch)",
        )


# --------------------------------------------------------------------------- algorithm


def observation_stats(observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean/std for d3rlpy's StandardObservationScaler (it adds eps 1e-3)."""
    obs = np.asarray(observations, dtype=np.float64)
    return obs.mean(axis=0), obs.std(axis=0)


def make_algo(cfg: TrainConfig, spec: RunSpec, workspace: Workspace, obs_mean: np.ndarray, obs_std: np.ndarray) -> TD3PlusBC:
    if spec.alpha is None:
        raise ValueError(f"{spec.run}: alpha 'select' must be resolved (pipeline.train_group.resolve) before training")
    """A built (not yet trained) d3rlpy TD3+BC with D2RL networks and both scalers."""
    encoder = D2RLEncoderFactory(
        hidden_units=cfg.hidden_units,
        n_layers=cfg.n_layers,
        use_batch_norm=cfg.batch_norm,
        dropout_rate=cfg.dropout,
    )
    optim = AdamFactory(betas=tuple(cfg.adam_betas), eps=cfg.adam_eps)
    lo, hi = workspace.action_bounds()
    algo = TD3PlusBCConfig(
        actor_learning_rate=cfg.actor_lr,
        critic_learning_rate=cfg.critic_lr,
        actor_optim_factory=optim,
        critic_optim_factory=optim,
        actor_encoder_factory=encoder,
        critic_encoder_factory=encoder,
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        tau=cfg.tau,
        n_critics=cfg.n_critics,
        target_smoothing_sigma=cfg.target_smoothing_sigma,
        target_smoothing_clip=cfg.target_smoothing_clip,
        alpha=spec.alpha,
        update_actor_interval=cfg.update_actor_interval,
        observation_scaler=StandardObservationScaler(mean=np.asarray(obs_mean), std=np.asarray(obs_std)),
        action_scaler=MinMaxActionScaler(minimum=lo, maximum=hi),
    ).create(device=cfg.device)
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


# --------------------------------------------------------------------------- MLflow logging


class MLflowAdapter(LoggerAdapter):  # type: ignore[misc]
    """d3rlpy LoggerAdapter: one MLflow metrics batch per committed epoch.

    Loss names get a ``losses/`` prefix and d3rlpy's ``time_*`` timings a
    ``perf/`` one (CleanRL-style grouping); the step is the global gradient step.
    """

    def __init__(self, run: StageRun):
        self._run = run
        self._pending: dict[str, float] = {}

    def write_params(self, params: dict[str, Any]) -> None:
        # d3rlpy's serialised config: an artifact, not params (they would
        # clash with the flattened stage params on a resumed run).
        self._run.log_dict(params, "d3rlpy_config.json")

    def before_write_metric(self, epoch: int, step: int) -> None:
        self._pending = {}

    def write_metric(self, epoch: int, step: int, name: str, value: float) -> None:
        group = "perf" if name.startswith("time_") else "losses"
        self._pending[f"{group}/{name}"] = value

    def after_write_metric(self, epoch: int, step: int) -> None:
        self._run.log_metrics({**self._pending, "charts/epoch": epoch}, step=step)
        self._pending = {}

    def save_model(self, epoch: int, algo: Any) -> None:
        pass  # checkpoints are written by train_policy, on their own interval

    def close(self) -> None:
        pass

    def watch_model(self, epoch: int, step: int) -> None:
        pass


class MLflowAdapterFactory(LoggerAdapterFactory):  # type: ignore[misc]
    def __init__(self, run: StageRun):
        self._run = run

    def create(self, algo: Any, experiment_name: str, n_steps_per_epoch: int) -> MLflowAdapter:
        return MLflowAdapter(self._run)


# --------------------------------------------------------------------------- checkpoints


def dataset_fingerprint(dataset: GoalDataset) -> str:
    h = hashlib.md5()
    for name in sorted(dataset.rows):
        arr = np.ascontiguousarray(dataset.rows[name])
        h.update(f"{name}{arr.dtype}{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


# How a run is computed, not what it learns: kept out of fingerprints and of the model's config.json.
EXECUTION_KEYS = ("keep_checkpoints", "torch_threads", "workers")


def learning_config(cfg: TrainConfig) -> dict[str, Any]:
    """The ``train`` section without its execution keys: what a trained run is a function of."""
    return {k: v for k, v in to_dict(cfg).items() if k not in EXECUTION_KEYS}


def run_fingerprint(cfg: TrainConfig, spec: RunSpec, workspace: Workspace, dataset_digest: str) -> str:
    """What a checkpoint must match to be resumed (names/study and bookkeeping excluded)."""
    what = {
        "train": learning_config(cfg),
        "run": spec.params(),
        "workspace": to_dict(workspace),
        "dataset": dataset_digest,
    }
    return hashlib.md5(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()


@dataclass(frozen=True)
class Checkpoint:
    step: int
    state: dict[str, Any]
    meta: dict[str, Any]


# ``latest.json`` may only name a checkpoint file of this shape, inside its own folder.
_CHECKPOINT_NAME = re.compile(r"step_\d{9}\.pt")


def read_latest(folder: Path) -> dict[str, Any] | None:
    """``latest.json`` of a checkpoint folder, or ``None``."""
    path = Path(folder) / LATEST
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return dict(data) if isinstance(data, dict) else None


def save_checkpoint(folder: Path, algo: TD3PlusBC, step: int, state: Mapping[str, Any], meta: Mapping[str, Any]) -> None:
    """Write weights + optimiser states + training state as one weights-only file, then
    point ``latest.json`` at it; drop older ones.

    Only tensors and plain values go in (``torch.load(weights_only=True)``
    reads it back): the algorithm itself is rebuilt from the project's config
    on resume, so a checkpoint folder can never make the pipeline run code.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    name = f"step_{step:09d}.pt"
    payload = {
        "step": step,
        "modules": {k: m.state_dict() for k, m in algo.impl._checkpointer.modules.items()},
        "state": dict(state),
    }
    atomic_write(folder / name, lambda p: torch.save(payload, p))
    atomic_write_json(folder / LATEST, {**meta, "step": step, "checkpoint": name})
    for old in folder.glob("step_*"):
        if old.name != name:
            old.unlink(missing_ok=True)


def _unusable(folder: Path, why: str) -> None:
    warnings.warn(f"{folder}: unusable checkpoint ({why}); starting over", stacklevel=3)


def load_checkpoint(folder: Path, fingerprint: str, algo: TD3PlusBC, device: str) -> Checkpoint | None:
    """Load the latest checkpoint into ``algo`` (freshly built from the config) if it matches
    ``fingerprint``; ``None``, with a warning saying why, when there is none or it is unusable."""
    folder = Path(folder)
    meta = read_latest(folder)
    if meta is None:
        if (folder / LATEST).exists():
            _unusable(folder, f"{LATEST} is not a JSON object")
        return None
    if meta.get("fingerprint") != fingerprint:
        warnings.warn(f"{folder}: checkpoint is from another config/dataset; starting over", stacklevel=2)
        return None
    name = meta.get("checkpoint")
    if not isinstance(name, str) or not _CHECKPOINT_NAME.fullmatch(name):
        _unusable(folder, f"{LATEST} names {name!r}, not a step_<n>.pt file in this folder")
        return None
    try:
        payload = torch.load(folder / name, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        _unusable(folder, f"{name} is not a weights-only file; refusing to unpickle it: {str(exc).splitlines()[0]}")
        return None
    except Exception as exc:  # noqa: BLE001 (truncated zip, random bytes, missing file: all mean "start over")
        _unusable(folder, f"{name}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        return None
    try:
        modules = algo.impl._checkpointer.modules
        for key, module in modules.items():
            module.load_state_dict(payload["modules"][key])
        step = int(payload["step"])
        state = dict(payload["state"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        _unusable(folder, f"{name} does not fit this network: {type(exc).__name__}: {exc}")
        return None
    if step != meta.get("step"):
        _unusable(folder, f"{name} holds step {step}, {LATEST} says {meta.get('step')}")
        return None
    algo.set_grad_step(step)
    return Checkpoint(step=step, state=state, meta=meta)


def _rng_state(rng: np.random.Generator, wall_s: float) -> dict[str, Any]:
    """All RNG states as tensors and plain values (weights-only loadable)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy_sampler": rng.bit_generator.state,
        "numpy_global": [kind, torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss), float(cached)],
        "python": random.getstate(),
        "wall_s": wall_s,
    }


def _restore_rng(state: Mapping[str, Any], rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    rng.bit_generator.state = state["numpy_sampler"]
    kind, keys, pos, has_gauss, cached = state["numpy_global"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


# --------------------------------------------------------------------------- training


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
    logger_adapter: LoggerAdapterFactory | None = None,
    checkpoint_meta: Mapping[str, Any] | None = None,
    after_step: StepHook | None = None,
) -> TrainResult:
    """Train (or resume) TD3+BC on ``dataset`` for ``cfg.n_steps`` gradient steps in total.

    ``checkpoint_meta`` is stored in ``latest.json`` (the stage keeps the
    MLflow run id there); ``after_step`` is called after every step, after
    any checkpoint of that step (tests inject failures through it).
    """
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    fingerprint = run_fingerprint(cfg, spec, workspace, dataset_fingerprint(dataset))
    sampler = TransitionSampler(dataset, workspace)
    rng = np.random.default_rng(spec.seed)
    d3rlpy.seed(spec.seed)
    algo = make_algo(cfg, spec, workspace, *observation_stats(sampler.observations))
    ckpt = load_checkpoint(checkpoints, fingerprint, algo, cfg.device)
    if ckpt is None:
        if any(Path(checkpoints).glob("step_*")):
            # A failed load may have filled some modules: rebuild, exactly as a fresh run does.
            d3rlpy.seed(spec.seed)
            algo = make_algo(cfg, spec, workspace, *observation_stats(sampler.observations))
        step, wall_before = 0, 0.0
    else:
        step, wall_before = ckpt.step, float(ckpt.state.get("wall_s", 0.0))
        _restore_rng(ckpt.state, rng)
    start_step = step
    logger = D3RLPyLogger(
        algo=algo,
        adapter_factory=logger_adapter or NoopAdapterFactory(),
        experiment_name=spec.run,
        n_steps_per_epoch=cfg.n_steps_per_epoch,
        with_timestamp=False,
    )
    if ckpt is None:
        # What d3rlpy's fitter logs as params (its save_config), without
        # echoing the whole scaler statistics to the console.
        logger.adapter.write_params(
            LearnableConfigWithShape(observation_shape=(OBS_DIM,), action_size=ACTION_DIM, config=algo.config).serialize_to_dict()
        )
    meta = {**(checkpoint_meta or {}), "fingerprint": fingerprint}
    # Per-epoch losses survive a resume (kept in the checkpoint state).
    history: list[dict[str, float]] = [] if ckpt is None else list(ckpt.state.get("history", []))
    losses: dict[str, float] = {}
    t0 = time.perf_counter()
    epoch_t0, epoch_step0 = t0, step
    bar = progress_bar(cfg.n_steps, f"train {spec.run}", "step", initial=step)
    while step < cfg.n_steps:
        with logger.measure_time("step"):
            loss = algo.update(sampler.sample(cfg.batch_size, rng))
        for name, value in loss.items():
            logger.add_metric(name, value)
        step += 1
        bar.update(1)
        if step % cfg.n_steps_per_epoch == 0 or step == cfg.n_steps:
            now = time.perf_counter()
            logger.add_metric("time_steps_per_s", (step - epoch_step0) / max(now - epoch_t0, 1e-9))
            losses = logger.commit(math.ceil(step / cfg.n_steps_per_epoch), step)
            history.append({"step": step, **losses})
            epoch_t0, epoch_step0 = now, step
        if step % cfg.checkpoint_every_steps == 0 and step < cfg.n_steps:
            wall = wall_before + time.perf_counter() - t0
            save_checkpoint(checkpoints, algo, step, {**_rng_state(rng, wall), "history": list(history)}, meta)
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


def clear_checkpoints(folder: Path) -> None:
    folder = Path(folder)
    if (folder / LATEST).exists() or any(folder.glob("step_*")):
        shutil.rmtree(folder, ignore_errors=True)


# --------------------------------------------------------------------------- export


def versions() -> dict[str, str]:
    return {
        "d3rlpy": d3rlpy.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def _save_policy(algo: TD3PlusBC, path: str) -> None:
    with warnings.catch_warnings():
        # d3rlpy's scalers assert on shapes while traced; the check is on the
        # feature dims only, so the trace does generalise over batch sizes.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        algo.save_policy(path)


def policy_bytes(algo: TD3PlusBC) -> bytes:
    """``policy.pt`` as a function of the policy alone, so an unchanged run rewrites the same bytes.

    TorchScript's archive names its root folder after the file (a temporary
    name under :func:`~pipeline.files.atomic_write`), and its ``*.debug_pkl``
    records hold the source paths of the traced code (this checkout's, this
    venv's): saved under a fixed name, then rewritten without the debug
    records (``torch.jit.load`` needs none; only error messages lose source
    lines), with a fixed timestamp and a ``serialization_id`` that is a hash
    of the content (torch's own counts the archives this process wrote).
    """
    with tempfile.TemporaryDirectory(prefix="policy-") as tmp:
        path = Path(tmp) / POLICY_FILE
        _save_policy(algo, str(path))
        with zipfile.ZipFile(path) as src:
            records = [(i.filename, src.read(i)) for i in src.infolist() if not i.filename.endswith(".debug_pkl")]
    digest = hashlib.sha256(b"".join(n.encode() + b"\0" + data for n, data in records if not n.endswith("serialization_id")))
    sid = str(int(digest.hexdigest()[:32], 16) % 10**40).zfill(40).encode()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as dst:
        for name, data in records:
            dst.writestr(
                zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), sid if name.endswith("/.data/serialization_id") else data
            )
    return buf.getvalue()


def export_model(out: Path, result: TrainResult, config: Mapping[str, Any], metrics: Mapping[str, Any]) -> None:
    """Write policy.pt, model.d3, config.json and metrics.json into ``out`` (each atomically)."""
    # Built aside and swapped in whole: a failed export leaves the previous model folder.
    with staged_dir(Path(out)) as tmp:
        atomic_write_bytes(tmp / POLICY_FILE, policy_bytes(result.algo))
        atomic_write(tmp / MODEL_FILE, lambda p: result.algo.save(str(p)))
        atomic_write_json(tmp / CONFIG_FILE, dict(config))
        atomic_write_json(tmp / METRICS_FILE, dict(metrics))
        atomic_write_bytes(tmp / LOSSES_FILE, losses_csv(result.history).encode())


def losses_csv(history: Sequence[Mapping[str, float]]) -> str:
    """The training curves: one row per epoch (step, then the loss columns)."""
    columns = ["step"] + sorted({k for row in history for k in row if k != "step" and not k.startswith("time_")})
    lines = [",".join(columns)]
    lines += [
        ",".join(f"{row.get(c, float('nan')):.8g}" if c != "step" else str(int(row["step"])) for c in columns) for row in history
    ]
    return "\n".join(lines) + "\n"


def final_metrics(result: TrainResult) -> dict[str, Any]:
    """``metrics.json``: a function of the run's inputs (no wall time, steps/s or resume point:
    those go to MLflow, :func:`perf_metrics`), so retraining an unchanged run rewrites the same bytes."""
    return {
        "total_steps": result.total_steps,
        "losses": {k: v for k, v in result.losses.items() if not k.startswith("time_")},
        "n_clipped_actions": result.n_clipped_actions,
    }


def perf_metrics(result: TrainResult) -> dict[str, float]:
    """The run's timings, for MLflow only."""
    return {
        "perf/steps_per_s": result.steps_per_s,
        "perf/wall_s": result.wall_s,
        "perf/resumed_from_step": float(result.resumed_from_step),
    }


def load_policy(path: Path) -> torch.jit.ScriptModule:
    """The exported TorchScript policy: (N, 78) float32 observations -> (N, 6) desired poses."""
    return torch.jit.load(str(path), map_location="cpu")
