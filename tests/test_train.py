"""pipeline.train.d3rlpy_backend / stages.train: tiny-budget TD3+BC runs on a tiny augmented dataset."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import d3rlpy
import numpy as np
import pytest
import torch
from d3rlpy.dataset import MDPDataset
from torch import nn

from pipeline.core.config import ConfigError, from_mapping
from pipeline.core.workspace import Workspace
from pipeline.dataset.relabel import GoalDataset, read_dataset
from pipeline.edges.cli import run_stage
from pipeline.train.checkpoints import LATEST, read_latest
from pipeline.train.config import RunExecution, TD3PlusBCHyperparams, TrainConfig
from pipeline.train.d3rlpy_backend import TransitionSampler, train_policy
from pipeline.train.export import export_model, final_metrics, load_policy
from pipeline.train.networks import D2RLEncoder, D2RLEncoderFactory, D2RLEncoderWithAction, Dropout
from pipeline.train.runs import RunSpec
from stages import train as train_stage

REPO = Path(__file__).resolve().parents[1]
TINY = TrainConfig(
    td3plusbc=TD3PlusBCHyperparams(
        n_steps=20,
        n_steps_per_epoch=5,
        checkpoint_every_steps=5,
        batch_size=32,
        hidden_units=16,
        n_layers=2,
    ),
    execution=RunExecution(backend="d3rlpy", precision="fp32", torch_threads=1, workers=1),  # train_policy: d3rlpy
)
SPEC = RunSpec(run="tiny", material="soft", ratio=2, alpha=2.5, seed=0, strategy="intra", study="unit")


@pytest.fixture(scope="module")
def dataset(dataset_dir: Path) -> GoalDataset:
    return read_dataset(dataset_dir)


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def test_d2rl_feeds_the_input_to_every_hidden_layer() -> None:
    factory = D2RLEncoderFactory(hidden_units=8, n_layers=4, use_batch_norm=True, dropout_rate=0.5)
    actor = factory.create((78,))
    critic = factory.create_with_action((78,), 6)
    assert isinstance(actor, D2RLEncoder) and isinstance(critic, D2RLEncoderWithAction)
    assert [m.in_features for m in _linears(actor)] == [78, 86, 86, 86]
    assert [m.in_features for m in _linears(critic)] == [84, 92, 92, 92]
    assert sum(isinstance(m, nn.BatchNorm1d) for m in actor.modules()) == 4
    assert [m.p for m in actor.modules() if isinstance(m, Dropout)] == [0.5] * 4
    x = torch.randn(5, 78)
    assert actor(x).shape == (5, 8) and critic(x, torch.randn(5, 6)).shape == (5, 8)
    # The dense input really reaches the last layer: perturbing x changes it
    # even with the previous layer's output held fixed.
    actor.eval()
    trunk = actor.trunk
    h = trunk.blocks[2](torch.cat([trunk.blocks[1](torch.cat([trunk.blocks[0](x), x], 1)), x], 1))
    out_a = trunk.blocks[3](torch.cat([h, x], 1))
    out_b = trunk.blocks[3](torch.cat([h, x + 1.0], 1))
    assert not torch.allclose(out_a, out_b)


def test_dropout_keeps_half_and_rescales() -> None:
    torch.manual_seed(0)
    drop = Dropout(0.5)
    y = drop(torch.ones(200, 500))
    assert set(torch.unique(y).tolist()) == {0.0, 2.0}
    assert (y > 0).float().mean().item() == pytest.approx(0.5, abs=0.01)
    drop.eval()
    x = torch.randn(3, 4)
    assert torch.equal(drop(x), x)


@pytest.mark.slow
def test_paper_network_and_optimiser_in_d3rlpy(dataset: GoalDataset, tmp_path: Path) -> None:
    from pipeline.train.d3rlpy_backend import make_algo, observation_stats

    algo = make_algo(TD3PlusBCHyperparams(), SPEC, Workspace(), *observation_stats(dataset.rows["observations"]))
    cfg = algo.config
    assert (cfg.gamma, cfg.batch_size, cfg.alpha) == (0.95, 256, 2.5)
    assert cfg.actor_learning_rate == cfg.critic_learning_rate == 1e-4
    assert tuple(cfg.actor_optim_factory.betas) == (0.9, 0.999) and cfg.actor_optim_factory.eps == 1e-8
    policy = algo.impl.modules.policy
    assert [m.in_features for m in _linears(policy)] == [78, 334, 334, 334, 256]  # 4 x 256 + linear head
    q = algo.impl.modules.q_funcs[0]
    assert [m.in_features for m in _linears(q)] == [84, 340, 340, 340, 256]
    lo, hi = Workspace().action_bounds()
    np.testing.assert_allclose(cfg.action_scaler.minimum, lo)
    np.testing.assert_allclose(cfg.action_scaler.maximum, hi)


def test_sampler_matches_d3rlpy_transition_picker(dataset: GoalDataset) -> None:
    rows = dataset.rows
    mdp = MDPDataset(rows["observations"], rows["actions"], rows["rewards"][:, None], rows["terminals"])
    sampler = TransitionSampler(dataset, Workspace())
    assert mdp.transition_count == len(sampler)
    for i in range(0, len(sampler), 7):
        episode, t = mdp.buffer[i]
        ref = mdp.transition_picker(episode, t)
        got = sampler.batch(np.array([i]))
        np.testing.assert_allclose(got.observations[0], ref.observation)
        np.testing.assert_allclose(got.next_observations[0], ref.next_observation)
        np.testing.assert_allclose(got.actions[0], ref.action, atol=1e-7)
        assert got.rewards[0, 0] == pytest.approx(float(ref.reward[0]))
        assert got.terminals[0, 0] == ref.terminal


@pytest.mark.slow
def test_train_exports_a_torch_only_policy_within_bounds(dataset: GoalDataset, tmp_path: Path) -> None:
    result = train_policy(dataset, TINY, SPEC, Workspace(), tmp_path / "ckpt")
    assert result.total_steps == 20 and result.algo.grad_step == 20 and result.resumed_from_step == 0
    assert [h["step"] for h in result.history] == [5, 10, 15, 20]
    assert {"critic_loss", "actor_loss", "bc_loss"} <= set(result.losses)
    out = tmp_path / "model"
    export_model(out, result, {"run": "tiny"}, final_metrics(result))
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["total_steps"] == 20 and "critic_loss" in metrics["losses"]
    assert "wall_s" not in metrics and "steps_per_s" not in metrics  # a DVC output: no timings

    obs = dataset.rows["observations"][:9]
    expected = result.algo.predict(obs)
    # Far outside the data too: the tanh + min-max scaler keep poses inside W_k.
    extreme = (obs * 50.0).astype(np.float32)
    np.save(tmp_path / "obs.npy", np.concatenate([obs, extreme]))
    script = textwrap.dedent(
        f"""
        import sys, numpy as np, torch
        policy = torch.jit.load({str(out / "policy.pt")!r})
        with torch.no_grad():
            act = policy(torch.from_numpy(np.load({str(tmp_path / "obs.npy")!r})))
        assert "d3rlpy" not in sys.modules
        np.save({str(tmp_path / "act.npy")!r}, act.numpy())
        """
    )
    subprocess.run([sys.executable, "-c", script], check=True, timeout=120, cwd=tmp_path)
    act = np.load(tmp_path / "act.npy")
    assert act.shape == (18, 6)
    np.testing.assert_allclose(act[:9], expected, atol=1e-5)
    lo, hi = Workspace().action_bounds()
    assert np.all(act >= lo - 1e-6) and np.all(act <= hi + 1e-6)
    # The full model reloads with d3rlpy (D2RL type registered by pipeline.train.d3rlpy_backend).
    again = d3rlpy.load_learnable(str(out / "model.d3"))
    np.testing.assert_allclose(again.predict(obs), expected, atol=1e-6)
    assert load_policy(out / "policy.pt")(torch.from_numpy(obs)).shape == (9, 6)


class Crash(RuntimeError):
    pass


def test_injected_crash_resumes_from_last_checkpoint(dataset: GoalDataset, tmp_path: Path) -> None:
    reference = train_policy(dataset, TINY, SPEC, Workspace(), tmp_path / "ref")

    def crash_at_12(step: int) -> None:
        if step == 12:
            raise Crash("killed")

    ckpt = tmp_path / "ckpt"
    with pytest.raises(Crash):
        train_policy(dataset, TINY, SPEC, Workspace(), ckpt, after_step=crash_at_12)
    assert read_latest(ckpt)["step"] == 10
    resumed = train_policy(dataset, TINY, SPEC, Workspace(), ckpt)
    assert resumed.resumed_from_step == 10
    assert resumed.total_steps == 20 and resumed.algo.grad_step == 20
    # The loss history survives the crash: the same epochs as the uninterrupted run.
    assert [h["step"] for h in resumed.history] == [h["step"] for h in reference.history]
    # Same RNG streams, optimiser and BN state: identical to never crashing.
    ref_state = reference.algo.impl.modules.policy.state_dict()
    for name, value in resumed.algo.impl.modules.policy.state_dict().items():
        torch.testing.assert_close(value, ref_state[name], rtol=0, atol=0, msg=name)
    # A checkpoint from another config is not resumed.
    other = train_policy(
        dataset, dataclasses.replace(TINY, td3plusbc=dataclasses.replace(TINY.td3plusbc, gamma=0.9)), SPEC, Workspace(), ckpt
    )
    assert other.resumed_from_step == 0


class _Payload:
    """A pickle that runs a shell command when unpickled (what a hostile checkpoint carries)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (os.system, (f"touch {self.marker}",))


