"""pipeline.train.actor: a trained actor as data, and evaluation never running policy.pt (issue 28, item 5).

Real exports of both backends (tiny D2RL 2 x 16 networks with batch norm, as
tests/test_train.py and tests/test_stacked.py train them) are loaded from
their weights file and config.json and compared with their own TorchScript
``policy.pt`` on the same observations. Then the broken inputs: a
``policy.pt`` that reads one file and writes another (``torch.from_file``), and
weights files that carry a pickle.
"""

from __future__ import annotations

import io
import json
import pathlib
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from pipeline.core.workspace import Workspace
from pipeline.dataset.relabel import GoalDataset, read_dataset
from pipeline.edges.cli import run_stage
from pipeline.evaluation.config import PolicyError
from pipeline.evaluation.policies import load_policy
from pipeline.train.actor import ActorFileError, actor_files, load_actor, read_weights
from pipeline.train.config import RunExecution, TD3PlusBCHyperparams, TrainConfig
from pipeline.train.d3rlpy_backend import train_policy
from pipeline.train.export import export_model, final_metrics
from pipeline.train.runs import CONFIG_FILE, POLICY_FILE, WEIGHTS_FILE, RunSpec
from tests.evalfixtures import TINY as TINY_EVAL
from tests.evalfixtures import goal_seeking_actor, out_paths, save_policy

HP = TD3PlusBCHyperparams(n_steps=20, n_steps_per_epoch=5, checkpoint_every_steps=5, batch_size=32, hidden_units=16, n_layers=2)
D3RLPY = TrainConfig(td3plusbc=HP, execution=RunExecution(backend="d3rlpy", precision="fp32", torch_threads=1, workers=1))
TOLERANCE = 1e-6  # the stated bound; measured 0.0 (the same float32 ops in the same order)


def _spec(k: int, alpha: float = 2.5) -> RunSpec:
    return RunSpec(run=f"r{k}", material="soft", ratio=2, alpha=alpha, seed=k, study="unit")


@pytest.fixture(scope="module")
def dataset(dataset_dir: Path) -> GoalDataset:
    return read_dataset(dataset_dir)


def _observations(dataset: GoalDataset) -> np.ndarray:
    """Training observations, noisy ones and ones far outside the data (the tanh saturates there)."""
    obs = np.asarray(dataset.rows["observations"][:64], dtype=np.float32)
    noisy = obs + np.random.default_rng(0).normal(scale=0.05, size=obs.shape).astype(np.float32)
    return np.concatenate([obs, noisy, obs * 50.0, np.zeros((1, obs.shape[1]), np.float32)])


def _compare_with_torchscript(model: Path, obs: np.ndarray) -> float:
    """Max |data actor - policy.pt| on ``obs``, evaluation's loader against the TorchScript export."""
    data = load_policy(model)(obs.astype(np.float64))
    script = torch.jit.load(str(model / POLICY_FILE), map_location="cpu")  # our own export, just written
    with torch.no_grad():
        reference = script(torch.from_numpy(obs)).numpy().astype(np.float64)
    assert data.shape == reference.shape == (len(obs), 6)
    return float(np.abs(data - reference).max())


@pytest.mark.slow
def test_data_actor_equals_policy_pt_d3rlpy(dataset: GoalDataset, tmp_path: Path) -> None:
    result = train_policy(dataset, D3RLPY, _spec(0), Workspace(), tmp_path / "ckpt")
    model = tmp_path / "model"
    export_model(model, result, {"run": "r0"}, final_metrics(result))
    entry = json.loads((model / CONFIG_FILE).read_text())["policy"]
    assert (entry["hidden_units"], entry["n_layers"], entry["batch_norm"], entry["format"]) == (16, 2, True, "d2rl-actor/1")
    obs = _observations(dataset)
    assert _compare_with_torchscript(model, obs) <= TOLERANCE
    np.testing.assert_allclose(load_policy(model)(obs), result.algo.predict(obs), atol=1e-6)
    # The same weights, the same bytes: a re-export rewrites an identical file.
    before = (model / WEIGHTS_FILE).read_bytes()
    export_model(model, result, {"run": "r0"}, final_metrics(result))
    assert (model / WEIGHTS_FILE).read_bytes() == before


@pytest.mark.slow
def test_data_actor_equals_policy_pt_stacked(dataset: GoalDataset, tmp_path: Path) -> None:
    from pipeline.train.stacked import StackedConfig, train_group

    specs = [_spec(0), _spec(1, alpha=1.0)]
    results = train_group([dataset, dataset], specs, HP, Workspace(), tmp_path / "ckpt", StackedConfig(precision="fp32"))
    obs = _observations(dataset)
    for spec, result in zip(specs, results, strict=True):
        model = tmp_path / spec.run
        export_model(model, result, {"run": spec.run}, final_metrics(result))
        assert _compare_with_torchscript(model, obs) <= TOLERANCE


