"""The MLflow layer shared by every stage: one run per stage invocation.

Contract
--------
``stage_run(stage, experiment, run_name, params, tags, inputs)`` opens an
MLflow run in the experiment named after the study (one experiment per
study, created on first use) and yields a :class:`StageRun` with
``log_metrics``, ``log_params``, ``set_tags``, ``log_artifact``,
``log_dict`` and ``run_id``. On entry it records

* ``params`` flattened to dotted keys (``train.td3plusbc.batch_size``);
* tags ``stage``, ``study``, the git commit (``mlflow.source.git.commit``,
  ``git_commit``) and whether the working tree was dirty (``git_dirty``);
* under DVC, the tags of :func:`dvc_tags`: ``dvc.stage``, the stage with its
  ``@item`` (``train@soft-8``), and under ``dvc exp run`` the experiment's name
  (``dvc.exp_name``) and the commit it branched from (``dvc.exp_baseline_rev``),
  from the variables DVC sets for a stage's command;
* every path in ``inputs`` as an MLflow dataset input whose digest is the
  DVC md5 of that path from ``dvc.lock`` (when the lock lists it and its size
  still matches), else a content md5 computed here; the digest and where it
  came from are also tags (``input.<path>``, ``input_source.<path>``).

On exit the run is marked FINISHED, or FAILED (and the stage's exception
re-raised) when the body raised. A SIGKILLed stage cannot close its run, so
each run records its host and pid (tags ``host``, ``pid``), and the next start
of the same stage in the same experiment marks the RUNNING runs whose process
is gone as KILLED (tag ``error``: why).

Experiment (study) and run names end up in artifact paths: both must be
plain names (:func:`pipeline.train.runs.check_name`), or the stage stops with a
ConfigError naming the value before it opens anything. A training run is named
after its values (:func:`train_run_name`: ``soft-8x-a2p5-s0``), not after its
``experiments`` key, so that a ``dvc exp run -S experiments.<key>.alpha=2.0``
gives a run whose name says α 2.0; the key is its tag ``run_key``. Its start is
when its training started (``start_time_ms``), so its duration is the real one.

Logging must never make a stage fail (STYLE §5: side effects stay at the
edges). Every MLflow call is retried with exponential backoff, because two
DVC workers writing to one SQLite file get ``database is locked``; after the
last try it warns and carries on. If the run itself cannot be created the
yielded object is inert (``run_id`` is ``None``) and the stage still runs.

Store: ``MLFLOW_TRACKING_URI`` when set, else ``sqlite:///<repo>/mlflow.db``.
For a SQLite store, artifacts go to ``mlartifacts/<experiment>/`` next to
the database file (``<repo>/mlartifacts`` by default; both are git-ignored).
A missing database is created, with its folder.

Later additions to a run (evaluation adds RMSE metrics onto the train run)
go through :func:`open_run` or :func:`log_metrics_to_run`;
:func:`find_run_id` looks a run up by experiment and ``run_key`` tag (or run name).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import random
import re
import socket
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from pipeline.core.config import flatten
from pipeline.core.digests import input_digest
from pipeline.core.files import pid_alive
from pipeline.core.provenance import REPO_ROOT, git_commit, relative_path
from pipeline.train.runs import RunSpec, check_name

if TYPE_CHECKING:
    from mlflow import MlflowClient


T = TypeVar("T")


DB_NAME = "mlflow.db"


ARTIFACTS_DIR = "mlartifacts"


# MLflow's own limits (mlflow/utils/validation.py): batch sizes and the
# longest param value; the dataset digest column is 36 characters wide.
_MAX_PARAMS_PER_BATCH = 100


_MAX_METRICS_PER_BATCH = 1000


_MAX_PARAM_VALUE = 6000


_MAX_DIGEST = 36


_TRANSIENT = re.compile(r"locked|busy|timed? ?out|connection|temporarily|unable to open", re.IGNORECASE)


# MLflow error codes that no retry will fix (bad value, changed param).
_PERMANENT_CODES = {"INVALID_PARAMETER_VALUE", "RESOURCE_DOES_NOT_EXIST", "RESOURCE_ALREADY_EXISTS"}


class ExperimentWarning(UserWarning):
    """MLflow logging failed; the stage carried on without it."""


@dataclass(frozen=True)
class RetryPolicy:
    """How hard to try one MLflow call before warning and moving on."""

    attempts: int = 8
    base_delay_s: float = 0.25
    max_delay_s: float = 4.0

    def delays_s(self) -> Iterator[float]:
        for i in range(self.attempts - 1):
            # Full jitter so two workers that collided do not collide again.
            yield random.uniform(0.5, 1.0) * min(self.max_delay_s, self.base_delay_s * 2**i)


DEFAULT_RETRY = RetryPolicy()


def tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` if set, else the repository's SQLite file."""
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{REPO_ROOT / DB_NAME}"


