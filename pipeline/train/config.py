"""The ``train`` section of params.yaml: TD3+BC's hyperparameters and how a run executes.

Two sections, so that what a run learns and how it is computed never mix:

* ``train.td3plusbc`` (:class:`TD3PlusBCHyperparams`): the algorithm, its
  networks, optimiser and step budget. Field names follow d3rlpy's
  ``TD3PlusBCConfig`` where they correspond (``batch_size``, ``gamma``,
  ``actor_learning_rate``, ``critic_learning_rate``, ``tau``, ``n_critics``,
  ``target_smoothing_sigma``, ``target_smoothing_clip``,
  ``update_actor_interval``; ``n_steps`` and ``n_steps_per_epoch`` as
  ``fit()``'s). This is :func:`learning_config`: what a trained run is a
  function of, in its fingerprint and its model folder's ``config.json``.
* ``train.execution`` (:class:`RunExecution`): backend, precision, device,
  threads, worker processes, kept checkpoints. None of it is in the learning
  config; the numerics it can change (backend, resolved precision, device) are
  added to the model and group fingerprints where they are computed
  (:mod:`pipeline.train.groups`, :mod:`pipeline.train.stacked.group`).

The alpha of TD3+BC is a run's, not the section's (:class:`pipeline.train.runs.RunSpec`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from pipeline.core.config import check, check_range, to_dict

BACKENDS = ("d3rlpy", "stacked")


PRECISIONS = ("fp32", "bf16", "auto")  # pipeline.train.stacked.options.PRECISIONS


@dataclass(frozen=True)
class TD3PlusBCHyperparams:
    """``train.td3plusbc``: TD3+BC's hyperparameters, networks, optimiser and step budget (shared by all runs)."""

    n_steps: int = 6000  # gradient steps (paper: 1e6, profiles/paper.yaml)
    n_steps_per_epoch: int = 500  # losses are averaged and logged once per epoch
    checkpoint_every_steps: int = 1000  # full-model checkpoint interval: a multiple of n_steps_per_epoch
    batch_size: int = 256
    gamma: float = 0.95  # paper's hyperparameter search
    actor_learning_rate: float = 1e-4
    critic_learning_rate: float = 1e-4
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

    def validate(self, prefix: str = "train.td3plusbc") -> None:
        # Upper bounds far above any useful run (paper: 1e6 steps, 4 x 256 units), below what
        # would size tensors past a machine's memory or loop for years.
        for name, hi in (
            ("n_steps", 100_000_000),
            ("n_steps_per_epoch", 100_000_000),
            ("checkpoint_every_steps", 100_000_000),
            ("batch_size", 65_536),
            ("hidden_units", 16_384),
            ("n_layers", 64),
            ("n_critics", 64),
            ("update_actor_interval", 10_000),
        ):
            check(getattr(self, name) >= 1, f"{prefix}.{name}", f"must be >= 1, got {getattr(self, name)}")
            check(getattr(self, name) <= hi, f"{prefix}.{name}", f"must be <= {hi}, got {getattr(self, name)}")
        check_range(self.gamma, f"{prefix}.gamma", 0.0, 1.0)
        check(self.gamma < 1.0, f"{prefix}.gamma", "must be < 1")
        for name in ("actor_learning_rate", "critic_learning_rate", "adam_eps", "tau"):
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
        # A checkpoint keeps the committed epochs' loss means, not a half epoch's losses: resumed from
        # inside an epoch, that epoch's logged mean would cover only its second part (losses.csv, MLflow).
        check(
            self.checkpoint_every_steps % self.n_steps_per_epoch == 0,
            f"{prefix}.checkpoint_every_steps",
            f"must be a multiple of {prefix}.n_steps_per_epoch={self.n_steps_per_epoch}, got {self.checkpoint_every_steps}"
            " (a run resumed inside an epoch would log a different mean loss for that epoch)",
        )


@dataclass(frozen=True)
class RunExecution:
    """``train.execution``: how a group's runs are computed, not what they learn."""

    backend: str = "stacked"  # stacked: a group's runs in one process (pipeline.train.stacked); d3rlpy: one at a time
    precision: str = "auto"  # stacked only: fp32 (bit-identical to d3rlpy) | bf16 | auto (bf16 where native)
    device: str = "cpu"  # cpu | cuda | cuda:N
    torch_threads: int = 0  # 0: every core this process may use (stacked); d3rlpy: torch's default
    workers: int = 2  # stacked on CPU: processes a group's runs are split over (pipeline.train.stacked.parallel)
    keep_checkpoints: bool = False  # keep checkpoints/ after a finished run

    def validate(self, prefix: str = "train.execution") -> None:
        check(self.backend in BACKENDS, f"{prefix}.backend", f"must be one of {list(BACKENDS)}, got {self.backend!r}")
        check(self.precision in PRECISIONS, f"{prefix}.precision", f"must be one of {list(PRECISIONS)}, got {self.precision!r}")
        check(
            self.backend == "stacked" or self.precision == "fp32",
            f"{prefix}.precision",
            f"{self.precision!r} needs {prefix}.backend 'stacked' (d3rlpy trains in fp32)",
        )
        check(
            re.fullmatch(r"cpu|cuda(:\d+)?", self.device) is not None,
            f"{prefix}.device",
            f"must be cpu, cuda or cuda:N, got {self.device!r}",
        )
        check_range(self.torch_threads, f"{prefix}.torch_threads", lo=0, hi=1024)
        check_range(self.workers, f"{prefix}.workers", lo=1, hi=256)


@dataclass(frozen=True)
class TrainConfig:
    """The ``train`` section of params.yaml: ``td3plusbc`` (what is learnt) and ``execution`` (how)."""

    td3plusbc: TD3PlusBCHyperparams = field(default_factory=TD3PlusBCHyperparams)
    execution: RunExecution = field(default_factory=RunExecution)


def learning_config(cfg: TrainConfig) -> dict[str, Any]:
    """What a trained run is a function of: the ``train.td3plusbc`` section, never ``train.execution``."""
    return to_dict(cfg.td3plusbc)
