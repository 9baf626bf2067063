"""Shared fixtures: a copy of the repository's ``params.yaml`` with overrides.

Tests that run a stage CLI get their own ``params.yaml`` in ``tmp_path`` and a
SQLite MLflow store there (``MLFLOW_TRACKING_URI``), so the repository's
``mlflow.db`` is never touched.
"""

from __future__ import annotations

import copy
import os
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml
from filelock import FileLock

from tests.tiny_repo import TinyBaseline, build_tiny_baseline

REPO_ROOT = Path(__file__).resolve().parents[1]
PARAMS_FILE = REPO_ROOT / "params.yaml"


def override_params(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Deep copy of ``base`` with dotted keys set (``{"collect.n_episodes": 3}``)."""
    data = copy.deepcopy(dict(base))
    for dotted, value in overrides.items():
        *parents, leaf = dotted.split(".")
        node = data
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value
    return data


@pytest.fixture(scope="session")
def repo_params() -> dict[str, Any]:
    """The repository's params.yaml, parsed (do not mutate: use override_params)."""
    return yaml.safe_load(PARAMS_FILE.read_text())


@pytest.fixture(scope="session")
def write_params(repo_params: dict[str, Any]) -> Callable[..., Path]:
    """``write_params(folder, {"collect.n_episodes": 2})`` -> path of a params.yaml there."""

    def write(folder: Path, overrides: Mapping[str, Any] | None = None, name: str = "params.yaml") -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / name
        path.write_text(yaml.safe_dump(override_params(repo_params, overrides or {}), sort_keys=False))
        return path

    return write


@pytest.fixture
def stage_env(tmp_path: Path) -> dict[str, str]:
    """Environment for a stage subprocess: repo on PYTHONPATH, MLflow store in tmp_path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    env["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    env.setdefault("MUJOCO_GL", "osmesa")
    return env


# Modules scheduled first and last. The cluster test builds the session's tiny baseline at once
# (tests/tiny_repo.py) while the other worker runs the quick modules; the end-to-end test, which
# copies the same baseline, comes last, when the baseline is ready, instead of waiting on its lock.
FIRST, LAST = ("test_cluster",), ("test_pipeline_e2e",)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under xdist (``scripts/test.sh``: ``-n 2 --dist loadgroup``) a module's tests stay in one
    worker, so its module-scoped fixtures (a collection, a trained model) are built once; the
    modules are ordered as FIRST / LAST say (the scheduler hands them out in this order)."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__ if item.module else item.nodeid))

    def rank(item: pytest.Item) -> int:
        name = item.path.stem
        return 0 if name in FIRST else 2 if name in LAST else 1

    items.sort(key=rank)  # stable: the order inside each rank is pytest's


@pytest.fixture(scope="session")
def tiny_baseline(tmp_path_factory: pytest.TempPathFactory) -> TinyBaseline:
    """The tiny profile reproduced once per test run (tests/tiny_repo.py); copy it with ``copy_repo``.

    xdist workers share it: the first to ask builds it under a lock in the run's
    base temp folder, the others wait for it and read the result."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return build_tiny_baseline(tmp_path_factory.mktemp("tiny-baseline") / "repo")
    shared = tmp_path_factory.getbasetemp().parent / "tiny-baseline"
    shared.mkdir(exist_ok=True)
    done = shared / "output.txt"
    with FileLock(str(shared.parent / "tiny-baseline.lock")):
        if not done.exists():
            if (shared / "repo").exists():  # a build that failed in another worker: start again
                shutil.rmtree(shared / "repo")
            baseline = build_tiny_baseline(shared / "repo")
            done.write_text(baseline.output)
        return TinyBaseline(shared / "repo", done.read_text())