def _sqlite_path(uri: str) -> Path | None:
    if not uri.startswith("sqlite:///"):
        return None
    rest = uri[len("sqlite:///") :].split("?", 1)[0]
    return None if rest in ("", ":memory:") else Path(rest)


def artifact_location(uri: str, experiment: str) -> str | None:
    """Artifact folder of a new experiment, or ``None`` to let the server decide."""
    db = _sqlite_path(uri)
    if db is None:
        return None
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", experiment) or "default"
    return (db.resolve().parent / ARTIFACTS_DIR / safe).as_uri()


def _is_permanent(exc: BaseException) -> bool:
    """An MLflow error no retry will fix (a bad value, a changed param)."""
    code = getattr(exc, "error_code", None)
    return code in _PERMANENT_CODES and not _TRANSIENT.search(str(exc))


def with_retry(
    fn: Callable[[], T],
    policy: RetryPolicy = DEFAULT_RETRY,
    permanent: Callable[[BaseException], bool] = _is_permanent,
) -> T:
    """Call ``fn``; retry failures with backoff unless ``permanent``; re-raise the last one."""
    delays = policy.delays_s()
    while True:
        try:
            return fn()
        except Exception as exc:
            if permanent(exc):
                raise
            delay = next(delays, None)
            if delay is None:
                raise
            time.sleep(delay)


def make_client(uri: str | None = None) -> MlflowClient:
    """An :class:`MlflowClient` on ``uri`` (default :func:`tracking_uri`)."""
    # The container has no network; MLflow 3 would otherwise try to send telemetry.
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    from mlflow import MlflowClient

    uri = uri or tracking_uri()
    db = _sqlite_path(uri)
    if db is None or uri in _INITIALISED:
        return MlflowClient(tracking_uri=uri)
    client = _initialise_sqlite(uri, db)
    _INITIALISED.add(uri)
    return client


_INITIALISED: set[str] = set()


def _initialise_sqlite(uri: str, db: Path) -> MlflowClient:
    """Open (creating/migrating) a SQLite store under an exclusive file lock.

    ``MlflowClient`` opens its store, and runs the schema migrations of a
    fresh file, in its constructor. Two workers doing that at once interleave
    the DDL and leave the schema half-migrated for good ("duplicate column
    name"), so the first open is serialised across processes. The lock file
    matches the ``mlflow.db-*`` pattern in ``.gitignore``.
    """
    from mlflow import MlflowClient

    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + "-init.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            return MlflowClient(tracking_uri=uri)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


# MLflow 3's UI opens an experiment without this tag on its GenAI onboarding page
# ("Send your first trace"); with it, on the runs table of a model-training experiment.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"


MODEL_TRAINING_KIND = "custom_model_development"


