"""A trained actor as data: ``policy_weights.npz`` and config.json's ``policy`` entry, rebuilt in Python.

Why data: ``policy.pt`` is TorchScript, a program. Its graph can call
``torch.from_file`` and so read and write any file the process can reach
(issue 28, item 5: a planted one did, and evaluation ran it with normal
metrics). So evaluation never loads it: :func:`load_actor` rebuilds the
actor from arrays and a spec, and the only code that runs is this module's.
``policy.pt`` stays the deployment export, trusted like a program.

Contract (format :data:`ACTOR_FORMAT`), in ``processed/models/<group>/<run>/``:

* ``policy_weights.npz`` (:data:`~pipeline.train.runs.WEIGHTS_FILE`): float32
  arrays only, read with ``np.load(allow_pickle=False)`` (an object array, a
  pickle, fails to load). Names: ``observation_mean``, ``observation_std`` (78),
  ``action_minimum``, ``action_maximum`` (6), then per hidden layer ``i``
  ``layer<i>.weight`` (H, in_i), ``layer<i>.bias`` (H) and, with batch norm,
  ``layer<i>.bn_weight``, ``bn_bias``, ``bn_running_mean``, ``bn_running_var`` (H),
  and ``head.weight`` (6, H), ``head.bias`` (6). ``in_0`` = 78, ``in_i`` = H + 78.
  Written by :func:`weights_bytes` with fixed member order and timestamps, so
  the same weights give the same bytes.
* config.json's ``policy`` entry (:class:`ActorSpec`): the architecture, the
  scalers' kind and eps, and the sha256 of the weights file.

The computation is d3rlpy 2.8's ``save_policy`` graph of
:class:`pipeline.train.networks.D2RLEncoder` inside a ``DeterministicPolicy``,
op for op in float32 (so the outputs match ``policy.pt``'s; tests compare them):
``z = (x - mean) / (std + eps)``; ``h_0 = BN_0(relu(W_0 z + b_0))``,
``h_i = BN_i(relu(W_i [h_{i-1}, z] + b_i))`` (D2RL: the input reaches every
layer); ``a = tanh(W h + b)``; ``pose = (max - min) * ((a + 1) / 2) + min``.
Dropout is the identity at inference.

Light: numpy at import, torch when an actor is built.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from pipeline.core.config import ConfigError, check, from_mapping
from pipeline.core.mdp import ACTION_DIM, OBS_DIM
from pipeline.train.runs import CONFIG_FILE, WEIGHTS_FILE

if TYPE_CHECKING:
    import torch

ACTOR_FORMAT = "d2rl-actor/1"
POLICY_KEY = "policy"  # config.json's entry for the actor


class ActorFileError(ValueError):
    """The actor's weights or spec are missing, unreadable or do not fit each other."""


@dataclass(frozen=True)
class ActorSpec:
    """config.json's ``policy`` entry: what the arrays of the weights file mean. No defaults: the
    values come from the trained algo (:func:`pipeline.train.export.actor_data`), never from here."""

    format: Literal["d2rl-actor/1"]
    weights_sha256: str  # of the weights file's bytes
    observation_dim: int
    action_dim: int
    hidden_units: int
    n_layers: int
    activation: Literal["relu"]
    dense_input: bool  # D2RL: layer i > 0 sees [h_{i-1}, z]
    batch_norm: bool
    batch_norm_eps: float
    observation_scaler: Literal["standard"]
    observation_scaler_eps: float
    action_scaler: Literal["min_max"]
    output: Literal["tanh"]

    def validate(self, prefix: str = POLICY_KEY) -> None:
        check(self.observation_dim == OBS_DIM, f"{prefix}.observation_dim", f"must be {OBS_DIM}, got {self.observation_dim}")
        check(self.action_dim == ACTION_DIM, f"{prefix}.action_dim", f"must be {ACTION_DIM}, got {self.action_dim}")
        check(self.hidden_units >= 1, f"{prefix}.hidden_units", f"must be >= 1, got {self.hidden_units}")
        check(self.n_layers >= 1, f"{prefix}.n_layers", f"must be >= 1, got {self.n_layers}")
        check(self.dense_input, f"{prefix}.dense_input", "must be true (the D2RL actor)")
        for key in ("batch_norm_eps", "observation_scaler_eps"):
            value = getattr(self, key)
            check(np.isfinite(value) and value > 0, f"{prefix}.{key}", f"must be > 0, got {value}")

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Every array of the weights file and its shape."""
        h, obs, act = self.hidden_units, self.observation_dim, self.action_dim
        out: dict[str, tuple[int, ...]] = {
            "observation_mean": (obs,),
            "observation_std": (obs,),
            "action_minimum": (act,),
            "action_maximum": (act,),
        }
        for i in range(self.n_layers):
            out[f"layer{i}.weight"] = (h, obs if i == 0 else h + obs)
            out[f"layer{i}.bias"] = (h,)
            if self.batch_norm:
                for name in ("bn_weight", "bn_bias", "bn_running_mean", "bn_running_var"):
                    out[f"layer{i}.{name}"] = (h,)
        out["head.weight"] = (act, h)
        out["head.bias"] = (act,)
        return out

    def to_config(self) -> dict[str, Any]:
        return asdict(self)


def read_spec(entry: Any, where: str) -> ActorSpec:
    """config.json's ``policy`` entry as an ActorSpec; ActorFileError naming ``where`` and the key."""
    if entry is None:
        raise ActorFileError(f"{where}: no {POLICY_KEY!r} entry (a model folder from before the weights file: retrain it)")
    try:
        return from_mapping(ActorSpec, entry, POLICY_KEY)
    except ConfigError as exc:
        raise ActorFileError(f"{where}: {exc}") from None


