"""Shared fixtures, the test tiers and the order modules run in.

Tests that run a stage CLI get their own ``params.yaml`` in ``tmp_path`` and a
SQLite MLflow store there (``MLFLOW_TRACKING_URI``), so the repository's
``mlflow.db`` is never touched.

Tiers (``bash scripts/test.sh fast|all``, docs/benchmarks.md for their times):

* ``fast`` is ``-m "not slow"`` with :data:`FAST_TIER` set: stages are called
  in-process (``run_stage(main, argv)``), training runs tens of steps at most,
  and :func:`_fast_tier_guard` fails any test that starts a Python process (a
  stage subprocess, a ``multiprocessing`` worker, DVC) or renders a camera
  image: such a test is marked ``slow``.
* ``all`` runs everything, the tiny end-to-end ``dvc repro`` and the Ray
  cluster included.

Order (:func:`pytest_collection_modifyitems`, with ``--no-loadscope-reorder``):
the long modules first, while the tiny baseline builds in the background at a
higher priority than the workers; then the modules that copy the baseline; the
quick ones last, to fill the end, so that the two workers end together.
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

# Each typed section of params.yaml and its dataclass: check_params's one list (tests/test_defaults.py
# checks it is complete), re-exported for the tests.
from pipeline.tools.check_params import SECTIONS as SECTIONS
from tests._tracked import write_tracked
from tests.evalfixtures import write_goal_folder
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
def tracked(tmp_path: Path) -> Path:
    """A tracked goal folder for one material (tests/evalfixtures.py: training and test goals of known shapes).

    A module that needs other goals (its own split, broken files) defines its own ``tracked``."""
    return write_goal_folder(tmp_path / "soft" / "tracked")


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ratio-2 goal dataset of 6 tracked soft episodes (episode 5 held out), built once per module."""
    from pipeline.dataset.relabel import AugmentConfig, run_augment

    root = tmp_path_factory.mktemp("train")
    tracked = write_tracked(root / "tracked", n_episodes=6, test_ids=(5,))
    out = root / "datasets" / "soft-2"
    run_augment(tracked, out, "soft", 2, AugmentConfig(min_cut_frames=2))
    return out


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One MLflow SQLite store per module (each test uses its own experiment): creating and
    migrating a store costs seconds."""
    return tmp_path_factory.mktemp("store")


@pytest.fixture
def store(store_dir: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """The module's MLflow store, as this test's ``MLFLOW_TRACKING_URI``."""
    uri = f"sqlite:///{store_dir / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri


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

FAST_TIER = os.environ.get("PIPELINE_TEST_TIER") == "fast"

# The order modules are handed to the workers in (measured times: docs/benchmarks.md, "Test suite"):
# the long modules first, longest first, while the tiny baseline builds (6 to 8 min); then the
# modules that copy the baseline, longest first, which it is done by then (a worker that waited on
# it would leave a core idle); a module not listed runs after these, in file order, and fills the
# end. Measured on one machine: this order 13.7 min, the baseline modules right after the two
# longest ones 17.2 min (both workers waited on the build).
LONG_MODULES = (
    "test_train_group.py",
    "test_collect.py",
    "test_report.py",
    "test_ingest.py",
    "test_train.py",
    "test_track_stage.py",
    "test_stacked.py",
    "test_evaluate.py",
    "test_cli.py",
    "test_sim.py",
    "test_experiment.py",
    "test_minari.py",
    "test_presets.py",
    "test_offline_plots.py",
    "test_swap.py",
)
BASELINE_MODULES = ("test_cluster.py", "test_pipeline_e2e.py", "test_dvc_experiments.py")
WORKER_NICENESS = 5  # the workers' niceness while the baseline builds at the default (0)


def _module_rank(item: pytest.Item) -> tuple[int, int]:
    name = item.path.name
    for rank, modules in enumerate((LONG_MODULES, BASELINE_MODULES)):
        if name in modules:
            return rank, modules.index(name)
    return 2, 0


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    """The order above (a stable sort: each module's tests keep their file order)."""
    items.sort(key=_module_rank)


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
    _lower_worker_priority()


def _lower_worker_priority() -> None:
    """The workers yield the CPU to the baseline build (started before this, at the default niceness):
    it is the longest single job of the run and every baseline module waits on it. Each worker lowers
    only itself (a process cannot raise its priority back without privileges, so this lasts the run)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.nice(WORKER_NICENESS)


def pytest_configure(config: pytest.Config) -> None:
    """Workers other than the first lower their priority too (the first does so after it starts the
    build), when the run will build the baseline: known here only from the selected tier."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker and worker != "gw0" and not FAST_TIER and "not slow" not in (config.option.markexpr or ""):
        os.nice(WORKER_NICENESS)
    if worker:
        _one_torch_thread()


def _one_torch_thread() -> None:
    """An xdist worker computes on one thread: the workers (and the baseline build) are the
    parallelism. torch's default of one thread per core made each worker's parallel regions wait
    on a thread that another process had preempted: ``test_updates_match_d3rlpy_td3plusbc`` took
    41 to 61 s beside the build, against 3 to 7 s alone. A stage a test starts as a subprocess
    keeps torch's default (nothing is inherited), and an in-process training sets its own
    ``torch_threads`` as the stage would."""
    import torch

    torch.set_num_threads(1)


class FastTierViolation(RuntimeError):
    """A test of the fast tier started a Python process or rendered: mark it ``slow``."""


def _is_python_process(args: Any) -> bool:
    argv = [args] if isinstance(args, (str, os.PathLike)) else list(args or [])
    first = Path(str(argv[0])).name if argv else ""
    return first.startswith("python") or first in ("dvc", "mlflow", "ray") or str(argv[0]) == sys.executable


_GUARDED: list[bool] = []
_RUNNING: list[str] = ["(before the first test)"]  # then the node id of the test being set up, run or torn down


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Any:
    if FAST_TIER and not _GUARDED:  # at the first test of a process that runs tests (never xdist's controller)
        _install_fast_tier_guard()
        _GUARDED.append(True)
    _RUNNING.append(item.nodeid)
    try:
        return (yield)
    finally:
        _RUNNING.pop()


def _install_fast_tier_guard() -> None:
    """The fast tier's rule, from the first test on (module fixtures included): a Python subprocess,
    a ``multiprocessing`` process or a camera render raises :class:`FastTierViolation`."""
    import multiprocessing.process

    from pipeline.rig import sim

    popen_init = subprocess.Popen.__init__

    def popen(self: subprocess.Popen, args: Any, *a: Any, **k: Any) -> None:
        if _is_python_process(args):
            raise FastTierViolation(f"fast tier: {_RUNNING[-1]} starts {args!r}; mark it slow")
        popen_init(self, args, *a, **k)

    def start(self: multiprocessing.process.BaseProcess) -> None:
        raise FastTierViolation(f"fast tier: {_RUNNING[-1]} starts a process ({self.name}); mark it slow")

    def render(self: sim.RgbdRenderer, *a: Any, **k: Any) -> None:
        raise FastTierViolation(f"fast tier: {_RUNNING[-1]} renders a camera image; mark it slow")

    subprocess.Popen.__init__ = popen  # type: ignore[method-assign]
    multiprocessing.process.BaseProcess.start = start  # type: ignore[method-assign]
    sim.RgbdRenderer.__init__ = render  # type: ignore[method-assign]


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