def get_or_create_experiment(client: MlflowClient, name: str, policy: RetryPolicy = DEFAULT_RETRY) -> str:
    """Experiment id of ``name``; created (race-safely) when missing."""

    def attempt() -> str:
        exp = client.get_experiment_by_name(name)
        if exp is not None:
            if exp.tags.get(EXPERIMENT_KIND_TAG) is None:
                client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING_KIND)
            return str(exp.experiment_id)
        try:
            return str(
                client.create_experiment(
                    name,
                    artifact_location=artifact_location(client.tracking_uri, name),
                    tags={EXPERIMENT_KIND_TAG: MODEL_TRAINING_KIND},
                )
            )
        except Exception:
            # Another worker created it between our lookup and create.
            exp = client.get_experiment_by_name(name)
            if exp is not None:
                return str(exp.experiment_id)
            raise

    # A fresh SQLite file is migrated on first use; two workers racing on it
    # can get "table already exists", which is not "locked" but clears on retry.
    def bad_name(exc: BaseException) -> bool:
        return getattr(exc, "error_code", None) == "INVALID_PARAMETER_VALUE" and not _TRANSIENT.search(str(exc))

    return with_retry(attempt, policy, permanent=bad_name)


def _param_value(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, list | dict) else str(value)
    return text[:_MAX_PARAM_VALUE]


def _metric_value(name: str, value: Any) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError):
        warnings.warn(f"metric {name!r}: not a number ({value!r}); skipped", ExperimentWarning, stacklevel=3)
        return None
    return out if math.isfinite(out) else float("nan")


def _batch_call(**batch: Any) -> Callable[[MlflowClient, str], Any]:
    def call(client: MlflowClient, run_id: str) -> Any:
        return client.log_batch(run_id, **batch)

    return call


class StageRun:
    """Handle on one MLflow run. Every method swallows (and warns about) MLflow errors.

    After three consecutive calls failed past all retries the handle stops
    trying, so a dead store costs a stage seconds, not minutes.
    """

    def __init__(self, client: MlflowClient | None, run_id: str | None, policy: RetryPolicy = DEFAULT_RETRY):
        self._client = client
        self.run_id = run_id
        self._policy = policy
        self._failures = 0

    @property
    def active(self) -> bool:
        """Whether calls still reach MLflow."""
        return self._client is not None and self.run_id is not None and self._failures < 3

    def _call(self, what: str, fn: Callable[[MlflowClient, str], Any]) -> bool:
        if not self.active:
            return False
        client, run_id = self._client, self.run_id
        assert client is not None and run_id is not None
        policy = self._policy if self._failures == 0 else RetryPolicy(attempts=1)
        try:
            with_retry(lambda: fn(client, run_id), policy)
        except Exception as exc:  # noqa: BLE001 - never fail the stage
            self._failures += 1
            warnings.warn(f"MLflow {what} failed for run {run_id}: {exc}", ExperimentWarning, stacklevel=3)
            return False
        self._failures = 0
        return True

    def log_metrics(self, metrics: Mapping[str, Any], step: int | None = None) -> bool:
        from mlflow.entities import Metric

        now_ms = int(time.time() * 1000)
        items = [(k, _metric_value(k, v)) for k, v in metrics.items()]
        batch = [Metric(k, v, now_ms, int(step or 0)) for k, v in items if v is not None]
        ok = True
        for i in range(0, len(batch), _MAX_METRICS_PER_BATCH):
            chunk = batch[i : i + _MAX_METRICS_PER_BATCH]
            ok &= self._call("log_metrics", _batch_call(metrics=chunk))
        return ok

    def log_params(self, params: Mapping[str, Any]) -> bool:
        """Log ``params`` flattened to dotted keys (nested mappings/dataclasses allowed)."""
        from mlflow.entities import Param

        flat = [Param(k, _param_value(v)) for k, v in flatten(dict(params)).items()]
        ok = True
        for i in range(0, len(flat), _MAX_PARAMS_PER_BATCH):
            chunk = flat[i : i + _MAX_PARAMS_PER_BATCH]
            ok &= self._call("log_params", _batch_call(params=chunk))
        return ok

    def set_tags(self, tags: Mapping[str, Any]) -> bool:
        from mlflow.entities import RunTag

        batch = [RunTag(str(k), _param_value(v)) for k, v in tags.items() if v is not None]
        return self._call("set_tags", _batch_call(tags=batch)) if batch else True

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> bool:
        """Copy a file (or a folder's files) into the run's artifacts."""
        path = Path(path)
        if path.is_dir():
            return self._call("log_artifacts", lambda c, r: c.log_artifacts(r, str(path), artifact_path))
        return self._call("log_artifact", lambda c, r: c.log_artifact(r, str(path), artifact_path))

    def log_dict(self, obj: Any, name: str) -> bool:
        """Store ``obj`` as a JSON/YAML artifact named ``name`` (by extension)."""
        return self._call("log_dict", lambda c, r: c.log_dict(r, obj, name))

    def log_inputs(self, inputs: Sequence[Path], context: str = "input") -> bool:
        """Record input datasets (name = repo-relative path, digest from DVC or content)."""
        from mlflow.entities import Dataset, DatasetInput, InputTag

        datasets, tags = [], {}
        for path in inputs:
            digest, source = input_digest(Path(path))
            rel = relative_path(Path(path))
            datasets.append(
                DatasetInput(
                    Dataset(
                        name=rel,
                        digest=digest.removesuffix(".dir")[:_MAX_DIGEST],
                        source_type="local",
                        source=json.dumps({"uri": Path(path).resolve().as_uri()}),
                    ),
                    tags=[InputTag("mlflow.data.context", context), InputTag("digest_source", source)],
                )
            )
            tags[f"input.{rel}"] = digest
            tags[f"input_source.{rel}"] = source
        ok = self._call("log_inputs", lambda c, r: c.log_inputs(r, datasets=datasets)) if datasets else True
        return self.set_tags(tags) and ok

    def terminate(self, status: str) -> bool:
        return self._call("set_terminated", lambda c, r: c.set_terminated(r, status))


