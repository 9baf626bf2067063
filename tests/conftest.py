"""Shared fixtures: a copy of the repository's ``params.yaml`` with overrides.

Tests that run a stage CLI get their own ``params.yaml`` in ``tmp_path`` and a
SQLite MLflow store there (``MLFLOW_TRACKING_URI``), so the repository's
``mlflow.db`` is never touched.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml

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
