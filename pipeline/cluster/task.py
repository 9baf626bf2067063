"""One experiment of a sweep, on whichever node runs it: clone, pull, ``dvc exp run``, push.

Contract
--------
:func:`run_experiment` (no Ray in here: :mod:`pipeline.cluster.driver` calls
it inside a Ray task) takes an :class:`ExperimentJob` and the
:class:`NodeInfo` of the node running it, and returns an
:class:`ExperimentResult`. Its steps, each announced through ``report``:

1. ``clone``: a fresh workspace ``<workdir>/<sweep>/<name>-<random>``
   (leftovers of an earlier attempt on this node are removed first):
   ``git clone --no-checkout`` of the git remote, the submitted commit
   checked out detached; the DVC remote added as ``sweep`` to
   ``.dvc/config.local`` (so nothing of it enters the experiment commit),
   and the node's shared cache folder if the sweep names one.
2. ``check``: if the git remote already holds this experiment's ref
   (:func:`pipeline.cluster.remotes.exp_ref`) and its ``params.yaml`` carries
   this sweep's id, an earlier attempt finished and pushed everything (the
   ref is pushed last, below): the result is ``done`` and nothing reruns.
   Another sweep's experiment of that name fails the job unless ``force``.
3. ``pull``: ``dvc pull --allow-missing``: every output the commit's
   ``dvc.lock`` names that the remote has. A missing one is reproduced by
   the next step. (``dvc exp run --pull --allow-missing`` is not used: it
   does not pull the outputs inside a folder dep, such as ``reports/eval/sim``
   of the report stage, which then runs on partial inputs.)
4. ``run``: ``dvc exp run --name <name> -S <overrides>`` plus the node
   record ``-S ++cluster.node_id=…`` (and ``node_ip``, ``sweep``,
   ``attempt``): a ``params.yaml`` section no stage lists, so it reruns
   nothing, travels in the experiment commit, and ``dvc exp show`` shows it
   (``params.yaml:cluster.node_id``). ``MLFLOW_TRACKING_URI`` and the rest
   of ``job.env`` are in the environment of every stage.
5. ``push``: ``dvc push`` of the workspace (= the experiment), then
   ``dvc status --cloud`` must list no output as new or missing, and only
   then ``dvc exp push --no-cache`` of the ref, which is checked to point
   at the new commit. So a ref in the git remote always has its data in the
   DVC remote, and an interrupted push leaves at most unreferenced objects.
6. ``mlflow``: every MLflow run a stage opened in step 4 carries the tags
   ``cluster.node_id``, ``cluster.node_ip``, ``cluster.host``,
   ``cluster.attempt``, ``cluster.sweep``, ``dvc.exp_name`` and
   ``dvc.baseline_rev`` from its start (``$PIPELINE_MLFLOW_TAGS``,
   :func:`pipeline.edges.mlflow_runs.env_tags`: no run id passes through a DVC
   output); once pushed, the runs with this attempt's tags get
   ``dvc.exp_rev`` (best effort: a failure is a warning in the log).

Failures: a failed ``dvc exp run`` (a stage's error) is a ``failed``
result, not retried: it would fail again. Clone, pull and push failures
(a remote unreachable, a full disk) raise :class:`TransientError`, which the
driver lets Ray retry; every attempt starts from a fresh workspace. The
workspace is removed at the end unless ``keep_workspace``; the log
(``<workdir>/<sweep>/logs/<name>.<attempt>.log``) stays.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import yaml

from pipeline.cluster.procs import CommandError, dvc_command, log_tail, run_captured, run_logged
from pipeline.cluster.remotes import DvcRemote, exp_ref, remote_refs
from pipeline.cluster.spec import ExperimentSpec, hydra_value
from pipeline.edges.mlflow_runs import RUN_TAGS_ENV

RECORD_SECTION = "cluster"  # params.yaml section of the node record
_OBJECT_NAME = re.compile(r"^[0-9a-f]{40}([0-9a-f]{24})?$")  # a SHA-1 or SHA-256 commit, as plan_sweep resolves it
DVC_REMOTE_NAME = "sweep"
DEFAULT_WORKDIR = Path(tempfile.gettempdir()) / "dlo-sweeps"


class TransientError(RuntimeError):
    """A step that may pass on another try or node (clone, pull, push); Ray retries it."""


@dataclass(frozen=True)
class NodeInfo:
    node_id: str
    node_ip: str
    host: str = field(default_factory=socket.gethostname)


@dataclass(frozen=True)
class ExperimentJob:
    """Everything a node needs to run one experiment of a sweep."""

    experiment: ExperimentSpec
    sweep_id: str
    commit: str  # the baseline: a commit the git remote has
    git_url: str
    dvc: DvcRemote
    env: dict[str, str] = field(default_factory=dict)  # MLFLOW_TRACKING_URI, MUJOCO_GL, ...
    workdir: str | None = None  # on the node; default <tmp>/dlo-sweeps
    cache_dir: str | None = None  # a DVC cache shared by the node's workspaces
    force: bool = False  # replace another sweep's experiment of the same name
    keep_workspace: bool = False


@dataclass(frozen=True)
class ExperimentResult:
    name: str
    state: str  # "done" | "failed"
    node: NodeInfo | None = None
    attempt: int = 0
    exp_rev: str | None = None
    wall_s: float = 0.0
    error: str | None = None
    log_tail: str = ""
    log_path: str | None = None
    reused: bool = False  # an earlier attempt had already pushed it


Report = Callable[[str], None]


def _env(job: ExperimentJob) -> dict[str, str]:
    env = {**os.environ, **job.env}
    # The stages size their thread pools and worker counts by OMP_NUM_THREADS when it is set
    # (pipeline.train.stacked.options.resolve_threads): the experiment's CPUs, not the node's cores.
    env.setdefault("OMP_NUM_THREADS", str(max(1, int(job.experiment.resources.num_cpus))))
    # `python` in dvc.yaml's commands must be the interpreter Ray runs (the node's venv).
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "/usr/bin:/bin")])
    # The experiment commit needs an author; a node without a git identity gets one.
    for key, fallback in (("name", "dlo sweep"), ("email", f"sweep@{socket.gethostname()}")):
        try:
            run_captured(["git", "config", "--get", "--", f"user.{key}"], env=env, timeout_s=30)
        except CommandError:
            for role in ("AUTHOR", "COMMITTER"):
                env.setdefault(f"GIT_{role}_{key.upper()}", fallback)
    return env


def record_overrides(job: ExperimentJob, node: NodeInfo, attempt: int) -> list[str]:
    """The ``-S`` strings that write the node record into the experiment's params.yaml."""
    values = {"node_id": node.node_id, "node_ip": node.node_ip, "sweep": job.sweep_id, "attempt": attempt}
    return [f"++{RECORD_SECTION}.{k}={hydra_value(v)}" for k, v in values.items()]