def _start(
    experiment: str,
    run_name: str,
    tags: Mapping[str, Any],
    policy: RetryPolicy,
    run_id: str | None,
    start_time_ms: int | None = None,
) -> StageRun:
    try:
        client = make_client()
        if run_id is not None:
            try:
                with_retry(lambda: client.update_run(run_id, status="RUNNING"), policy)
                return StageRun(client, run_id, policy)
            except Exception as exc:  # noqa: BLE001 - e.g. the run lives in another store
                warnings.warn(
                    f"MLflow run {run_id} cannot be reopened ({exc}); starting a new run",
                    ExperimentWarning,
                    stacklevel=3,
                )
        exp_id = get_or_create_experiment(client, experiment, policy)
        close_stale_runs(client, exp_id, str(tags.get("stage", "")), policy)
        str_tags = {k: _param_value(v) for k, v in tags.items() if v is not None}
        run = with_retry(lambda: client.create_run(exp_id, start_time=start_time_ms, run_name=run_name, tags=str_tags), policy)
        return StageRun(client, run.info.run_id, policy)
    except Exception as exc:  # noqa: BLE001 - never fail the stage
        warnings.warn(
            f"MLflow unavailable ({tracking_uri()}): {exc}; stage {run_name!r} runs without tracking",
            ExperimentWarning,
            stacklevel=3,
        )
        return StageRun(None, None, policy)


def close_stale_runs(client: MlflowClient, experiment_id: str, stage: str, policy: RetryPolicy = DEFAULT_RETRY) -> list[str]:
    """Mark KILLED the RUNNING runs of ``stage`` started on this host by a process that is gone."""
    if not stage:
        return []
    host = socket.gethostname()
    runs = with_retry(
        lambda: client.search_runs(
            [experiment_id], filter_string=f"tags.stage = '{stage}' and attributes.status = 'RUNNING'", max_results=1000
        ),
        policy,
    )
    closed = []
    for r in runs:
        pid = r.data.tags.get("pid") or ""
        if r.data.tags.get("host") != host or not pid.isdigit() or pid_alive(int(pid)):
            continue
        run = StageRun(client, r.info.run_id, policy)
        run.set_tags({"error": f"stale: process {pid} on {host} ended without closing the run (killed?)"})
        if run.terminate("KILLED"):
            closed.append(r.info.run_id)
    return closed


