"""Stacked TD3+BC: K runs of a sweep trained together in one process (issue 11).

Method: TD3+BC (Fujimoto & Gu 2021) exactly as d3rlpy 2.8's ``TD3PlusBC``
runs it for the paper (§IV-A, "Training Procedure"; :mod:`pipeline.train.d3rlpy_backend`),
with D2RL actor and critics (Sinha et al. 2020; :mod:`pipeline.train.networks`).
The K runs' weights are stacked, (K, in, out) per layer, so one batched
matmul serves every run, while each run keeps its own dataset and sampler,
alpha (``lambda_k = alpha_k / mean|Q_k|``), seed, torch generator (dropout
masks, target-policy noise), batch-norm statistics over its own batch and
Adam moments. Runs never influence each other.

Contract
--------
* :func:`train_group` (``group``): datasets + run specs + ``TD3PlusBCHyperparams`` +
  :class:`StackedConfig` -> one :class:`pipeline.train.d3rlpy_backend.TrainResult` per run,
  whose ``algo`` is a d3rlpy ``TD3PlusBC``: :func:`pipeline.train.export.export_model`
  writes ``model.d3``, ``policy_weights.npz`` and ``policy.pt`` as today. Checkpoints are weights-only
  and resume bit-identically.
* :func:`init_trainer` / :func:`import_run` / :func:`export_run` (``bridge``):
  d3rlpy <-> stacked run k (weights, targets, batch-norm statistics, Adam).
* :class:`StackedTD3PlusBC` (``trainer``): the stacked update itself.

Numerics: in fp32 a stacked run reproduces d3rlpy's update bit for bit
(the same kernels per run, the same random stream), alone or in a group of
any size; bf16 (``precision: auto`` on AMX / AVX512-BF16 CPUs) trades that
for speed: bf16 matmuls and activations, fused Adam, cheaper dropout draws.
Figures: ``benchmarks/train_speed_stacked.py``.
"""

from pipeline.train.stacked.bridge import export_run, import_run, init_trainer
from pipeline.train.stacked.group import load_group_checkpoint, save_group_checkpoint, split_group, train_group
from pipeline.train.stacked.options import StackedConfig, bf16_supported, cpu_bf16_flags, resolve_precision
from pipeline.train.stacked.trainer import StackedTD3PlusBC

__all__ = [
    "StackedConfig",
    "StackedTD3PlusBC",
    "bf16_supported",
    "cpu_bf16_flags",
    "export_run",
    "import_run",
    "init_trainer",
    "load_group_checkpoint",
    "resolve_precision",
    "save_group_checkpoint",
    "split_group",
    "train_group",
]