def _step(cmd: list[str], cwd: Path, env: Mapping[str, str], log: Path, what: str) -> None:
    if run_logged(cmd, cwd, env, log) != 0:
        raise TransientError(f"{what} failed:\n{log_tail(log)}")


def _fresh_workspace(job: ExperimentJob, attempt: int) -> tuple[Path, Path]:
    base = Path(job.workdir).expanduser() if job.workdir else DEFAULT_WORKDIR
    sweep_dir = base / job.sweep_id
    name = job.experiment.name
    for old in sweep_dir.glob(f"{name}-*"):
        shutil.rmtree(old, ignore_errors=True)  # an earlier attempt's, killed with its node
    workspace = sweep_dir / f"{name}-{uuid.uuid4().hex[:8]}"
    log = sweep_dir / "logs" / f"{name}.{attempt}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    log.unlink(missing_ok=True)
    return workspace, log


def _clone(job: ExperimentJob, workspace: Path, env: Mapping[str, str], log: Path) -> None:
    # `--` before every positional: a URL starting with `-` (refused when planned, and again in
    # run_experiment) would otherwise be an option such as --upload-pack=<command>.
    _step(
        ["git", "clone", "--quiet", "--no-checkout", "--", job.git_url, str(workspace)], workspace.parent, env, log, "git clone"
    )
    # checkout's `--` ends the revision (git 2.39's checkout takes no --end-of-options): the
    # commit is a hex object name, checked in run_experiment.
    _step(
        ["git", "checkout", "--quiet", "--detach", job.commit, "--"],
        workspace,
        env,
        log,
        f"git checkout {job.commit[:12]}",
    )
    dvc = job.dvc
    _step(
        dvc_command("remote", "add", "--local", "--force", "--default", "--", DVC_REMOTE_NAME, dvc.url),
        workspace,
        env,
        log,
        "dvc remote add",
    )
    for option, value in dvc.options.items():
        _step(
            dvc_command("remote", "modify", "--local", "--", DVC_REMOTE_NAME, option, value),
            workspace,
            env,
            log,
            "dvc remote modify",
        )
    if job.cache_dir:
        Path(job.cache_dir).expanduser().mkdir(parents=True, exist_ok=True)
        _step(dvc_command("cache", "dir", "--local", str(Path(job.cache_dir).expanduser())), workspace, env, log, "dvc cache dir")


