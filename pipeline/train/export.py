"""A trained run's model folder: ``policy.pt``, ``model.d3``, ``config.json``, ``metrics.json``, ``losses.csv``."""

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

from pipeline.core.digests import policy_archive_digest
from pipeline.core.files import atomic_write, atomic_write_bytes, atomic_write_json, staged_dir
from pipeline.train.d3rlpy_backend import TrainResult
from pipeline.train.runs import CONFIG_FILE, LOSSES_FILE, METRICS_FILE, MODEL_FILE, POLICY_FILE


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
