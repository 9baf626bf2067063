"""Resumable training: weights-only checkpoints, ``latest.json`` and run fingerprints.

Every ``checkpoint_every_steps`` the full model (networks, target networks, Adam states,
scalers), the step count and the RNG states are written, then ``latest.json`` is replaced
atomically. A later call with the same fingerprint (config, run spec, dataset digest)
continues from there, so a killed run ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import io
import json
import pickle
import random
import re
import shutil
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from d3rlpy.algos import TD3PlusBC

from pipeline.core.config import to_dict
from pipeline.core.digests import json_digest
from pipeline.core.files import atomic_write_bytes, atomic_write_json
from pipeline.core.workspace import Workspace
from pipeline.train.config import TD3PlusBCHyperparams
from pipeline.train.runs import RunSpec

LATEST = "latest.json"


def run_fingerprint(hp: TD3PlusBCHyperparams, spec: RunSpec, workspace: Workspace, dataset_digest: str) -> str:
    """What a checkpoint must match to be resumed (names/study and bookkeeping excluded): the
    learning config (:func:`pipeline.train.config.learning_config`), never ``train.execution``.

    ``dataset_digest``: :func:`pipeline.core.digests.arrays_digest` of the dataset's rows.
    """
    what = {
        "train": to_dict(hp),
        "run": spec.params(),
        "workspace": to_dict(workspace),
        "dataset": dataset_digest,
    }
    return json_digest(what)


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
    name = f"step_{step:09d}.pt"
    payload = {
        "step": step,
        "modules": {k: m.state_dict() for k, m in algo.impl._checkpointer.modules.items()},
        "state": dict(state),
    }
    # Serialised in memory, then written as bytes: torch's own file writer reports a full disk as a
    # RuntimeError ("unexpected pos"), a plain write as the OSError it is (pipeline.core.files.WriteError).
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(folder / name, buf.getvalue())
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


def rng_state(rng: np.random.Generator, wall_s: float) -> dict[str, Any]:
    """All RNG states as tensors and plain values (weights-only loadable)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy_sampler": rng.bit_generator.state,
        "numpy_global": [kind, torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss), float(cached)],
        "python": random.getstate(),
        "wall_s": wall_s,
    }


def restore_rng(state: Mapping[str, Any], rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    rng.bit_generator.state = state["numpy_sampler"]
    kind, keys, pos, has_gauss, cached = state["numpy_global"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def clear_checkpoints(folder: Path) -> None:
    folder = Path(folder)
    if (folder / LATEST).exists() or any(folder.glob("step_*")):
        shutil.rmtree(folder, ignore_errors=True)