# What DVC sets in a stage command's environment (dvc/env.py; dvc/stage/run.py for DVC_STAGE,
# dvc/repo/experiments/queue/base.py for the experiment's, workspace and queued runs alike), as tags.
DVC_ENV_TAGS = {
    "DVC_STAGE": "dvc.stage",  # the stage with its @item: train@soft-8
    "DVC_EXP_NAME": "dvc.exp_name",  # dvc exp run only
    "DVC_EXP_BASELINE_REV": "dvc.exp_baseline_rev",  # the commit the experiment branched from
}


RUN_KEY_TAG = "run_key"  # a training run's experiments key (its name comes from its values)


def dvc_tags() -> dict[str, str]:
    """The DVC stage and experiment of this process, from DVC's environment variables (none outside DVC)."""
    return {tag: os.environ[var] for var, tag in DVC_ENV_TAGS.items() if os.environ.get(var)}


def _value_text(value: float) -> str:
    # Plain names have no dots (pipeline.core.names): 2.5 -> 2p5, 3.0 -> 3p0, as params.yaml's keys.
    text = f"{float(value):g}"
    if "." not in text and "e" not in text:
        text += ".0"
    return text.replace(".", "p").replace("+", "")


def run_values_name(material: str, ratio: float, alpha: float, seed: int, strategy: str = "intra") -> str:
    """A run's MLflow name from its values, ``<material>-<ratio>x-a<alpha>-s<seed>``
    (``-<strategy>`` unless intra): ``soft-8x-a2p5-s0``."""
    ratio_text = f"{float(ratio):g}".replace(".", "p")
    suffix = "" if strategy == "intra" else f"-{strategy}"
    return f"{material}-{ratio_text}x-a{_value_text(alpha)}-s{seed}{suffix}"


def train_run_name(spec: RunSpec) -> str:
    """A training run's MLflow name from its values (:func:`run_values_name`); ``spec``'s α must be resolved."""
    return run_values_name(spec.material, spec.ratio, spec.fixed_alpha, spec.seed, spec.strategy)


def now_ms() -> int:
    """Wall-clock time as MLflow stores it (ms since the epoch)."""
    return int(time.time() * 1000)


RUN_TAGS_ENV = "PIPELINE_MLFLOW_TAGS"  # a JSON object of tags every stage run gets (a cluster task's node record)


def env_tags() -> dict[str, str]:
    """The tags of ``$PIPELINE_MLFLOW_TAGS`` (a JSON object; unset: none). Anything else is an error naming it."""
    text = os.environ.get(RUN_TAGS_ENV, "").strip()
    if not text:
        return {}
    try:
        tags = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"${RUN_TAGS_ENV}: not JSON ({exc})") from exc
    if not isinstance(tags, dict):
        raise ValueError(f"${RUN_TAGS_ENV}: must be a JSON object of tags, got {type(tags).__name__}")
    return {str(k): str(v) for k, v in tags.items()}


