"""A trained run's model folder: ``policy_weights.npz``, ``policy.pt``, ``model.d3``, ``config.json``, ``metrics.json``, ``losses.csv``.

Both backends end in a d3rlpy ``TD3PlusBC`` (the stacked one through
:func:`pipeline.train.stacked.export_run`), so one export serves them. The
actor goes out twice: as data (``policy_weights.npz`` and config.json's
``policy`` entry, :mod:`pipeline.train.actor`), which evaluation loads, and as
TorchScript (``policy.pt``), the deployment export, a program trusted as one.
"""

from __future__ import annotations

import io
import platform
import tempfile
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import d3rlpy
import numpy as np
import torch
from d3rlpy.algos import TD3PlusBC
from torch import nn

from pipeline.core.digests import policy_archive_digest
from pipeline.core.files import atomic_write, atomic_write_bytes, atomic_write_json, staged_dir
from pipeline.train.actor import POLICY_KEY, actor_files
from pipeline.train.d3rlpy_backend import TrainResult
from pipeline.train.runs import CONFIG_FILE, LOSSES_FILE, METRICS_FILE, MODEL_FILE, POLICY_FILE, WEIGHTS_FILE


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
    name under :func:`~pipeline.core.files.atomic_write`), and its ``*.debug_pkl``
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
    sid = str(int(policy_archive_digest(records)[:32], 16) % 10**40).zfill(40).encode()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as dst:
        for name, data in records:
            dst.writestr(
                zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), sid if name.endswith("/.data/serialization_id") else data
            )
    return buf.getvalue()


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float32).numpy().copy()


def actor_data(algo: TD3PlusBC) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The greedy actor of ``algo`` as :class:`pipeline.train.actor.ActorSpec` values and float32 arrays:
    what ``save_policy`` traces (observation scaler, D2RL trunk, head, tanh, action scaler), as data."""
    cfg = algo.config
    factory, obs_scaler, act_scaler = cfg.actor_encoder_factory, cfg.observation_scaler, cfg.action_scaler
    policy = algo.impl.modules.policy
    # The scalers' float32 copies are what the traced graph computes with (d3rlpy's _set_torch_value).
    arrays = {
        "observation_mean": np.asarray(obs_scaler.mean, dtype=np.float32),
        "observation_std": np.asarray(obs_scaler.std, dtype=np.float32),
        "action_minimum": np.asarray(act_scaler.minimum, dtype=np.float32),
        "action_maximum": np.asarray(act_scaler.maximum, dtype=np.float32),
    }
    bn_eps = 1e-5
    for i, block in enumerate(policy._encoder.trunk.blocks):
        linear = next(m for m in block if isinstance(m, nn.Linear))
        arrays[f"layer{i}.weight"], arrays[f"layer{i}.bias"] = _array(linear.weight), _array(linear.bias)
        bn: Any = next((m for m in block if isinstance(m, nn.BatchNorm1d)), None)
        if bn is not None:
            bn_eps = float(bn.eps)
            arrays[f"layer{i}.bn_weight"], arrays[f"layer{i}.bn_bias"] = _array(bn.weight), _array(bn.bias)
            arrays[f"layer{i}.bn_running_mean"], arrays[f"layer{i}.bn_running_var"] = (
                _array(bn.running_mean),
                _array(bn.running_var),
            )
    arrays["head.weight"], arrays["head.bias"] = _array(policy._fc.weight), _array(policy._fc.bias)
    spec = {
        "observation_dim": int(algo.impl.observation_shape[0]),
        "action_dim": int(algo.impl.action_size),
        "hidden_units": int(factory.hidden_units),
        "n_layers": int(factory.n_layers),
        "activation": "relu",  # pipeline.train.networks._D2RLTrunk
        "dense_input": True,
        "batch_norm": bool(factory.use_batch_norm),
        "batch_norm_eps": bn_eps,
        "observation_scaler": obs_scaler.get_type(),
        "observation_scaler_eps": float(obs_scaler.eps),
        "action_scaler": act_scaler.get_type(),
        "output": "tanh",  # d3rlpy's DeterministicPolicy: squashed_mu
    }
    return spec, arrays


def export_model(out: Path, result: TrainResult, config: Mapping[str, Any], metrics: Mapping[str, Any]) -> None:
    """Write policy_weights.npz, policy.pt, model.d3, config.json (``config`` and the actor's ``policy``
    entry) and metrics.json into ``out`` (each atomically)."""
    weights, actor_entry = actor_files(*actor_data(result.algo))
    # Built aside and swapped in whole: a failed export leaves the previous model folder.
    with staged_dir(Path(out)) as tmp:
        atomic_write_bytes(tmp / WEIGHTS_FILE, weights)
        atomic_write_bytes(tmp / POLICY_FILE, policy_bytes(result.algo))
        atomic_write(tmp / MODEL_FILE, lambda p: result.algo.save(str(p)))
        atomic_write_json(tmp / CONFIG_FILE, {**config, POLICY_KEY: actor_entry})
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
    """The exported TorchScript policy: (N, 78) float32 observations -> (N, 6) desired poses.

    Runs the file's graph, which can touch the disk: for deployment and for
    checking an export of this process, never for a model folder from elsewhere
    (evaluation loads :func:`pipeline.train.actor.load_actor`)."""
    return torch.jit.load(str(path), map_location="cpu")