def test_weights_file_is_plain_arrays_with_fixed_bytes() -> None:
    spec, arrays = goal_seeking_actor()
    data, entry = actor_files(spec, arrays)
    assert actor_files(spec, arrays) == (data, entry)
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        assert [i.filename for i in zf.infolist()] == sorted(f"{k}.npy" for k in arrays)
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    loaded = read_weights(data, "w")
    assert set(loaded) == set(arrays) and all(np.array_equal(loaded[k], arrays[k]) for k in arrays)


# --------------------------------------------------------------------------- a policy.pt that touches the disk


class DiskTouchingPolicy(torch.nn.Module):
    """What issue 28 planted: a TorchScript policy that reads ``secret`` and writes its bytes into
    ``marker`` (created if missing) through ``torch.from_file``, then returns plausible poses."""

    def __init__(self, secret: str, marker: str, size: int) -> None:
        super().__init__()
        self.secret, self.marker, self.size = secret, marker, size

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        read = torch.from_file(self.secret, shared=False, size=self.size, dtype=torch.uint8)
        written = torch.from_file(self.marker, shared=True, size=self.size, dtype=torch.uint8)
        written.copy_(read)
        # The poses depend on what was written, so no graph pass can drop the file access as dead code.
        return torch.zeros(obs.shape[0], 6) + torch.tensor([0.45, 0.2, 0.45, -0.2, 0.0, 0.0]) + 0.0 * written[0].float()


def _plant(model: Path, tmp_path: Path) -> Path:
    """A disk-touching policy.pt in ``model``; shows it does touch the disk when run; the marker path."""
    secret, marker = tmp_path / "secret.bin", tmp_path / "marker.bin"
    secret.write_bytes(b"SECRET-BYTES-16!")
    torch.jit.script(DiskTouchingPolicy(str(secret), str(marker), 16)).save(str(model / POLICY_FILE))
    torch.jit.load(str(model / POLICY_FILE))(torch.zeros(1, 78))  # the payload is real ...
    assert marker.read_bytes() == secret.read_bytes()
    marker.unlink()  # ... and gone again before evaluation
    return marker


def _refuse_torchscript(mp: pytest.MonkeyPatch) -> list[str]:
    """Every way into TorchScript loading, recorded and refused (while ``mp`` is active)."""
    calls: list[str] = []

    def refuse(*args: Any, **kwargs: Any) -> None:
        calls.append(str(args[:1]))
        raise AssertionError("evaluation loaded TorchScript")

    mp.setattr(torch.jit, "load", refuse)
    mp.setattr(torch._C, "import_ir_module", refuse)
    mp.setattr(torch._C, "import_ir_module_from_buffer", refuse)
    return calls


def test_evaluation_never_runs_policy_pt(tmp_path: Path) -> None:
    model = save_policy(tmp_path / "model")
    marker = _plant(model, tmp_path)
    clean = save_policy(tmp_path / "clean")
    obs = np.random.default_rng(0).normal(scale=0.3, size=(5, 78))
    with pytest.MonkeyPatch.context() as mp:
        calls = _refuse_torchscript(mp)
        np.testing.assert_array_equal(load_policy(model)(obs), load_policy(clean)(obs))  # the data weights' poses
    assert calls == [] and not marker.exists()


@pytest.mark.slow
def test_evaluate_sim_with_a_disk_touching_policy_pt_runs_the_weights_only(
    tmp_path: Path, tracked: Path, write_params: Any, store: str
) -> None:
    """stages.evaluate_sim on a model folder whose policy.pt reads and writes files: rc 0, the metrics of
    the same folder without it, and neither the write nor a TorchScript load happen."""
    from stages import evaluate_sim

    params = write_params(tmp_path, {"evaluate": {**TINY_EVAL, "n_random_sequences": 0, "protocols": ["paper"]}})
    spec = {"run": "soft-2-s0", "material": "soft", "ratio": 2.0, "alpha": 2.5, "seed": 0, "strategy": "intra", "study": "s"}
    models = {name: save_policy(tmp_path / name / "models" / "soft-2-s0", {"run": spec}) for name in ("clean", "planted")}
    marker = _plant(models["planted"], tmp_path)
    metrics = {}
    with pytest.MonkeyPatch.context() as mp:
        calls = _refuse_torchscript(mp)
        for name, model in models.items():
            paths = out_paths(tmp_path / name, tracked)
            argv = ["--params", str(params), "--run", "soft-2-s0", "--model", str(model), "--tracked", str(tracked)]
            argv += ["--out", str(paths.out_json), "--log-dir", str(paths.log_dir)]
            assert run_stage(evaluate_sim.main, argv) == 0
            metrics[name] = json.loads(paths.out_json.read_text())
    assert calls == [] and not marker.exists()
    per = np.asarray(metrics["planted"]["rmse_per_shape"])
    assert per.shape == (8,) and np.isfinite(per).all() and (per < 0.2).all()
    assert metrics["planted"]["rmse_per_shape"] == metrics["clean"]["rmse_per_shape"]


