"""pipeline.train.stacked: K TD3+BC runs in one process, against d3rlpy's TD3PlusBC as the reference.

Tiny networks (D2RL 2 x 16, batch norm and dropout 0.5 on, batch 32) on the
tiny augmented datasets of tests/_tracked.py, as tests/test_train.py uses.

The stated tolerance. In fp32 the stacked trainer takes, per run, the same
random streams and the same reductions as d3rlpy; its matmuls are
``torch.baddbmm`` where d3rlpy's are ``nn.Linear``. Where the BLAS gives
those two the same bits (``tests/_numerics.py``: MKL on the Intel
Xeon with AMX, measured), the stacked trainer matches d3rlpy bit for bit
and the tolerance is zero: any difference is a bug, not rounding. Where it
does not (an AMD EPYC Zen 4, measured: baddbmm and nn.Linear differ in the
last bit for the actor head's weight gradient), the largest deviation after 100 updates was 9.5e-7 absolute and
2e-6 relative over every weight, Adam moment and loss; the tolerance there
is ``rtol`` 1e-5 with ``atol`` 1e-6, about 5x the measured.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import d3rlpy
import numpy as np
import pytest
import torch
from _numerics import blas_matches_linear
from _tracked import write_tracked

from pipeline.core.config import ConfigError, from_mapping
from pipeline.core.workspace import Workspace
from pipeline.dataset.relabel import AugmentConfig, GoalDataset, read_dataset, run_augment
from pipeline.train.checkpoints import read_latest
from pipeline.train.config import RunExecution, TD3PlusBCHyperparams, TrainConfig
from pipeline.train.d3rlpy_backend import TrainResult, TransitionSampler, make_algo, observation_stats, train_policy
from pipeline.train.export import export_model, final_metrics
from pipeline.train.runs import RunSpec
from pipeline.train.stacked import (
    StackedConfig,
    StackedTD3PlusBC,
    bf16_supported,
    cpu_bf16_flags,
    export_run,
    import_run,
    init_trainer,
    resolve_precision,
    split_group,
    train_group,
)

TINY = TD3PlusBCHyperparams(n_steps=20, n_steps_per_epoch=5, checkpoint_every_steps=5, batch_size=32, hidden_units=16, n_layers=2)
D3RLPY_1_THREAD = RunExecution(backend="d3rlpy", precision="fp32", torch_threads=1, workers=1)  # the reference runs
FP32 = StackedConfig(precision="fp32", torch_threads=1)
# bf16 runs are independent of their group where the network is not tiny (pipeline.train.stacked.trainer's
# docstring): 64 units (whole bf16 vectors of batch-norm channels), batch 128 (every product of one
# member above PyTorch's 16^3 threshold for its oneDNN kernel). TINY's 16 units and batch 32 are not.
BF16_SAFE = TD3PlusBCHyperparams(
    n_steps=20, n_steps_per_epoch=5, checkpoint_every_steps=5, batch_size=128, hidden_units=64, n_layers=2
)


BIT_EXACT = blas_matches_linear(TINY.batch_size)
ATOL, RTOL = (0.0, 0.0) if BIT_EXACT else (1e-6, 1e-5)  # see the module docstring
ALPHAS = (2.5, 1.0, 3.0)


def _spec(k: int, alpha: float | None = None, ratio: int = 2) -> RunSpec:
    return RunSpec(run=f"r{k}", material="soft", ratio=ratio, alpha=ALPHAS[k] if alpha is None else alpha, seed=k, study="unit")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> list[GoalDataset]:
    """Two different tiny datasets (ratios 2 and 3 of the same tracked set): runs of a group differ in data too."""
    root = tmp_path_factory.mktemp("stacked")
    tracked = write_tracked(root / "tracked", n_episodes=6, test_ids=(5,))
    out = []
    for ratio in (2, 3):
        run_augment(tracked, root / f"soft-{ratio}", "soft", ratio, AugmentConfig(min_cut_frames=2))
        out.append(read_dataset(root / f"soft-{ratio}"))
    return out


def _modules(algo: d3rlpy.algos.TD3PlusBC) -> dict[str, torch.Tensor]:
    """Every tensor that defines a d3rlpy TD3+BC's state: four networks (with BN buffers) and both Adams."""
    m = algo.impl.modules
    out = {}
    for name in ("policy", "targ_policy", "q_funcs", "targ_q_funcs"):
        out.update({f"{name}.{k}": v for k, v in getattr(m, name).state_dict().items()})
    for name in ("actor_optim", "critic_optim"):
        for i, state in getattr(m, name).optim.state_dict()["state"].items():
            out.update({f"{name}.{i}.{k}": v for k, v in state.items()})
    return out