def rev_parse(workspace: Path, ref: str, env: Mapping[str, str]) -> str:
    return run_captured(["git", "rev-parse", "--verify", "--end-of-options", ref], cwd=workspace, env=env).strip()


def pushed_by(workspace: Path, git_url: str, ref: str, env: Mapping[str, str]) -> str | None:
    """The sweep id recorded in the remote experiment ``ref``; ``""`` if it has none, ``None`` if there is no such ref."""
    try:
        if ref not in remote_refs(git_url, ref, cwd=workspace):
            return None
        run_captured(["git", "fetch", "--quiet", "--", git_url, f"+{ref}:{ref}"], cwd=workspace, env=env)
        shown = run_captured(["git", "show", "--end-of-options", f"{ref}:params.yaml", "--"], cwd=workspace, env=env)
        params = yaml.safe_load(shown) or {}
    except CommandError as exc:
        raise TransientError(f"git remote {git_url}: {exc}") from exc
    record = params.get(RECORD_SECTION) if isinstance(params, dict) else None
    return str(record.get("sweep", "")) if isinstance(record, dict) else ""


def cloud_gaps(workspace: Path, env: Mapping[str, str]) -> dict[str, str]:
    """Outputs of the workspace the DVC remote lacks (``dvc status --cloud``: new = only here, missing = nowhere)."""
    try:
        text = run_captured(dvc_command("status", "--cloud", "--remote", DVC_REMOTE_NAME, "--json"), cwd=workspace, env=env)
    except CommandError as exc:
        raise TransientError(f"dvc status --cloud: {exc}") from exc
    status = json.loads(text or "{}")
    return {path: state for path, state in status.items() if state in ("new", "missing")}


def _push(job: ExperimentJob, workspace: Path, env: Mapping[str, str], log: Path) -> str:
    """Data first, then the ref: the experiment's commit sha once the git remote points at it."""
    name = job.experiment.name
    ref = exp_ref(job.commit, name)
    try:
        rev = rev_parse(workspace, ref, env)
    except CommandError as exc:
        raise TransientError(f"dvc exp run left no experiment ref {ref}: {exc}") from exc
    _step(dvc_command("push", "--quiet", "--remote", DVC_REMOTE_NAME), workspace, env, log, "dvc push")
    gaps = cloud_gaps(workspace, env)
    if gaps:
        shown = ", ".join(f"{p} ({s})" for p, s in sorted(gaps.items())[:10])
        raise TransientError(f"the DVC remote still lacks {len(gaps)} output(s) after dvc push: {shown}; the ref is not pushed")
    force = ["--force"] if job.force else []
    _step(dvc_command("exp", "push", "--no-cache", *force, "--", job.git_url, name), workspace, env, log, "dvc exp push")
    # `dvc exp push` only warns (exit 0) when the remote ref has diverged: check what it points at.
    try:
        remote = remote_refs(job.git_url, ref, cwd=workspace).get(ref)
    except CommandError as exc:
        raise TransientError(f"git ls-remote after dvc exp push: {exc}") from exc
    if remote != rev:
        raise TransientError(f"the git remote's {ref} is {remote}, not the new {rev} (pushed by another sweep meanwhile?)")
    return rev


def node_tags(job: ExperimentJob, node: NodeInfo, attempt: int) -> dict[str, str]:
    """The MLflow tags of every stage run of this attempt (``$PIPELINE_MLFLOW_TAGS``, set at the run's start)."""
    return {
        "cluster.node_id": node.node_id,
        "cluster.node_ip": node.node_ip,
        "cluster.host": node.host,
        "cluster.attempt": str(attempt),
        "cluster.sweep": job.sweep_id,
        "dvc.exp_name": job.experiment.name,
        "dvc.baseline_rev": job.commit,
    }


