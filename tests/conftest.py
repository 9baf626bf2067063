"""Shared fixtures: a copy of the repository's ``params.yaml`` with overrides.

Tests that run a stage CLI get their own ``params.yaml`` in ``tmp_path`` and a
SQLite MLflow store there (``MLFLOW_TRACKING_URI``), so the repository's
``mlflow.db`` is never touched.
"""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.tiny_repo import TinyBaseline, shared_baseline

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


def shared_baseline_dir(config: pytest.Config) -> Path:
    """Where this run's tiny baseline is built: one folder for all xdist workers of the run."""
    base = config._tmp_path_factory.getbasetemp()  # noqa: SLF001 - the session's TempPathFactory
    return (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "tiny-baseline"


_BUILDER: list[subprocess.Popen] = []


def pytest_collection_finish(session: pytest.Session) -> None:
    """Start building the tiny baseline in the background as soon as one selected test needs it
    (in one process: the first xdist worker, or the only one), so it is ready, or nearly, when
    the end-to-end and cluster tests start, while the workers run the quick modules."""
    if os.environ.get("PYTEST_XDIST_WORKER", "gw0") != "gw0" or session.config.option.collectonly:
        return
    if not any("tiny_baseline" in getattr(item, "fixturenames", ()) for item in session.items):
        return
    shared = shared_baseline_dir(session.config)
    shared.parent.mkdir(parents=True, exist_ok=True)
    log = open(shared.parent / "tiny-baseline.log", "w")  # noqa: SIM115 - the child's, closed with it
    _BUILDER.append(
        subprocess.Popen(
            [sys.executable, "-m", "tests.tiny_repo", str(shared)],
            cwd=REPO_ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
    )


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """A finished worker lets the build finish (another worker may still wait for it); an
    interrupted or stopped (-x) session ends it."""
    for proc in _BUILDER:
        if proc.poll() is not None:
            continue
        if exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.TESTS_FAILED) and not (session.shouldstop or session.shouldfail):
            proc.wait()
        else:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture(scope="session")
def tiny_baseline(request: pytest.FixtureRequest) -> TinyBaseline:
    """The tiny profile reproduced once per test run (tests/tiny_repo.py); copy it with ``copy_repo``.

    Built once per run, under a lock, in a folder all xdist workers share: by the background
    build :func:`pytest_collection_finish` starts, or by the first test to ask if that failed."""
    return shared_baseline(shared_baseline_dir(request.config))