def _assert_same_algo(a: d3rlpy.algos.TD3PlusBC, b: d3rlpy.algos.TD3PlusBC, atol: float = ATOL) -> None:
    ta, tb = _modules(a), _modules(b)
    assert ta.keys() == tb.keys()
    for name, value in ta.items():
        torch.testing.assert_close(tb[name], value, rtol=RTOL if atol == ATOL else 0.0, atol=atol, msg=name)


@pytest.mark.parametrize("n_runs", [1, 3])
@pytest.mark.slow
def test_updates_match_d3rlpy_td3plusbc(datasets: list[GoalDataset], n_runs: int) -> None:
    """From the same initial weights and mini-batches, 1 and 100 stacked updates are d3rlpy's ``algo.update``s.

    Same dropout masks and target noise: run k's ``torch.Generator`` and, for
    d3rlpy (which draws from the global generator), ``torch.manual_seed`` get
    the same seed, and the stacked trainer draws run k's masks and noise in
    d3rlpy's order (target actor, noise, target critics, critics, actor)
    with the calls ``Dropout`` and ``torch.randn`` make. d3rlpy's run k
    trains its 100 steps in one go, so its global stream is run k's alone.
    """
    ws = Workspace()
    sampler = TransitionSampler(datasets[0], ws)
    mean, std = observation_stats(sampler.observations)
    specs = [_spec(k) for k in range(n_runs)]
    algos = []
    for spec in specs:
        d3rlpy.seed(spec.seed)
        algos.append(make_algo(TINY, spec, ws, mean, std))
    trainer = StackedTD3PlusBC(
        TINY, [s.fixed_alpha for s in specs], np.stack([mean] * n_runs), np.stack([std] * n_runs), ws, FP32
    )
    for k, algo in enumerate(algos):
        import_run(trainer, k, algo)
        trainer.generators[k].manual_seed(100 + k)
    _assert_same_algo(algos[0], export_run(trainer, 0, specs[0], ws))  # the import is exact
    rng = np.random.default_rng(0)
    batches = [[sampler.sample(TINY.batch_size, rng) for _ in specs] for _ in range(100)]
    stacked = np.stack([trainer.update(b).numpy() for b in batches[:1]])
    snapshot = [export_run(trainer, k, s, ws) for k, s in enumerate(specs)]
    stacked = np.concatenate([stacked, np.stack([trainer.update(b).numpy() for b in batches[1:]])])
    for k, algo in enumerate(algos):
        torch.manual_seed(100 + k)
        ref = np.full((100, 3), np.nan)
        for i, batch in enumerate(batches):
            loss = algo.update(batch[k])
            ref[i] = [loss["critic_loss"], loss.get("actor_loss", np.nan), loss.get("bc_loss", np.nan)]
            if i == 0:
                _assert_same_algo(algo, snapshot[k])  # after 1 update
        np.testing.assert_allclose(stacked[:, k], ref, rtol=RTOL, atol=ATOL)  # NaN where the actor waits
        _assert_same_algo(algo, export_run(trainer, k, specs[k], ws))  # after 100 updates
    assert not np.isnan(stacked[::2, :, 1]).any() and np.isnan(stacked[1::2, :, 1]).all()  # update_actor_interval 2


def test_stacked_run_is_the_d3rlpy_run_of_train_policy(datasets: list[GoalDataset], tmp_path: Path) -> None:
    """A group of one reproduces pipeline.train.d3rlpy_backend.train_policy: same init, sampler, random stream, bits."""
    ref = train_policy(datasets[0], TrainConfig(TINY, D3RLPY_1_THREAD), _spec(0), Workspace(), tmp_path / "ref")
    (got,) = train_group([datasets[0]], [_spec(0)], TINY, Workspace(), tmp_path / "stacked", FP32)
    _assert_same_algo(ref.algo, got.algo)
    assert [h["step"] for h in got.history] == [h["step"] for h in ref.history] == [5, 10, 15, 20]
    for name in ("critic_loss", "actor_loss", "bc_loss"):
        assert got.losses[name] == pytest.approx(ref.losses[name], rel=1e-6)