def check_arrays(spec: ActorSpec, arrays: Mapping[str, np.ndarray], where: str) -> None:
    """The arrays are exactly the spec's: names, shapes, float32, finite (std and BN variance >= 0)."""
    expected = spec.shapes()
    missing, extra = sorted(set(expected) - set(arrays)), sorted(set(arrays) - set(expected))
    if missing or extra:
        raise ActorFileError(f"{where}: arrays do not fit the spec (missing {missing}, unexpected {extra})")
    for name, shape in expected.items():
        value = arrays[name]
        if value.dtype != np.float32 or value.shape != shape:
            raise ActorFileError(f"{where}: {name} is {value.dtype} {value.shape}, expected float32 {shape}")
        if not np.isfinite(value).all():
            raise ActorFileError(f"{where}: {name} has non-finite values")
    for name in ("observation_std", *(f"layer{i}.bn_running_var" for i in range(spec.n_layers) if spec.batch_norm)):
        if (arrays[name] < 0).any():
            raise ActorFileError(f"{where}: {name} has negative values")


def weights_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An ``.npz`` of ``arrays`` (sorted, uncompressed, fixed timestamps): the same arrays, the same bytes.

    ``np.savez`` stamps each member with the current time; this writes the
    same ``.npy`` members (format 1.0, no pickle) with a fixed one.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), version=(1, 0), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), member.getvalue())
    return buf.getvalue()


def actor_files(spec_values: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> tuple[bytes, dict[str, Any]]:
    """The weights file's bytes and config.json's ``policy`` entry for an actor (its spec less the digest)."""
    data = weights_bytes(arrays)
    spec = from_mapping(ActorSpec, {"format": ACTOR_FORMAT, **spec_values, "weights_sha256": _sha256(data)}, POLICY_KEY)
    check_arrays(spec, arrays, "actor")
    return data, spec.to_config()


def read_weights(data: bytes, where: str) -> dict[str, np.ndarray]:
    """The arrays of a weights file's bytes, never unpickling: ActorFileError for anything else."""
    try:
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):  # a bare .npy
            raise ActorFileError(f"{where}: not an .npz archive of arrays")
        with loaded as npz:
            # NpzFile hands back a member that is no .npy array (a torch.save pickle, say) as raw bytes.
            odd = [name for name in (npz.zip.namelist() if npz.zip else ["?"]) if not name.endswith(".npy")]
            if odd:
                raise ActorFileError(f"{where}: not a weights file of plain arrays (member {odd[0]!r} is no .npy array)")
            return {name: npz[name] for name in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        if isinstance(exc, ActorFileError):
            raise
        # numpy: "Cannot load file containing pickled data when allow_pickle=False" for a pickle or an object array
        raise ActorFileError(f"{where}: not a weights file of plain arrays ({type(exc).__name__}: {exc})") from None


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class DataActor:
    """The actor computed from its arrays: (N, 78) float32 observations -> (N, 6) poses (torch tensors)."""

    def __init__(self, spec: ActorSpec, arrays: Mapping[str, np.ndarray]) -> None:
        import torch

        check_arrays(spec, arrays, "actor")
        self.spec = spec
        self._t = {name: torch.from_numpy(np.array(value, dtype=np.float32)) for name, value in arrays.items()}

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        import torch
        from torch.nn import functional as F  # noqa: N812 (torch's own alias)

        t, spec = self._t, self.spec
        # d3rlpy's StandardObservationScaler.transform and MinMaxActionScaler.reverse_transform, as traced.
        z = (x - t["observation_mean"]) / (t["observation_std"] + spec.observation_scaler_eps)
        h = z
        for i in range(spec.n_layers):
            h = F.relu(F.linear(z if i == 0 else torch.cat([h, z], dim=1), t[f"layer{i}.weight"], t[f"layer{i}.bias"]))
            if spec.batch_norm:
                h = F.batch_norm(
                    h,
                    t[f"layer{i}.bn_running_mean"],
                    t[f"layer{i}.bn_running_var"],
                    t[f"layer{i}.bn_weight"],
                    t[f"layer{i}.bn_bias"],
                    training=False,
                    eps=spec.batch_norm_eps,
                )
        a = torch.tanh(F.linear(h, t["head.weight"], t["head.bias"]))
        lo, hi = t["action_minimum"], t["action_maximum"]
        return ((hi - lo) * ((a + 1.0) / 2.0)) + lo


def load_actor(model: Path) -> DataActor:
    """The actor of a model folder from ``policy_weights.npz`` and config.json's ``policy`` entry alone;
    ``policy.pt`` is never opened. FileNotFoundError for a missing file, ActorFileError for a bad one."""
    model = Path(model)
    weights, config_path = model / WEIGHTS_FILE, model / CONFIG_FILE
    if not weights.is_file():
        raise FileNotFoundError(f"{weights}: policy weights not found")
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: model config not found (it holds the actor's architecture)")
    try:
        config = json.loads(config_path.read_text())
    except (ValueError, OSError) as exc:
        raise ActorFileError(f"{config_path}: not valid JSON ({exc})") from None
    if not isinstance(config, dict):
        raise ActorFileError(f"{config_path}: expected a JSON object")
    spec = read_spec(config.get(POLICY_KEY), str(config_path))
    data = weights.read_bytes()
    if _sha256(data) != spec.weights_sha256:
        raise ActorFileError(
            f"{weights}: sha256 differs from {config_path}'s {POLICY_KEY}.weights_sha256 (not this run's weights)"
        )
    arrays = read_weights(data, str(weights))
    check_arrays(spec, arrays, str(weights))
    return DataActor(spec, arrays)
