"""`dvc exp` on the tiny profile, as the README's sweep recipe: a queued α
experiment, run from the queue, is listed by `dvc exp show` with its own
Table I metrics. A copy of the session's reproduced tiny baseline
(tests/tiny_repo.py); its own module, so that it runs beside
test_pipeline_e2e.py on the other xdist worker."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from tests.tiny_repo import VENV_BIN, TinyBaseline, base_env, copy_repo, run

pytestmark = pytest.mark.slow

RUN = "soft-2x-a3p0-s0"  # the tiny profile's alpha-sweep run (alpha 3.0)


@pytest.fixture(scope="module")
def tiny_repo(tiny_baseline: TinyBaseline, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    root = copy_repo(tiny_baseline.root, tmp_path_factory.mktemp("exp") / "repo")
    return root, base_env(MLFLOW_TRACKING_URI=f"sqlite:///{root}/mlflow.db")


def _exp_rows(shown: list[dict]) -> list[dict]:
    """Flatten ``dvc exp show --json`` into one dict per experiment (baseline excluded)."""
    rows = []
    for baseline in shown:
        for group in baseline.get("experiments") or []:
            for rev in group.get("revs") or []:
                rows.append(rev)
    return rows


def test_a_queued_alpha_experiment_shows_its_own_metrics_in_dvc_exp_show(tiny_repo: tuple[Path, dict[str, str]]) -> None:
    """Queue an α value, run the queue, then `dvc exp show` lists it with its Table I metrics (cached
    outputs, read from the cache) and its run's RMSE, which is its own, not the workspace's (α 3.0)."""
    root, env = tiny_repo
    dvc = str(VENV_BIN / "dvc")
    workspace_rmse = json.loads((root / "reports/eval/sim" / f"{RUN}.json").read_text())["rmse_mean"]
    run([dvc, "exp", "run", "--queue", "-n", "alpha-2", "-S", f"experiments.{RUN}.alpha=2.0"], root, env)
    run([dvc, "exp", "run", "--run-all"], root, env, timeout=1200)  # as `dvc queue start`
    shown = json.loads(run([dvc, "exp", "show", "--json"], root, env).stdout)
    rows = {r["name"]: r for r in _exp_rows(shown) if r.get("name")}
    assert "alpha-2" in rows, f"experiments in dvc exp show: {sorted(rows)}"
    data = rows["alpha-2"]["data"]
    assert data["params"]["params.yaml"]["data"]["experiments"][RUN]["alpha"] == 2.0
    # The headline is the one metric: the columns `dvc exp show` has beside the params.
    assert set(data["metrics"]) == {"reports/headline.json"}, f"metrics: {sorted(data['metrics'])}"
    headline = data["metrics"]["reports/headline.json"]["data"]
    assert set(headline) == {"soft", "elastic"}, f"headline missing or an error: {rows['alpha-2'].get('error')}"
    # Its evaluation, a plain output now, read from the cache through the experiment's dvc.lock.
    lock = yaml.safe_load(run(["git", "show", f"{rows['alpha-2']['rev']}:dvc.lock"], root, env).stdout)
    (out,) = [o for o in lock["stages"][f"evaluate_sim@{RUN}"]["outs"] if o["path"] == f"reports/eval/sim/{RUN}.json"]
    cached = root / ".dvc/cache/files/md5" / out["md5"][:2] / out["md5"][2:]
    assert json.loads(cached.read_text())["rmse_mean"] != workspace_rmse
    _check_mlflow_run(root, rows["alpha-2"], run(["git", "rev-parse", "HEAD"], root, env).stdout.strip())


def _check_mlflow_run(root: Path, exp: dict, baseline_rev: str) -> None:
    """The experiment's training run of RUN: named after α 2.0, tagged with its key, the DVC experiment,
    the stage@item and the commit; it lasts at least its training's wall time."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    study = client.get_experiment_by_name("alpha_sweep")
    assert study is not None
    (train,) = client.search_runs([study.experiment_id], filter_string=f"tags.run_key = '{RUN}' and tags.stage = 'train'")
    tags = train.data.tags
    assert train.info.run_name == "soft-2x-a2p0-s0" and train.data.params["alpha"] == "2.0"
    assert tags["dvc.exp_name"] == exp["name"] == "alpha-2" and tags["dvc.exp_baseline_rev"] == baseline_rev
    assert tags["dvc.stage"] == "train@soft-2" and len(tags["git_commit"]) == 40 and tags.get("git_dirty") in ("true", "false")
    assert (train.info.end_time - train.info.start_time) / 1000 >= train.data.metrics["perf/wall_s"] - 0.01
    for experiment in client.search_experiments():
        if experiment.name != "Default":
            assert experiment.tags.get("mlflow.experimentKind") == "custom_model_development", experiment.name