@pytest.mark.slow
def test_runs_in_a_group_are_the_runs_alone(datasets: list[GoalDataset], tmp_path: Path) -> None:
    """K = 3 (own datasets, alphas, seeds) vs each run alone: bit-identical; editing one run's alpha changes only it."""
    data = [datasets[0], datasets[1], datasets[0]]
    specs = [_spec(0), _spec(1, ratio=3), _spec(2)]
    group = train_group(data, specs, TINY, Workspace(), tmp_path / "group", FP32)
    for k, spec in enumerate(specs):
        (alone,) = train_group([data[k]], [spec], TINY, Workspace(), tmp_path / f"alone{k}", FP32)
        _assert_same_algo(alone.algo, group[k].algo)
        assert _losses(alone.history) == _losses(group[k].history)
    edited = [specs[0], _spec(1, alpha=1.7, ratio=3), specs[2]]
    again = train_group(data, edited, TINY, Workspace(), tmp_path / "edited", FP32)
    _assert_same_algo(group[0].algo, again[0].algo)
    _assert_same_algo(group[2].algo, again[2].algo)
    moved = group[1].algo.impl.modules.policy.state_dict()
    assert any(not torch.equal(v, moved[n]) for n, v in again[1].algo.impl.modules.policy.state_dict().items())


def _losses(history: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in h.items() if not k.startswith("time_")} for h in history]


class Crash(RuntimeError):
    pass


def _crash_at(step: int):  # noqa: ANN202
    def hook(s: int) -> None:
        if s == step:
            raise Crash("killed")

    return hook


def test_killed_group_resumes_to_the_uninterrupted_result(datasets: list[GoalDataset], tmp_path: Path) -> None:
    data, specs = [datasets[0], datasets[1]], [_spec(0), _spec(1, ratio=3)]
    reference = train_group(data, specs, TINY, Workspace(), tmp_path / "ref", FP32)
    ckpt = tmp_path / "ckpt"
    with pytest.raises(Crash):
        train_group(data, specs, TINY, Workspace(), ckpt, FP32, after_step=_crash_at(12))
    latest = read_latest(ckpt)
    assert latest is not None and latest["step"] == 10 and "fingerprint" in latest
    assert [p.name for p in ckpt.glob("step_*")] == ["step_000000010.pt"]
    torch.load(ckpt / latest["checkpoint"], weights_only=True)  # tensors and plain values only
    resumed = train_group(data, specs, TINY, Workspace(), ckpt, FP32)
    for ref, got in zip(reference, resumed, strict=True):
        assert got.resumed_from_step == 10 and got.total_steps == 20 and got.algo.grad_step == 20
        _assert_same_algo(ref.algo, got.algo)
        assert [h["step"] for h in got.history] == [5, 10, 15, 20]
        assert got.losses == ref.losses
    # Another group (here: another alpha) never resumes this checkpoint.
    with pytest.warns(UserWarning, match="another config"):
        other = train_group(data, [specs[0], _spec(1, alpha=2.0, ratio=3)], TINY, Workspace(), ckpt, FP32)
    assert other[0].resumed_from_step == 0


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_split_group_goes_on_as_the_whole_group(datasets: list[GoalDataset], tmp_path: Path, precision: str) -> None:
    """split_group hands a 3-run group on at step 10 as groups of (r0, r2) and (r1): each goes on from its
    folder to the whole group's bits, losses and history (what train.execution.workers: 2 does to an odd group)."""
    if precision == "bf16" and not bf16_supported("cpu"):
        pytest.skip("no bf16 on this CPU")
    options = StackedConfig(precision=precision, torch_threads=1)
    cfg = BF16_SAFE if precision == "bf16" else TINY
    data, specs = [datasets[0], datasets[1], datasets[0]], [_spec(0), _spec(1, ratio=3), _spec(2)]
    whole = train_group(data, specs, cfg, Workspace(), tmp_path / "whole", options)
    parts = [([0, 2], tmp_path / "a"), ([1], tmp_path / "b")]
    assert split_group(data, specs, cfg, Workspace(), tmp_path / "head", 10, parts, options) == 0
    assert read_latest(tmp_path / "head")["step"] == 10
    for runs, folder in parts:
        assert read_latest(folder)["step"] == 10
        got = train_group([data[k] for k in runs], [specs[k] for k in runs], cfg, Workspace(), folder, options)
        for k, result in zip(runs, got, strict=True):
            assert result.resumed_from_step == 10 and result.total_steps == 20
            _assert_same_algo(whole[k].algo, result.algo, atol=0.0)
            assert _losses(result.history) == _losses(whole[k].history) and result.losses == whole[k].losses
    # A rerun (a resumed stage) resumes the head at its step and leaves the parts that went on alone
    # (their last checkpoints, at step 15, are not replaced by the hand-over's at 10).
    assert split_group(data, specs, cfg, Workspace(), tmp_path / "head", 10, parts, options) == 10
    assert read_latest(tmp_path / "a")["step"] == read_latest(tmp_path / "b")["step"] == 15