def _crashed_run(dataset: GoalDataset, ckpt: Path) -> dict:
    def crash_at_12(step: int) -> None:
        if step == 12:
            raise Crash("killed")

    with pytest.raises(Crash):
        train_policy(dataset, TINY, SPEC, Workspace(), ckpt, after_step=crash_at_12)
    latest = read_latest(ckpt)
    assert latest is not None and latest["step"] == 10
    return latest


def _assert_same_policy(a, b) -> None:  # noqa: ANN001
    ref = a.algo.impl.modules.policy.state_dict()
    for name, value in b.algo.impl.modules.policy.state_dict().items():
        torch.testing.assert_close(value, ref[name], rtol=0, atol=0, msg=name)


def test_planted_pickle_in_a_checkpoint_does_not_run(dataset: GoalDataset, tmp_path: Path) -> None:
    """Resuming loads weights only: a checkpoint whose pickle calls os.system is refused, unexecuted."""
    ckpt = tmp_path / "ckpt"
    latest = _crashed_run(dataset, ckpt)
    marker = tmp_path / "pwned"
    import pickle

    (ckpt / latest["checkpoint"]).write_bytes(pickle.dumps(_Payload(marker)))
    torch.save({"x": _Payload(marker)}, ckpt / "step_000000010.pt")  # the torch zip format too
    with pytest.warns(UserWarning, match=r"unusable checkpoint .*refusing to unpickle") as caught:
        result = train_policy(dataset, TINY, SPEC, Workspace(), ckpt)
    assert not marker.exists(), "the planted payload ran"
    assert len(caught) >= 1 and result.resumed_from_step == 0 and result.total_steps == TINY.td3plusbc.n_steps
    _assert_same_policy(train_policy(dataset, TINY, SPEC, Workspace(), tmp_path / "fresh"), result)


