"""`dvc exp` on the tiny profile, as the README's sweep recipe: a queued α
experiment, run from the queue, is listed by `dvc exp show` with its own
Table I metrics. A copy of the session's reproduced tiny baseline
(tests/tiny_repo.py); its own module, so that it runs beside
test_pipeline_e2e.py on the other xdist worker."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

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
    table = data["metrics"]["reports/table1.json"]["data"]
    assert set(table) == {"soft", "elastic"}, f"reports/table1.json missing or an error: {rows['alpha-2'].get('error')}"
    assert data["metrics"][f"reports/eval/sim/{RUN}.json"]["data"]["rmse_mean"] != workspace_rmse
