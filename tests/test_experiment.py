"""pipeline.edges.mlflow_runs: runs land in a tmp SQLite store with params, tags,
inputs and metrics; MLflow failures never fail the stage; two processes can
log into one store at once."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import warnings
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from pipeline.core.digests import input_digest, tree_digest
from pipeline.edges import mlflow_runs
from pipeline.edges.mlflow_runs import ExperimentWarning, RetryPolicy, find_run_id, log_metrics_to_run, make_client, stage_run
from pipeline.train.runs import RunSpec

FAST = RetryPolicy(attempts=3, base_delay_s=0.01, max_delay_s=0.02)
REPO = Path(__file__).resolve().parents[1]


def _dataset(tmp_path: Path) -> Path:
    folder = tmp_path / "data"
    (folder / "meta").mkdir(parents=True)
    (folder / "episode_000000.parquet").write_bytes(b"abc")
    (folder / "meta" / "info.json").write_text('{"fps": 10}')
    return folder


@pytest.mark.slow
def test_environment_tags_reach_every_stage_run(store: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """$PIPELINE_MLFLOW_TAGS (a cluster task's node record) tags the run from its start; junk is a named error."""
    monkeypatch.setenv(mlflow_runs.RUN_TAGS_ENV, '{"cluster.node_id": "abc", "cluster.attempt": 2}')
    with stage_run("report", "env_tags", "r", params={}, tags={"own": "x"}) as run:
        pass
    tags = make_client().get_run(run.run_id).data.tags
    assert tags["cluster.node_id"] == "abc" and tags["cluster.attempt"] == "2" and tags["own"] == "x"
    for junk, what in (("{not json", "not JSON"), ("[1, 2]", "JSON object")):
        monkeypatch.setenv(mlflow_runs.RUN_TAGS_ENV, junk)
        with pytest.raises(ValueError, match=rf"PIPELINE_MLFLOW_TAGS: .*{what}"):
            mlflow_runs.env_tags()
    monkeypatch.setenv(mlflow_runs.RUN_TAGS_ENV, "")
    assert mlflow_runs.env_tags() == {}


def test_stage_run_records_params_tags_inputs_metrics(store: str, store_dir: Path, tmp_path: Path) -> None:
    data = _dataset(tmp_path)
    artifact = tmp_path / "stats.json"
    artifact.write_text('{"n": 1}')
    with stage_run(
        "augment",
        "aug_sweep",
        "soft-8",
        params={"material": "soft", "ratio": 8, "augment": {"strategy": "intra", "seed": 0}},
        tags={"extra": "yes"},
        inputs=[data],
    ) as run:
        assert run.run_id is not None
        run.log_metrics({"losses/critic": 1.5, "n": 3}, step=10)
        run.log_metrics({"losses/critic": 0.5}, step=20)
        run.log_artifact(artifact)
        run.log_dict({"a": 1}, "config.json")

    client = make_client()
    got = client.get_run(run.run_id)
    assert got.info.status == "FINISHED"
    assert got.info.run_name == "soft-8"
    assert got.data.params == {"material": "soft", "ratio": "8", "augment.strategy": "intra", "augment.seed": "0"}
    tags = got.data.tags
    assert tags["stage"] == "augment" and tags["study"] == "aug_sweep" and tags["extra"] == "yes"
    head = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert tags["mlflow.source.git.commit"] == head
    digest = tree_digest(data)
    assert tags[f"input.{data.resolve().as_posix()}"] == digest
    assert tags[f"input_source.{data.resolve().as_posix()}"] == "content"
    assert got.inputs.dataset_inputs[0].dataset.digest == digest
    history = client.get_metric_history(run.run_id, "losses/critic")
    assert [(m.step, m.value) for m in history] == [(10, 1.5), (20, 0.5)]
    # Artifacts live next to the store, under mlartifacts/<experiment>.
    art_dir = store_dir / "mlartifacts" / "aug_sweep" / run.run_id / "artifacts"
    assert (art_dir / "stats.json").read_text() == '{"n": 1}'
    assert (art_dir / "config.json").exists()


def test_later_metrics_onto_existing_run(store: str) -> None:
    with stage_run("train", "study_b", "run-a", params={"alpha": 2.5}) as run:
        pass
    assert find_run_id("study_b", "run-a", stage="train") == run.run_id
    assert find_run_id("study_b", "nope") is None
    assert log_metrics_to_run(run.run_id, {"eval/rmse_mean": 0.02})
    got = make_client().get_run(run.run_id)
    assert got.data.metrics["eval/rmse_mean"] == pytest.approx(0.02)
    assert got.info.status == "FINISHED"


def test_train_run_name_comes_from_the_values_not_the_key() -> None:
    """An `-S experiments.soft-2x-a2p5-s0.alpha=2.0` edit trains a run named after α 2.0 (a plain name: no dot)."""
    spec = RunSpec(run="soft-2x-a2p5-s0", material="soft", ratio=2, alpha=2.0, seed=0, study="aug_sweep")
    assert mlflow_runs.train_run_name(spec) == "soft-2x-a2p0-s0"
    odd = RunSpec(run="k", material="elastic", ratio=1.5, alpha=0.25, seed=3, strategy="mixed")
    assert mlflow_runs.train_run_name(odd) == "elastic-1p5x-a0p25-s3-mixed"
    assert mlflow_runs.train_run_name(replace(odd, alpha=1e-5, strategy="intra")) == "elastic-1p5x-a1e-05-s3"
    with pytest.raises(ValueError, match="must be resolved"):
        mlflow_runs.train_run_name(replace(spec, alpha="select"))


def test_dvc_stage_and_experiment_tags_a_dated_start_and_the_key_lookup(store: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Under `dvc exp run` (DVC's variables) a run is tagged with the stage@item, the experiment and its
    baseline commit; a training run starts when its training began; find_run_id finds it by its key."""
    monkeypatch.setenv("DVC_STAGE", "train@soft-2")
    monkeypatch.setenv("DVC_EXP_NAME", "alpha-2")
    monkeypatch.setenv("DVC_EXP_BASELINE_REV", "f" * 40)
    started_ms = mlflow_runs.now_ms() - 5000  # training took 5 s before the run was opened
    tags = {mlflow_runs.RUN_KEY_TAG: "soft-2x-a2p5-s0"}
    with stage_run("train", "dvc_tags", "soft-2x-a2p0-s0", params={}, tags=tags, start_time_ms=started_ms) as run:
        pass
    got = make_client().get_run(run.run_id)
    assert got.data.tags["dvc.stage"] == "train@soft-2" and got.data.tags["stage"] == "train"
    assert got.data.tags["dvc.exp_name"] == "alpha-2" and got.data.tags["dvc.exp_baseline_rev"] == "f" * 40
    assert got.info.start_time == started_ms and got.info.end_time - got.info.start_time >= 5000
    assert find_run_id("dvc_tags", "soft-2x-a2p5-s0", stage="train") == run.run_id  # by the key tag
    assert find_run_id("dvc_tags", "soft-2x-a2p0-s0", stage="train") == run.run_id  # by the name
    for var in mlflow_runs.DVC_ENV_TAGS:
        monkeypatch.delenv(var)
    assert mlflow_runs.dvc_tags() == {}  # outside DVC: no such tags


def test_an_evaluation_finds_the_training_run_of_its_values_and_its_experiment(
    store: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two DVC experiments of one key at two alphas, trained at once on two nodes: the later-started
    run is not the evaluation's unless it has the evaluated model's values and its experiment."""
    key = "soft-2x-a3p0-s0"
    ids = {}
    for exp, alpha_name, offset_ms in (("exp-a", "soft-2x-a3p5-s0", 0), ("exp-b", "soft-2x-a4p0-s0", 1000)):
        monkeypatch.setenv("DVC_EXP_NAME", exp)
        start = mlflow_runs.now_ms() - 10_000 + offset_ms
        with stage_run("train", "two_nodes", alpha_name, {}, tags={mlflow_runs.RUN_KEY_TAG: key}, start_time_ms=start) as r:
            ids[exp] = r.run_id
    # A rerun of exp-a at exp-b's alpha (a retried attempt): same values, another experiment, started last.
    monkeypatch.setenv("DVC_EXP_NAME", "exp-c")
    with stage_run("train", "two_nodes", "soft-2x-a4p0-s0", {}, tags={mlflow_runs.RUN_KEY_TAG: key}) as r:
        ids["exp-c"] = r.run_id
    monkeypatch.setenv("DVC_EXP_NAME", "exp-a")
    assert find_run_id("two_nodes", key, stage="train", values_name="soft-2x-a3p5-s0") == ids["exp-a"]
    monkeypatch.setenv("DVC_EXP_NAME", "exp-b")
    assert find_run_id("two_nodes", key, stage="train", values_name="soft-2x-a4p0-s0") == ids["exp-b"]
    monkeypatch.delenv("DVC_EXP_NAME")
    # Outside an experiment: the latest run of those values; without values: the latest of the key.
    assert find_run_id("two_nodes", key, stage="train", values_name="soft-2x-a4p0-s0") == ids["exp-c"]
    assert find_run_id("two_nodes", key, stage="train", values_name="soft-2x-a3p5-s0") == ids["exp-a"]
    assert find_run_id("two_nodes", key, stage="train") == ids["exp-c"]


def test_body_error_marks_run_failed_and_propagates(store: str) -> None:
    with pytest.raises(RuntimeError, match="boom"), stage_run("train", "study_c", "r", params={}) as run:
        raise RuntimeError("boom")
    got = make_client().get_run(run.run_id)
    assert got.info.status == "FAILED"
    assert "boom" in got.data.tags["error"]


def test_unusable_store_warns_and_stage_continues(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    # The store's folder would have to be created below a regular file.
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{blocker / 'sub' / 'mlflow.db'}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with stage_run("train", "s", "r", params={"a": 1}, policy=FAST) as run:
            assert run.run_id is None and not run.active
            assert run.log_metrics({"x": 1.0}) is False
            body_ran = True
    assert body_ran
    assert any(issubclass(w.category, ExperimentWarning) for w in caught)


def test_locked_database_is_retried(store: str, monkeypatch: pytest.MonkeyPatch) -> None:
    with stage_run("train", "study_d", "r", params={}, policy=FAST) as run:
        client = run._client
        assert client is not None
        real = client.log_batch
        calls = {"n": 0}

        def flaky(*args: object, **kwargs: object) -> object:
            calls["n"] += 1
            if calls["n"] <= 2:
                raise RuntimeError("(sqlite3.OperationalError) database is locked")
            return real(*args, **kwargs)

        monkeypatch.setattr(client, "log_batch", flaky)
        with warnings.catch_warnings():
            warnings.simplefilter("error", ExperimentWarning)
            assert run.log_metrics({"x": 2.0}, step=1)
        assert calls["n"] == 3
        # Past all retries: a warning, not an exception.
        calls["n"] = -100
        with pytest.warns(ExperimentWarning, match="locked"):
            assert run.log_metrics({"x": 3.0}) is False
    assert make_client().get_run(run.run_id).data.metrics["x"] == 2.0


def test_dvc_lock_digest_preferred_when_current(tmp_path: Path) -> None:
    data = _dataset(tmp_path)
    size = sum(p.stat().st_size for p in data.rglob("*") if p.is_file())
    lock = {
        "schema": "2.0",
        "stages": {
            "track@soft": {
                "cmd": "x",
                "outs": [
                    {
                        "path": "data",
                        "hash": "md5",
                        "md5": "0123456789abcdef0123456789abcdef.dir",
                        "size": size,
                        "nfiles": 2,
                    }
                ],
            }
        },
    }
    (tmp_path / "dvc.lock").write_text(yaml.safe_dump(lock))
    assert input_digest(data, root=tmp_path) == ("0123456789abcdef0123456789abcdef.dir", "dvc.lock")
    # The data changed since DVC recorded it: the lock is stale, hash content.
    (data / "episode_000001.parquet").write_bytes(b"more")
    digest, source = input_digest(data, root=tmp_path)
    assert source == "content" and digest == tree_digest(data)
    # The lock is parsed once per version of the file: a rewritten lock (a stage that ran since) is read again.
    size = sum(p.stat().st_size for p in data.rglob("*") if p.is_file())
    lock["stages"]["track@soft"]["outs"][0].update(md5="fedcba9876543210fedcba9876543210.dir", size=size, nfiles=3)
    (tmp_path / "dvc.lock").write_text(yaml.safe_dump(lock))
    assert input_digest(data, root=tmp_path) == ("fedcba9876543210fedcba9876543210.dir", "dvc.lock")


_WORKER = textwrap.dedent(
    """
    import sys, warnings
    from pipeline.edges.mlflow_runs import ExperimentWarning, stage_run
    warnings.simplefilter("error", ExperimentWarning)  # a swallowed MLflow failure fails this worker
    name = sys.argv[1]
    with stage_run("train", "concurrent", name, params={"worker": name, "material": "soft"}) as run:
        for step in range(30):
            run.log_metrics({"loss": float(step)}, step=step)
    print(run.run_id)
    """
)


@pytest.mark.slow
def test_two_processes_log_to_one_store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A fresh store: both workers also race to create and migrate it.
    store = f"sqlite:///{tmp_path / 'fresh' / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    env = {"MLFLOW_TRACKING_URI": store, "PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _WORKER, f"w{i}"],
            env=env,
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (_out, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-2000:]
    run_ids = [out.strip().splitlines()[-1] for out, _ in outs]
    client = make_client()
    for rid in run_ids:
        run = client.get_run(rid)
        assert run.info.status == "FINISHED"
        assert len(client.get_metric_history(rid, "loss")) == 30
    assert len(set(run_ids)) == 2


def test_reopen_run_continues_it_or_starts_a_new_one(store: str) -> None:
    with stage_run("train", "study_e", "r", params={"alpha": 2.5}) as first:
        first.log_metrics({"loss": 1.0}, step=1)
    with stage_run("train", "study_e", "r", params={"alpha": 2.5}, run_id=first.run_id) as again:
        again.log_metrics({"loss": 0.5}, step=2)
    assert again.run_id == first.run_id
    client = make_client()
    assert [m.step for m in client.get_metric_history(first.run_id, "loss")] == [1, 2]
    assert client.get_run(first.run_id).info.status == "FINISHED"
    with pytest.warns(ExperimentWarning, match="cannot be reopened"):
        with stage_run("train", "study_e", "r", params={}, run_id="0" * 32, policy=FAST) as fresh:
            pass
    assert fresh.run_id not in (None, first.run_id, "0" * 32)


@pytest.mark.slow
def test_sigkilled_stage_run_is_marked_killed_on_next_start(store: str, tmp_path: Path) -> None:
    """A SIGKILLed stage cannot close its MLflow run; the next start of that stage does,
    and leaves a RUNNING run of a live process alone."""
    script = textwrap.dedent(
        """
        import sys, time
        from pipeline.edges.mlflow_runs import stage_run
        with stage_run("track", "stale_runs", sys.argv[1], {"n": 1}) as run:
            print(run.run_id, flush=True)
            time.sleep(600)
        """
    )
    env = {"MLFLOW_TRACKING_URI": store, "PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    procs = [
        subprocess.Popen([sys.executable, "-c", script, name], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
        for name in ("killed", "alive")
    ]
    try:
        ids = [p.stdout.readline().strip() for p in procs]  # type: ignore[union-attr]
        assert all(ids), "child did not open its run"
        procs[0].kill()
        procs[0].wait(timeout=30)
        client = make_client()
        assert client.get_run(ids[0]).info.status == "RUNNING"  # nobody closed it
        with stage_run("track", "stale_runs", "next", {"n": 2}):
            pass
        killed, alive = (client.get_run(i) for i in ids)
        assert killed.info.status == "KILLED" and "ended without closing the run" in killed.data.tags["error"]
        assert alive.info.status == "RUNNING"
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=30)


@pytest.mark.parametrize(
    ("study", "run_name", "key"),
    [("..", "r", "MLflow experiment"), ("ok", "../../x", "MLflow run name"), ("a/b", "r", "MLflow experiment")],
)
def test_names_that_would_escape_the_artifact_folder_are_refused(
    store: str, store_dir: Path, study: str, run_name: str, key: str
) -> None:
    from pipeline.core.config import ConfigError

    before = set(store_dir.parent.iterdir())
    with pytest.raises(ConfigError, match=rf"^{key}.*must be a plain name"):
        with stage_run("train", study, run_name, {}):
            raise AssertionError("the body must not run")
    assert set(store_dir.parent.iterdir()) == before