# --------------------------------------------------------------------------- weights files that carry a pickle


class Payload:
    """Unpickling this creates ``path``: the stand-in for any code a pickle can run."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, ...]:
        return (pathlib.Path.touch, (self.path,))


def _with_weights(model: Path, data: bytes) -> None:
    """Put ``data`` as the weights file, with config.json's digest updated, so the loader reaches it."""
    import hashlib

    (model / WEIGHTS_FILE).write_bytes(data)
    config = json.loads((model / CONFIG_FILE).read_text())
    config["policy"]["weights_sha256"] = hashlib.sha256(data).hexdigest()
    (model / CONFIG_FILE).write_text(json.dumps(config))


def test_a_weights_file_with_a_pickle_is_refused_unopened(tmp_path: Path) -> None:
    marker = tmp_path / "unpickled"
    pickle.loads(pickle.dumps(Payload(marker)))  # the payload is real ...
    assert marker.exists()
    marker.unlink()
    model = save_policy(tmp_path / "model")
    _, arrays = goal_seeking_actor()
    # An npz whose one extra member is an object array (a pickle inside an .npy).
    buf = io.BytesIO()
    np.savez(buf, **{**arrays, "head.bias": np.array([Payload(marker)], dtype=object)})
    _with_weights(model, buf.getvalue())
    with pytest.raises(PolicyError, match=r"policy_weights.npz: not a weights file of plain arrays .*allow_pickle=False"):
        load_policy(model)
    # torch.save files (a zip around a pickle, and the older bare pickle) under the weights file's name.
    for zipped in (True, False):
        buf = io.BytesIO()
        torch.save({"head.bias": Payload(marker)}, buf, _use_new_zipfile_serialization=zipped)
        _with_weights(model, buf.getvalue())
        with pytest.raises(PolicyError, match=r"policy_weights.npz: not a weights file of plain arrays"):
            load_policy(model)
    _with_weights(model, pickle.dumps(Payload(marker)))
    with pytest.raises(PolicyError, match=r"policy_weights.npz: not a weights file of plain arrays .*pickled \(object\) data"):
        load_policy(model)
    assert not marker.exists()


def test_bad_weights_and_specs_are_refused(tmp_path: Path) -> None:
    spec, arrays = goal_seeking_actor()
    cases: dict[str, tuple[dict[str, Any], dict[str, np.ndarray], str]] = {
        "nan": (spec, {**arrays, "head.bias": np.full(6, np.nan, np.float32)}, r"head.bias has non-finite values"),
        "float64": (spec, {**arrays, "head.bias": np.zeros(6)}, r"head.bias is float64 \(6,\), expected float32"),
        "extra": (spec, {**arrays, "more": np.zeros(1, np.float32)}, r"unexpected \['more'\]"),
        "negative_std": (spec, {**arrays, "observation_std": -np.ones(78, np.float32)}, r"observation_std has negative"),
    }
    for name, (values, data, message) in cases.items():
        with pytest.raises(ActorFileError, match=message):
            actor_files(values, data)  # refused on the way out ...
        model = save_policy(tmp_path / name)
        buf = io.BytesIO()
        np.savez(buf, **data)
        _with_weights(model, buf.getvalue())
        with pytest.raises(ActorFileError, match=message):
            load_actor(model)  # ... and on the way in
    model = save_policy(tmp_path / "activation")
    config = json.loads((model / CONFIG_FILE).read_text())
    config["policy"]["activation"] = "gelu"
    (model / CONFIG_FILE).write_text(json.dumps(config))
    with pytest.raises(ActorFileError, match=r"config.json: policy.activation: must be one of \['relu'\], got 'gelu'"):
        load_actor(model)
    (model / CONFIG_FILE).write_text(json.dumps({**config, "policy": {**config["policy"], "activation": "relu", "extra": 1}}))
    with pytest.raises(ActorFileError, match=r"policy.extra: unknown key"):
        load_actor(model)
    truncated = save_policy(tmp_path / "truncated")
    _with_weights(truncated, (truncated / WEIGHTS_FILE).read_bytes()[:100])
    with pytest.raises(ActorFileError, match=r"not a weights file of plain arrays"):
        load_actor(truncated)