def test_split_group_and_run_state_refuse_bad_requests(datasets: list[GoalDataset], tmp_path: Path) -> None:
    specs = [_spec(0), _spec(1)]
    with pytest.raises(ValueError, match="at_step=7 must be a multiple of n_steps_per_epoch=5"):
        split_group([datasets[0]] * 2, specs, TINY, Workspace(), tmp_path / "h", 7, [([0], tmp_path / "a")], FP32)
    with pytest.raises(ValueError, match="at_step=20 must be"):
        split_group([datasets[0]] * 2, specs, TINY, Workspace(), tmp_path / "h", 20, [([0], tmp_path / "a")], FP32)
    sampler = TransitionSampler(datasets[0], Workspace())
    mean, std = observation_stats(sampler.observations)
    trainer = StackedTD3PlusBC(TINY, [1.0, 2.0], np.stack([mean] * 2), np.stack([std] * 2), Workspace(), FP32)
    with pytest.raises(ValueError, match=r"runs \[2\] are not a non-empty subset of this group's 2"):
        trainer.run_state([2])


class _Payload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("damage", ["pickle", "truncated", "escape"])
def test_unusable_group_checkpoint_starts_over(datasets: list[GoalDataset], tmp_path: Path, damage: str) -> None:
    data, specs = [datasets[0]], [_spec(0)]
    ckpt = tmp_path / "ckpt"
    with pytest.raises(Crash):
        train_group(data, specs, TINY, Workspace(), ckpt, FP32, after_step=_crash_at(7))
    latest = read_latest(ckpt)
    path = ckpt / latest["checkpoint"]
    marker = tmp_path / "pwned"
    if damage == "pickle":
        torch.save({"x": _Payload(marker)}, path)
        match = "refusing to unpickle"
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:100])
        match = "unusable checkpoint"
    else:
        (ckpt / "latest.json").write_text(json.dumps({**latest, "checkpoint": "../x.pt"}))
        match = r"not a step_<n>\.pt file"
    with pytest.warns(UserWarning, match=match):
        (result,) = train_group(data, specs, TINY, Workspace(), ckpt, FP32)
    assert not marker.exists() and result.resumed_from_step == 0 and result.total_steps == TINY.n_steps
    (fresh,) = train_group(data, specs, TINY, Workspace(), tmp_path / "fresh", FP32)
    _assert_same_algo(fresh.algo, result.algo)


def test_export_writes_todays_model_folder(datasets: list[GoalDataset], tmp_path: Path) -> None:
    """Run k of a trained group: model.d3 reloads with d3rlpy, policy.pt maps (N, 78) -> (N, 6) = the stacked actor."""
    ws = Workspace()
    specs = [_spec(0), _spec(1, ratio=3)]
    samplers = [TransitionSampler(d, ws) for d in datasets]
    stats = [observation_stats(s.observations) for s in samplers]
    trainer = init_trainer(TINY, specs, ws, np.stack([m for m, _ in stats]), np.stack([s for _, s in stats]), FP32)
    rngs = [np.random.default_rng(s.seed) for s in specs]
    for _ in range(7):
        trainer.update([s.sample(TINY.batch_size, r) for s, r in zip(samplers, rngs, strict=True)])
    obs = np.stack([datasets[0].rows["observations"][:9], datasets[1].rows["observations"][:9]])
    obs[:, -2:] *= 40.0  # far outside the data: still inside the workspace
    expected = trainer.greedy_actions(obs)
    lo, hi = ws.action_bounds()
    for k, spec in enumerate(specs):
        algo = export_run(trainer, k, spec, ws)
        result = TrainResult(algo, 7, 0, {}, [{"step": 7, "critic_loss": 1.0}], 1.0, 1.0, samplers[k].n_clipped)
        out = tmp_path / spec.run
        export_model(out, result, {"run": spec.run}, final_metrics(result))
        policy = torch.jit.load(str(out / "policy.pt"))
        with torch.no_grad():
            act = policy(torch.from_numpy(obs[k].astype(np.float32))).numpy()
        assert act.shape == (9, 6)
        np.testing.assert_allclose(act, expected[k], rtol=RTOL, atol=1e-6 if BIT_EXACT else 1e-5)
        assert np.all(act >= lo - 1e-6) and np.all(act <= hi + 1e-6)
        loaded = d3rlpy.load_learnable(str(out / "model.d3"))
        np.testing.assert_allclose(loaded.predict(obs[k]), expected[k], rtol=RTOL, atol=1e-6 if BIT_EXACT else 1e-5)
        assert loaded.config.alpha == spec.alpha and algo.grad_step == 7  # (model.d3 does not store the step)
        _assert_same_algo(algo, loaded)  # networks, targets, BN statistics and Adam moments survive the file