@contextmanager
def stage_run(
    stage: str,
    experiment: str,
    run_name: str,
    params: Mapping[str, Any],
    tags: Mapping[str, Any] | None = None,
    inputs: Sequence[Path] | None = None,
    run_id: str | None = None,
    policy: RetryPolicy = DEFAULT_RETRY,
    start_time_ms: int | None = None,
) -> Iterator[StageRun]:
    """Open (or, with ``run_id``, re-open) the MLflow run of one stage invocation.

    ``params`` may be nested; they are flattened. Pass the per-run values
    (``material``, ``ratio``, ``alpha``, ``seed``, ``strategy``) at the top
    level so runs can be filtered on them. Re-opening a run (a resumed
    training) re-logs only params that did not change; a changed one warns.
    Tags: the stage's own, plus DVC's stage and experiment (:func:`dvc_tags`) and those of
    ``$PIPELINE_MLFLOW_TAGS`` (:func:`env_tags`: a cluster task sets its node and experiment there).
    ``start_time_ms`` (:func:`now_ms`) dates a new run's start back to when its work began (a
    training run opened after training); default: now.
    """
    check_name(experiment, "MLflow experiment (study)")
    check_name(run_name, "MLflow run name")
    sha, dirty = git_commit()
    all_tags: dict[str, Any] = {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "stage": stage,
        "study": experiment,
        "mlflow.runName": run_name,
        "mlflow.source.name": f"stages.{stage}",
        "mlflow.source.type": "LOCAL",
        "mlflow.source.git.commit": sha,
        "git_commit": sha,
        "git_dirty": None if dirty is None else str(dirty).lower(),
        **dvc_tags(),
        **env_tags(),
        **(tags or {}),
    }
    run = _start(experiment, run_name, all_tags, policy, run_id, start_time_ms)
    if run_id is not None and run.run_id == run_id:
        run.set_tags(all_tags)
    run.log_params(params)
    if inputs:
        run.log_inputs(list(inputs))
    try:
        yield run
    except KeyboardInterrupt:
        run.terminate("KILLED")
        raise
    except BaseException as exc:
        run.set_tags({"error": f"{type(exc).__name__}: {exc}"[:_MAX_PARAM_VALUE]})
        run.terminate("FAILED")
        raise
    run.terminate("FINISHED")


@contextmanager
def open_run(run_id: str, policy: RetryPolicy = DEFAULT_RETRY) -> Iterator[StageRun]:
    """Log into an existing run (e.g. evaluation metrics onto a train run); status untouched."""
    try:
        client = make_client()
    except Exception as exc:  # noqa: BLE001 - never fail the stage
        warnings.warn(f"MLflow unavailable ({tracking_uri()}): {exc}", ExperimentWarning, stacklevel=3)
        client = None
    yield StageRun(client, run_id, policy)


def log_metrics_to_run(
    run_id: str, metrics: Mapping[str, Any], step: int | None = None, policy: RetryPolicy = DEFAULT_RETRY
) -> bool:
    """Add metrics to an existing run; ``False`` (and a warning) if that failed."""
    with open_run(run_id, policy) as run:
        return run.log_metrics(metrics, step=step)


def find_run_id(
    experiment: str,
    run_name: str,
    stage: str | None = None,
    policy: RetryPolicy = DEFAULT_RETRY,
    values_name: str | None = None,
) -> str | None:
    """Latest run of ``experiment`` whose ``run_key`` tag (a training run's experiments key), else
    whose name, is ``run_name`` (optionally of ``stage``), or ``None``.

    With ``values_name`` (the name a training run gets from its values, :func:`run_values_name`)
    the runs of that key trained at those values come first, and among them the one of this
    process's DVC experiment (``dvc.exp_name``): two experiments of one key at two α, trained at
    once on two nodes, each find their own."""
    try:
        client = make_client()
        exp = with_retry(lambda: client.get_experiment_by_name(experiment), policy)
        if exp is None:
            return None
        of_stage = f" and tags.stage = '{stage}'" if stage else ""

        def latest(filt: str) -> Callable[[], list[Any]]:
            order = ["attributes.start_time DESC"]
            return lambda: list(
                client.search_runs([exp.experiment_id], filter_string=filt + of_stage, order_by=order, max_results=1)
            )

        keyed = f"tags.{RUN_KEY_TAG} = '{run_name}'"
        filters = [keyed, f"attributes.run_name = '{run_name}'"]
        if values_name:
            exact = f"{keyed} and attributes.run_name = '{values_name}'"
            filters[:0] = [exact]
            exp_name = os.environ.get("DVC_EXP_NAME")
            if exp_name:
                filters[:0] = [f"{exact} and tags.`dvc.exp_name` = '{exp_name}'"]
        for filt in filters:
            runs = with_retry(latest(filt), policy)
            if runs:
                return str(runs[0].info.run_id)
    except Exception as exc:  # noqa: BLE001 - a failed lookup is a miss
        warnings.warn(f"MLflow run lookup failed: {exc}", ExperimentWarning, stacklevel=2)
    return None