def tag_exp_rev(log: Path, tags: Mapping[str, str], rev: str, tracking_uri: str | None) -> list[str]:
    """Add ``dvc.exp_rev`` (known once pushed) to the MLflow runs that carry this attempt's tags; their ids.

    Best effort: a failure is a warning in the log, never a failed experiment.
    """
    if not tracking_uri:
        return []
    from mlflow.entities import RunTag, ViewType

    from pipeline.edges import mlflow_runs

    keys = ("cluster.sweep", "dvc.exp_name", "cluster.attempt")
    where = " and ".join(f"tags.`{k}` = '{tags[k]}'" for k in keys)
    try:
        client = mlflow_runs.make_client(tracking_uri)
        ids = [e.experiment_id for e in mlflow_runs.with_retry(partial(client.search_experiments, view_type=ViewType.ALL))]
        runs = mlflow_runs.with_retry(partial(client.search_runs, ids, filter_string=where, max_results=10_000)) if ids else []
        for run in runs:
            mlflow_runs.with_retry(partial(client.log_batch, run.info.run_id, tags=[RunTag("dvc.exp_rev", rev)]))
    except Exception as exc:  # noqa: BLE001 - tagging never fails an experiment
        with open(log, "a") as fh:
            fh.write(f"warning: MLflow tag dvc.exp_rev not set: {exc}\n")
        return []
    return [r.info.run_id for r in runs]


def job_problem(job: ExperimentJob) -> str | None:
    """Why the node must not run ``job`` (a value git or DVC would read as an option), or None.

    plan_sweep already refuses these; a job built elsewhere is checked again here.
    """
    if not _OBJECT_NAME.match(job.commit):
        return f"commit {job.commit[:60]!r} is not a full hex object name"
    for what, url in (("git remote", job.git_url), ("DVC remote", job.dvc.url)):
        if url.lstrip().startswith("-"):
            return f"{what} URL {url[:60]!r} starts with '-', which git or DVC would read as an option"
    return None


def run_experiment(job: ExperimentJob, node: NodeInfo, attempt: int = 1, report: Report | None = None) -> ExperimentResult:
    """Run one experiment of a sweep in a fresh workspace on this node (see the module docstring)."""
    say = report or (lambda state: None)
    start = time.monotonic()
    name = job.experiment.name
    tags = node_tags(job, node, attempt)
    env = {**_env(job), RUN_TAGS_ENV: json.dumps(tags, sort_keys=True)}
    workspace, log = _fresh_workspace(job, attempt)

    def result(state: str, **kw: Any) -> ExperimentResult:
        return ExperimentResult(
            name, state, node, attempt, wall_s=time.monotonic() - start, log_tail=log_tail(log), log_path=str(log), **kw
        )

    try:
        problem = job_problem(job)
        if problem:
            return result("failed", error=problem)
        say("clone")
        workspace.parent.mkdir(parents=True, exist_ok=True)
        _clone(job, workspace, env, log)
        say("check")
        ref = exp_ref(job.commit, name)
        owner = pushed_by(workspace, job.git_url, ref, env)
        if owner == job.sweep_id:
            rev = rev_parse(workspace, ref, env)
            return result("done", exp_rev=rev, reused=True)
        if owner is not None and not job.force:
            return result(
                "failed",
                error=f"the git remote already has experiment {name!r} on {job.commit[:12]} (another sweep); --force replaces it",
            )
        say("pull")
        _step(dvc_command("pull", "--quiet", "--remote", DVC_REMOTE_NAME, "--allow-missing"), workspace, env, log, "dvc pull")
        say("run")
        sets = [a for o in (*job.experiment.overrides, *record_overrides(job, node, attempt)) for a in ("-S", o)]
        if run_logged(dvc_command("exp", "run", "--name", name, *sets), workspace, env, log) != 0:
            return result("failed", error="dvc exp run failed")
        say("push")
        rev = _push(job, workspace, env, log)
        say("mlflow")
        tag_exp_rev(log, tags, rev, job.env.get("MLFLOW_TRACKING_URI"))
        return result("done", exp_rev=rev)
    finally:
        if not job.keep_workspace:
            shutil.rmtree(workspace, ignore_errors=True)
