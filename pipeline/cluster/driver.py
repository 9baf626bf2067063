"""The sweep driver: plan on the submitting machine, run on a Ray cluster, collect here.

Contract
--------
* :func:`plan_sweep` (no Ray) turns :class:`SweepOptions` into a
  :class:`SweepPlan`: the experiments (:func:`pipeline.cluster.spec.expand_sweep`),
  the baseline commit, the remotes as the nodes see them, and the
  environment every node's stages get. It fails with a ConfigError, before
  anything is submitted, when the commit is not in the git remote, when
  ``MLFLOW_TRACKING_URI`` is unset (each node would log into its own
  throw-away store), or when an experiment of the same name on the same
  baseline already exists in the git remote or here (``force`` replaces it).
  Uncommitted changes are not part of a sweep: it runs the commit.
* :func:`run_sweep` connects to the Ray cluster at ``address`` with Ray's
  token authentication as the environment sets it (``RAY_AUTH_MODE=token``
  and ``RAY_AUTH_TOKEN_PATH``, as ``scripts/ray_local_cluster.sh start``
  prints them; :func:`token_problem` checks them first, so a missing,
  empty or others-readable token file is one line, not Ray's abort), submits one
  Ray task per experiment (:func:`pipeline.cluster.task.run_experiment` with
  the experiment's ``num_cpus``/``num_gpus``, ``max_retries`` for a lost
  node or worker, and ``retry_exceptions=[TransientError]`` for clone, pull
  and push failures), shows progress (:mod:`pipeline.cluster.board`) and
  returns one :class:`~pipeline.cluster.task.ExperimentResult` per
  experiment, in sweep order. A failed experiment, or one whose retries
  ran out, is a ``failed`` result with its error and log tail; the others
  run on.
* :func:`collect` runs ``dvc exp pull`` of the finished experiments in the
  submitting repository, with their data from the DVC remote, so that
  ``dvc exp show`` and ``dvc plots diff`` compare them here.
* :func:`summary_lines` is one line per experiment (then the log tail of a
  failed one, indented).

Ray is imported only inside :func:`run_sweep` and the task entry: the
``cluster`` extra (``pip install -e .[cluster]``) is needed to submit, not
to plan or test the rest.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from pipeline.cluster.board import ProgressBoard, ProgressView, Status
from pipeline.cluster.procs import CommandError, dvc_command, run_captured
from pipeline.cluster.remotes import (
    DvcRemote,
    check_commit_pushed,
    exp_ref,
    git,
    remote_refs,
    resolve_dvc_remote,
    resolve_git_remote,
)
from pipeline.cluster.spec import ExperimentSpec, expand_sweep, load_sweep_file, with_resources
from pipeline.cluster.task import ExperimentJob, ExperimentResult, NodeInfo, TransientError, run_experiment
from pipeline.core.config import ConfigError

FORWARDED_ENV = ("MLFLOW_TRACKING_URI", "MUJOCO_GL")  # from the submitting shell to every node's stages
POLL_S = 1.0
# What a client the cluster refused needs: the token file scripts/ray_local_cluster.sh writes (docs/cluster.md).
AUTH_HINT = (
    "export RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=<the cluster's token file> "
    "(scripts/ray_local_cluster.sh start prints it: <dir>/auth_token)"
)


@dataclass(frozen=True)
class SweepOptions:
    """What ``python -m pipeline.tools.sweep submit`` was asked (see its --help)."""

    address: str
    overrides: tuple[str, ...] = ()
    sweep_file: Path | None = None
    name: str | None = None
    git_remote: str = "origin"
    dvc_remote: str | None = None
    rev: str = "HEAD"
    env: dict[str, str] = field(default_factory=dict)
    workdir: str | None = None
    cache_dir: str | None = None
    max_retries: int | None = None
    num_cpus: float | None = None
    num_gpus: float | None = None
    force: bool = False
    keep_workspace: bool = False
    collect: bool = True


@dataclass(frozen=True)
class SweepPlan:
    repo: Path
    address: str
    sweep_id: str
    commit: str
    git_remote: str  # as given: what `dvc exp pull` is pointed at
    dvc: DvcRemote
    jobs: tuple[ExperimentJob, ...]
    max_retries: int
    collect: bool


def _node_env(options: SweepOptions, environ: Mapping[str, str]) -> dict[str, str]:
    env = {k: environ[k] for k in FORWARDED_ENV if environ.get(k)}
    env.update(options.env)
    if not env.get("MLFLOW_TRACKING_URI"):
        raise ConfigError(
            "MLFLOW_TRACKING_URI: not set; every node logs to the tracking server it names "
            "(bash scripts/mlflow_server.sh, then export MLFLOW_TRACKING_URI=http://<host>:<port>)"
        )
    return env


def _check_names_free(repo: Path, git_url: str, commit: str, specs: Sequence[ExperimentSpec]) -> None:
    wanted = {exp_ref(commit, s.name): s.name for s in specs}
    try:
        there = remote_refs(git_url, exp_ref(commit, "*"), cwd=repo)
    except CommandError as exc:
        raise ConfigError(f"--git-remote {git_url}: cannot list its experiments ({exc})") from None
    here = set(git(repo, "for-each-ref", "--format=%(refname)", "--", exp_ref(commit, "")).split())
    taken = sorted(name for ref, name in wanted.items() if ref in there or ref in here)
    if taken:
        raise ConfigError(
            f"experiment(s) {', '.join(taken)} already exist on {commit[:12]} (in the git remote or here); "
            "--name gives the sweep other names, --force replaces them"
        )


def plan_sweep(repo: Path, options: SweepOptions, environ: Mapping[str, str] | None = None) -> SweepPlan:
    """Everything checked and resolved before anything is submitted."""
    try:
        root = Path(git(repo, "rev-parse", "--show-toplevel"))
        commit = git(root, "rev-parse", "--verify", "--end-of-options", f"{options.rev}^{{commit}}")
    except CommandError as exc:
        raise ConfigError(f"{repo}: not a git repository with commit {options.rev!r} ({exc})") from None
    sweep = load_sweep_file(options.sweep_file) if options.sweep_file else None
    specs = expand_sweep(options.overrides, sweep, options.name, root=root)
    specs = with_resources(specs, options.num_cpus, options.num_gpus)
    max_retries = options.max_retries if options.max_retries is not None else (sweep.max_retries if sweep else 3)
    if max_retries < 0:
        raise ConfigError(f"--max-retries: must be >= 0, got {max_retries}")
    env = _node_env(options, os.environ if environ is None else environ)
    git_url = resolve_git_remote(root, options.git_remote)
    dvc = resolve_dvc_remote(root, options.dvc_remote)
    check_commit_pushed(root, git_url, commit)
    if not options.force:
        _check_names_free(root, git_url, commit, specs)
    sweep_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
    jobs = tuple(
        ExperimentJob(
            spec,
            sweep_id,
            commit,
            git_url,
            dvc,
            env=env,
            workdir=options.workdir,
            cache_dir=options.cache_dir,
            force=options.force,
            keep_workspace=options.keep_workspace,
        )
        for spec in specs
    )
    return SweepPlan(root, options.address, sweep_id, commit, options.git_remote, dvc, jobs, max_retries, options.collect)


def _node_entry(job: ExperimentJob, board: Any) -> ExperimentResult:
    """The Ray task: who and where am I, then :func:`run_experiment`."""
    import ray

    node = NodeInfo(ray.get_runtime_context().get_node_id(), ray.util.get_node_ip_address())
    name = job.experiment.name
    try:
        attempt = int(ray.get(board.start.remote(name, node.node_id), timeout=30))
    except Exception:  # noqa: BLE001 - the board is for show; the experiment runs without it
        attempt = 1

    def report(state: str) -> None:
        board.update.remote(name, state)  # fire and forget: a lost board only loses the display

    return run_experiment(job, node, attempt, report)


def _failure(name: str, exc: BaseException, status: Status | None) -> ExperimentResult:
    cause = getattr(exc, "cause", None) or exc
    node = NodeInfo(status.node_id, "") if status and status.node_id else None
    attempt = status.attempt if status else 0
    return ExperimentResult(name, "failed", node, attempt, error=f"{type(cause).__name__}: {cause}")


def token_problem(environ: Mapping[str, str]) -> str | None:
    """What is wrong with the Ray token the environment names, or None (also when token mode is off).

    Ray itself aborts the process on an unreadable or empty ``RAY_AUTH_TOKEN_PATH``;
    a token file others can read is refused as ssh refuses such a key.
    """
    if environ.get("RAY_AUTH_MODE", "").lower() != "token" or environ.get("RAY_AUTH_TOKEN"):
        return None
    given = environ.get("RAY_AUTH_TOKEN_PATH")
    path = Path(given).expanduser() if given else Path.home() / ".ray" / "auth_token"
    where = f"RAY_AUTH_TOKEN_PATH {path}" if given else f"Ray's default token file {path}"
    try:
        info = path.stat()
        empty = not path.read_text().strip()
    except OSError as exc:
        return f"RAY_AUTH_MODE=token: cannot read {where} ({exc.strerror})"
    if empty:
        return f"RAY_AUTH_MODE=token: {where} is empty"
    if info.st_mode & 0o077:
        return f"RAY_AUTH_MODE=token: {where} is readable by others (mode {info.st_mode & 0o777:o}); chmod 600 it"
    return None


def _refused_for_auth(exc: BaseException) -> bool:
    seen: BaseException | None = exc
    for _ in range(10):  # the cause chain ray.init builds: ConnectionError <- RuntimeError <- the RPC error
        if seen is None:
            return False
        if "InvalidAuthToken" in str(seen) or type(seen).__name__ == "AuthenticationError":
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _connect(address: str, environ: Mapping[str, str] | None = None) -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError("ray is not installed: pip install -e '.[cluster]' (or bash scripts/setup.sh)") from None
    env = os.environ if environ is None else environ
    problem = token_problem(env)
    if problem:
        raise ConfigError(problem)
    mode = env.get("RAY_AUTH_MODE", "disabled")
    try:
        ray.init(address=address, namespace="dlo-sweep", log_to_driver=False, logging_level=logging.WARNING)
    except (ConnectionError, ValueError, RuntimeError, ray.exceptions.AuthenticationError) as exc:
        if _refused_for_auth(exc):
            raise ConfigError(
                f"--address {address}: the Ray cluster refused this client: no token or the wrong one (RAY_AUTH_MODE={mode}); {AUTH_HINT}"
            ) from None
        raise ConfigError(f"--address {address}: no Ray cluster reachable there ({exc})") from None
    return ray


def run_sweep(plan: SweepPlan, out: TextIO | None = None, interactive: bool | None = None) -> list[ExperimentResult]:
    """Submit every experiment, wait with progress, return the results in sweep order."""
    ray = _connect(plan.address)
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    names = [job.experiment.name for job in plan.jobs]
    view = ProgressView(names, out, interactive)
    try:
        here = NodeAffinitySchedulingStrategy(node_id=ray.get_runtime_context().get_node_id(), soft=False)
        board = ray.remote(num_cpus=0, scheduling_strategy=here)(ProgressBoard).remote(names)
        task = ray.remote(_node_entry)
        pending: dict[Any, str] = {}
        for job in plan.jobs:
            res = job.experiment.resources
            ref = task.options(
                num_cpus=res.num_cpus,
                num_gpus=res.num_gpus,
                max_retries=plan.max_retries,
                retry_exceptions=[TransientError],
                name=f"sweep:{job.experiment.name}",
            ).remote(job, board)
            pending[ref] = job.experiment.name
        results: dict[str, ExperimentResult] = {}
        statuses: dict[str, Status] = {n: Status() for n in names}
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
                try:
                    statuses.update(ray.get(board.snapshot.remote(), timeout=10))
                except Exception:  # noqa: BLE001 - keep the last snapshot
                    pass
                for ref in ready:
                    name = pending.pop(ref)
                    try:
                        results[name] = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        results[name] = _failure(name, exc, statuses.get(name))
                for name, result in results.items():
                    node_id = result.node.node_id if result.node else statuses[name].node_id
                    statuses[name] = Status(result.state, node_id, result.attempt or statuses[name].attempt, time.time())
                view.show(statuses)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref)
            raise
        return [results[n] for n in names]
    finally:
        view.close()
        ray.shutdown()


def collect(plan: SweepPlan, results: Sequence[ExperimentResult]) -> str | None:
    """``dvc exp pull`` of the finished experiments into the submitting repo; a warning, or None."""
    names = [r.name for r in results if r.state == "done"]
    if not names:
        return None
    cache = ["--remote", plan.dvc.name] if plan.dvc.name else ["--no-cache"]
    try:
        run_captured(dvc_command("exp", "pull", "--force", *cache, "--", plan.git_remote, *names), cwd=plan.repo, timeout_s=3600)
    except CommandError as exc:
        return f"collect: {exc}"
    if plan.dvc.name is None:
        return (
            f"collect: the DVC remote {plan.dvc.url} is not configured here, so the experiments came without their data; "
            f"dvc remote add <name> {plan.dvc.url} && dvc exp pull -r <name> {plan.git_remote} {' '.join(names)}"
        )
    return None


def summary_lines(results: Sequence[ExperimentResult]) -> list[str]:
    width = max((len(r.name) for r in results), default=0)
    lines = []
    for r in results:
        node = f"node {r.node.node_id[:8]}" + (f" ({r.node.node_ip})" if r.node.node_ip else "") if r.node else "no node"
        rev = f"exp {r.exp_rev[:7]}" if r.exp_rev else "no exp"
        extra = ", pushed earlier" if r.reused else ""
        lines.append(f"{r.name.ljust(width)}  {r.state:6}  {node}  attempt {r.attempt}  {rev}  {r.wall_s:.0f} s{extra}")
        if r.state == "failed":
            lines.append(f"  error: {r.error}")
            lines += [f"  | {line}" for line in r.log_tail.splitlines()]
    return lines