@pytest.mark.skipif(not bf16_supported("cpu"), reason="this CPU has neither amx_bf16 nor avx512_bf16")
def test_bf16_group_trains_without_nan(datasets: list[GoalDataset], tmp_path: Path) -> None:
    cfg = dataclasses.replace(TINY, n_steps=40)
    bf16 = StackedConfig(precision="bf16", torch_threads=1)
    results = train_group(datasets, [_spec(0), _spec(1, ratio=3)], cfg, Workspace(), tmp_path / "ckpt", bf16)
    fp32 = train_group(datasets, [_spec(0), _spec(1, ratio=3)], cfg, Workspace(), tmp_path / "ckpt32", FP32)
    for r, ref in zip(results, fp32, strict=True):
        assert r.total_steps == 40 and all(np.isfinite(v) for v in r.losses.values())
        assert all(torch.isfinite(v).all() for v in _modules(r.algo).values())
        # Same init and data; bf16 rounding makes the runs drift apart, not diverge.
        assert r.losses["bc_loss"] == pytest.approx(ref.losses["bc_loss"], rel=0.5)
        assert np.isfinite(r.algo.predict(datasets[0].rows["observations"][:5])).all()


@pytest.mark.slow
def test_compiled_blocks_train_as_the_native_kernels(datasets: list[GoalDataset], tmp_path: Path) -> None:
    """``compile: true`` fuses ReLU, batch norm and dropout (torch.compile): the same runs, to rounding."""
    cfg = dataclasses.replace(TINY, n_steps=10)
    specs = [_spec(0), _spec(1, ratio=3)]
    compiled = StackedConfig(precision="fp32", torch_threads=1, compile=True)
    got = train_group(datasets, specs, cfg, Workspace(), tmp_path / "compiled", compiled)
    ref = train_group(datasets, specs, cfg, Workspace(), tmp_path / "eager", FP32)
    for g, r in zip(got, ref, strict=True):
        _assert_same_algo(r.algo, g.algo, atol=1e-4)
        assert not all(torch.equal(a, _modules(r.algo)[n]) for n, a in _modules(g.algo).items())  # really another path


def test_options_validate_and_resolve(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"train\.stacked\.precision"):
        from_mapping(StackedConfig, {"precision": "fp16"}, "train.stacked")
    with pytest.raises(ConfigError, match=r"train\.stacked\.device"):
        from_mapping(StackedConfig, {"device": "tpu"}, "train.stacked")
    with pytest.raises(ConfigError, match=r"train\.stacked\.torch_threads"):
        from_mapping(StackedConfig, {"torch_threads": -1}, "train.stacked")
    with pytest.raises(ConfigError, match=r"train\.stacked\.threads"):
        from_mapping(StackedConfig, {"threads": 2}, "train.stacked")
    info = tmp_path / "cpuinfo"
    info.write_text("processor : 0\nflags : fpu avx512f avx512_bf16 amx_tile amx_bf16\n")
    assert cpu_bf16_flags(info) == ("amx_bf16", "avx512_bf16")
    info.write_text("processor : 0\nflags : fpu avx2\n")
    assert cpu_bf16_flags(info) == () and cpu_bf16_flags(tmp_path / "missing") == ()
    assert resolve_precision(FP32) == "fp32"
    expected = "bf16" if bf16_supported("cpu") else "fp32"
    assert resolve_precision(StackedConfig(precision="auto")) == expected
    if not bf16_supported("cpu"):
        with pytest.raises(ConfigError, match=r"train\.stacked\.precision"):
            resolve_precision(StackedConfig(precision="bf16"))


def test_zero_threads_means_the_cores_this_process_is_given(monkeypatch: pytest.MonkeyPatch) -> None:
    """A cluster task's OMP_NUM_THREADS (its num_cpus) bounds torch_threads: 0 and the training workers."""
    import os

    from pipeline.train.stacked.options import available_cores, resolve_threads

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert resolve_threads(StackedConfig(torch_threads=0)) == 1 and available_cores() == 1
    assert resolve_threads(StackedConfig(torch_threads=3)) == 3
    for junk in ("", "0", "two"):
        monkeypatch.setenv("OMP_NUM_THREADS", junk)
        assert available_cores() == len(os.sched_getaffinity(0))