@pytest.mark.parametrize("name", ["../../evil.pt", "/tmp/evil.pt", "step_000000010.d3", None])
def test_latest_json_may_only_name_a_checkpoint_in_its_folder(dataset: GoalDataset, tmp_path: Path, name: str | None) -> None:
    ckpt = tmp_path / "ckpt"
    latest = _crashed_run(dataset, ckpt)
    (ckpt / "latest.json").write_text(json.dumps({**latest, "checkpoint": name}))
    with pytest.warns(UserWarning, match=r"not a step_<n>\.pt file in this folder"):
        result = train_policy(dataset, TINY, SPEC, Workspace(), ckpt)
    assert result.resumed_from_step == 0


@pytest.mark.parametrize("damage", ["random", "truncated", "empty"])
def test_corrupt_checkpoint_starts_over_with_a_warning(dataset: GoalDataset, tmp_path: Path, damage: str) -> None:
    """A half-written or random checkpoint never blocks a rerun: reported, then a fresh run."""
    ckpt = tmp_path / "ckpt"
    latest = _crashed_run(dataset, ckpt)
    path = ckpt / latest["checkpoint"]
    data = path.read_bytes()
    path.write_bytes({"random": os.urandom(len(data)), "truncated": data[: len(data) // 2], "empty": b""}[damage])
    with pytest.warns(UserWarning, match=r"unusable checkpoint"):
        result = train_policy(dataset, TINY, SPEC, Workspace(), ckpt)
    assert result.resumed_from_step == 0 and result.total_steps == TINY.td3plusbc.n_steps
    _assert_same_policy(train_policy(dataset, TINY, SPEC, Workspace(), tmp_path / "fresh"), result)
    (ckpt / "latest.json").write_text("[1, 2")  # and an unreadable latest.json
    with pytest.warns(UserWarning, match=r"unusable checkpoint \(latest\.json is not a JSON object\)"):
        assert train_policy(dataset, TINY, SPEC, Workspace(), ckpt).resumed_from_step == 0


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"train\.alpha"):
        from_mapping(RunSpec, {**SPEC.__dict__, "alpha": 0.0}, "train")
    with pytest.raises(ConfigError, match=r"train\.execution\.backend"):
        from_mapping(TrainConfig, {"execution": {"backend": "jax"}}, "train")
    with pytest.raises(ConfigError, match=r"train\.execution\.precision: 'bf16' needs train\.execution\.backend 'stacked'"):
        from_mapping(TrainConfig, {"execution": {"backend": "d3rlpy", "precision": "bf16"}}, "train")
    with pytest.raises(ConfigError, match=r"train\.run"):
        from_mapping(RunSpec, {**SPEC.__dict__, "run": ".."}, "train")
    with pytest.raises(ConfigError, match=r"train\.td3plusbc\.dropout"):
        from_mapping(TrainConfig, {"td3plusbc": {"dropout": 1.0}}, "train")
    with pytest.raises(ConfigError, match=r"train\.td3plusbc\.actor_lr: unknown key"):  # d3rlpy's name: actor_learning_rate
        from_mapping(TrainConfig, {"td3plusbc": {"actor_lr": 1e-3}}, "train")
    with pytest.raises(ConfigError, match=r"train\.n_steps: unknown key \(allowed: execution, td3plusbc\)"):
        from_mapping(TrainConfig, {"n_steps": 10}, "train")
    with pytest.raises(ConfigError, match=r"train\.execution\.workers: must be >= 1, got 0"):
        from_mapping(TrainConfig, {"execution": {"workers": 0}}, "train")
    with pytest.raises(ConfigError, match=r"train\.td3plusbc\.checkpoint_every_steps: must be a multiple of train\.td3plusbc\.n"):
        from_mapping(TrainConfig, {"td3plusbc": {"n_steps_per_epoch": 10, "checkpoint_every_steps": 15}}, "train")


PARAMS = """
materials: [soft, elastic]
train:
  td3plusbc:
    n_steps: {n_steps}
    n_steps_per_epoch: 50
    checkpoint_every_steps: 50
    batch_size: 32
    hidden_units: 16
    n_layers: 2
  execution:
    torch_threads: 1
    workers: 1
    backend: {backend}
    precision: fp32
experiments:
  soft-2-a2p5-s0: {{study: unit_train, material: soft, ratio: {ratio}, alpha: {alpha}, seed: 0, strategy: {strategy}}}
train_groups:
  soft-2: {{material: soft, ratio: 2}}
  soft-4: {{material: soft, ratio: 4}}
"""
RUN = "soft-2-a2p5-s0"


def _params(
    tmp_path: Path, n_steps: int, alpha: float | str = 2.5, strategy: str = "intra", backend: str = "d3rlpy", ratio: int = 2
) -> Path:
    params = tmp_path / "params.yaml"
    params.write_text(PARAMS.format(n_steps=n_steps, alpha=alpha, strategy=strategy, backend=backend, ratio=ratio))
    return params


def _argv(params: Path, dataset_dir: Path, out: Path, group: str = "soft-2") -> list[str]:
    return ["--params", str(params), "--group", group, "--dataset", str(dataset_dir), "--out", str(out)]


@pytest.mark.parametrize("backend", ["d3rlpy", "stacked"])
@pytest.mark.slow
def test_stage_sigkill_then_resume(dataset_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, backend: str) -> None:
    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    params = _params(tmp_path, 300, backend=backend)
    out = tmp_path / "models" / "soft-2"
    model = out / RUN
    checkpoints = out.with_name(f"{out.name}.checkpoints")
    # The fixed-alpha phase's checkpoints: one folder per run (d3rlpy), one for the group (stacked).
    phase = checkpoints / "fixed" / RUN if backend == "d3rlpy" else checkpoints / "fixed"
    env = {**os.environ, "PYTHONPATH": str(REPO), "MLFLOW_TRACKING_URI": store}
    proc = subprocess.Popen(
        [sys.executable, "-m", "stages.train", *_argv(params, dataset_dir, out)],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    latest = phase / LATEST
    deadline = time.monotonic() + 90
    while not latest.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
    killed = read_latest(phase)
    assert killed is not None and 50 <= killed["step"] < 300
    assert not (model / "policy.pt").exists()

    assert run_stage(train_stage.main, _argv(params, dataset_dir, out)) == 0
    metrics = json.loads((model / "metrics.json").read_text())
    config = json.loads((model / "config.json").read_text())
    assert metrics["total_steps"] == 300 and "resumed_from_step" not in metrics  # MLflow has it (below)
    assert config["run"]["alpha"] == 2.5 and config["train"]["n_steps"] == 300  # train: the learning config
    assert config["backend"] == backend and config["train_group"] == "soft-2" and "torch_threads" not in config["train"]
    leftovers = [p for p in checkpoints.rglob("*") if p.is_file()] if checkpoints.exists() else []
    assert not leftovers  # cleared after a finished run
    selection = json.loads((out / "selection.json").read_text())
    assert selection["group"] == "soft-2" and selection["alpha"] is None and selection["runs"] == []  # no select run

    from pipeline.edges.mlflow_runs import make_client

    client = make_client(store)
    assert "mlflow_run_id" not in config  # a DVC output: evaluations find the run by study and name
    from pipeline.edges.mlflow_runs import find_run_id

    run = client.get_run(find_run_id(config["run"]["study"], config["run"]["run"], stage="train"))
    assert run.info.status == "FINISHED"
    assert run.data.params["alpha"] == "2.5" and run.data.params["ratio"] == "2" and run.data.params["seed"] == "0"
    assert client.get_metric_history(run.info.run_id, "perf/resumed_from_step")[-1].value == killed["step"]
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "losses/critic_loss")]
    # The loss history survives the kill: every epoch once, those before it included.
    assert steps == list(range(50, 301, 50)) and killed["step"] + 50 in steps
    assert "final/critic_loss" in run.data.metrics
    # The killed attempt left no half-open MLflow run behind: the run opens when its policy is exported.
    study = client.get_experiment_by_name("unit_train")
    assert study is not None
    assert [r.info.status for r in client.search_runs([study.experiment_id])] == ["FINISHED"]


def test_stage_errors_name_key_or_file(
    dataset_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    out = tmp_path / "m"
    for alpha in (0, -1, "null", "best"):
        assert run_stage(train_stage.main, _argv(_params(tmp_path, 10, alpha=alpha), dataset_dir, out)) == 2
        assert f"experiments.{RUN}.alpha" in capsys.readouterr().err
    # A run that claims another relabelling strategy than its dataset was built with.
    assert run_stage(train_stage.main, _argv(_params(tmp_path, 10, strategy="mixed"), dataset_dir, out)) == 2
    err = capsys.readouterr().err
    assert f"experiments.{RUN}.strategy" in err and "'intra'" in err and "config.json" in err
    # A group whose dataset was built at another ratio than its runs'.
    assert run_stage(train_stage.main, _argv(_params(tmp_path, 10, ratio=4), dataset_dir, out, group="soft-4")) == 2
    err = capsys.readouterr().err
    assert f"experiments.{RUN}.ratio" in err and "config.json" in err
    params = _params(tmp_path, 10)
    assert run_stage(train_stage.main, _argv(params, dataset_dir, out, group="nope")) == 2
    assert "--group: 'nope' is not in train_groups" in capsys.readouterr().err
    # A listed group that no run trains on.
    assert run_stage(train_stage.main, _argv(params, dataset_dir, out, group="soft-4")) == 2
    assert "train_groups.soft-4" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run_stage(train_stage.main, _argv(params, empty, out)) == 2
    assert str(empty / "dataset.npz") in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    with np.load(dataset_dir / "dataset.npz") as npz:
        data = {k: npz[k] for k in npz.files}
    data["actions"] = data["actions"][:, :4]
    np.savez(bad / "dataset.npz", **data)
    assert run_stage(train_stage.main, _argv(params, bad, out)) == 2
    err = capsys.readouterr().err
    assert str(bad / "dataset.npz") in err and "actions" in err
    assert not out.exists()


def test_losses_csv_has_one_row_per_epoch() -> None:
    from pipeline.train.export import losses_csv

    text = losses_csv(
        [
            {"step": 20, "critic_loss": 2.0, "actor_loss": -1.0, "time_step": 0.1},
            {"step": 40, "critic_loss": 1.5, "actor_loss": -1.2},
        ]
    )
    lines = text.strip().splitlines()
    assert lines[0] == "step,actor_loss,critic_loss"
    assert lines[1:] == ["20,-1,2", "40,-1.2,1.5"]
