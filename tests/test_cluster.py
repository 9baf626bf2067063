"""Sweeps on a Ray cluster (issue 14), for real: two raylets on loopback, a bare
git remote, a local DVC remote and an MLflow server, all started here and all
stopped at the end, even when a test fails.

The cluster tests (slow) share one tiny-profile baseline: a copy of the
session's reproduced one (tests/tiny_repo.py, which test_pipeline_e2e.py
copies too), pushed, and one 2-experiment sweep: one experiment starts on
each node; the worker node's raylet is SIGKILLed under its experiment and a
replacement node joins. The sweep must finish with one experiment per node
(the head's, and the retried one on the replacement), both back in
`dvc exp show` and MLflow, nothing half-pushed; a rerun of a pushed
experiment does nothing. (That a sweep's metrics equal a local
`dvc exp run`'s is checked on the default profile by
benchmarks/cluster_vs_local.sh: docs/cluster.md.)

Loopback is 127.0.0.2: Ray rewrites a literal 127.0.0.1 to the machine's
routable address (see scripts/ray_local_cluster.sh), and this machine's
tests send nothing off loopback. Ray's servers still listen on every
interface, so the cluster runs with Ray's token authentication (one token per
cluster, issue 28): the `cluster` fixture (Ray alone, no baseline) gives the
tests its token, and a test shows that a client without it runs nothing.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest

from pipeline.cluster.board import ProgressBoard, ProgressView
from pipeline.cluster.remotes import DvcRemote, exp_ref
from pipeline.cluster.spec import SweepEntry, SweepFile, expand_sweep, load_sweep_file
from pipeline.cluster.task import ExperimentJob, NodeInfo, run_experiment
from pipeline.cluster.watchdog import alive, group_alive, process_start_ticks
from pipeline.core.config import ConfigError
from tests.tiny_repo import TinyBaseline, base_env, copy_repo, sweep_repo

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
LOOPBACK = "127.0.0.2"
# The tiny profile's alpha_sweep run on soft: a candidate of train@soft-2's alpha selection,
# next to soft-2x-a2p5-s0 (alpha 2.5); Table I's soft RL is the runs at the alpha chosen.
RUN = "soft-2x-a3p0-s0"
OTHER_ALPHA = 2.5  # soft-2x-a2p5-s0's
ALPHA = f"experiments.{RUN}.alpha"
TIMING = re.compile(r"wall|^fps")  # metric keys that measure time, not results
RAYLET_OFFSETS = (1, 21, 41)  # node-manager ports from the base port: head, worker, its replacement (slot 2)


# --------------------------------------------------------------------------- sweep spec (fast)


def test_minus_s_sweeps_expand_like_dvc_queue() -> None:
    specs = expand_sweep([f"{ALPHA}=2.5,3.5", "train.td3plusbc.n_steps=20"])
    assert [s.name for s in specs] == [f"{RUN}-alpha2p5", f"{RUN}-alpha3p5"]
    assert specs[1].overrides == (f"{ALPHA}=3.5", "train.td3plusbc.n_steps=20")
    assert specs[0].resources.num_cpus == 1 and specs[0].resources.num_gpus == 0


def test_sweep_file_grid_entries_and_resources(tmp_path: Path) -> None:
    path = tmp_path / "sweep.yaml"
    path.write_text(
        "name: al\nresources: {num_cpus: 2}\nset: {train.td3plusbc.n_steps: 100}\n"
        f"grid: {{{ALPHA}: [1.0, 2.0]}}\n"
        "experiments:\n  - {name: gpu, set: {train.execution.device: 'cuda:0'}, resources: {num_cpus: 4, num_gpus: 1}}\n"
        "  - {set: {augment.strategy: inter}}\n"
    )
    specs = {s.name: s for s in expand_sweep([], load_sweep_file(path))}
    assert set(specs) == {f"gpu-{RUN}-alpha1p0", f"gpu-{RUN}-alpha2p0", f"al-{RUN}-alpha1p0", f"al-{RUN}-alpha2p0"}
    gpu = specs[f"gpu-{RUN}-alpha2p0"]
    assert gpu.overrides == ("train.td3plusbc.n_steps=100", f"{ALPHA}=2.0", "train.execution.device='cuda:0'")
    assert (gpu.resources.num_cpus, gpu.resources.num_gpus) == (4.0, 1.0)
    assert specs[f"al-{RUN}-alpha1p0"].resources.num_cpus == 2.0


def test_bad_sweeps_are_named_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("resources: {num_cpu: 1}\n")
    with pytest.raises(ConfigError, match=r"resources\.num_cpu: unknown key"):
        load_sweep_file(bad)
    with pytest.raises(ConfigError, match="-S"):
        expand_sweep(["train.td3plusbc.n_steps=[1"])
    twins = SweepFile(experiments=(SweepEntry(name="a"), SweepEntry(name="a")))
    with pytest.raises(ConfigError, match="'a' is given to two experiments"):
        expand_sweep([], twins)


def test_progress_lines_off_a_terminal(tmp_path: Path) -> None:
    board = ProgressBoard(["a", "b"])
    assert board.start("a", "ff" * 28) == 1 and board.start("a", "ee" * 28) == 2
    board.update("a", "run")
    out = tmp_path / "out.txt"
    with open(out, "w") as fh:
        view = ProgressView(["a", "b"], fh, interactive=False)
        view.show(board.snapshot())
        view.show(board.snapshot())  # no change, no line
    assert out.read_text().splitlines() == ["sweep: a: run on node eeeeeeee (attempt 2)", "sweep: b: queued"]


def test_token_problems_are_one_line_before_ray_sees_them(tmp_path: Path) -> None:
    """Ray aborts the process on an unreadable or empty RAY_AUTH_TOKEN_PATH; the driver says what is wrong."""
    from pipeline.cluster.driver import token_problem

    token = tmp_path / "auth_token"
    on = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token)}
    assert token_problem({}) is None and token_problem({"RAY_AUTH_MODE": "disabled"}) is None
    assert token_problem(on) == f"RAY_AUTH_MODE=token: cannot read RAY_AUTH_TOKEN_PATH {token} (No such file or directory)"
    token.write_text("\n")
    token.chmod(0o600)
    assert token_problem(on) == f"RAY_AUTH_MODE=token: RAY_AUTH_TOKEN_PATH {token} is empty"
    token.write_text("ab" * 32)
    assert token_problem(on) is None
    token.chmod(0o644)
    assert token_problem(on) == f"RAY_AUTH_MODE=token: RAY_AUTH_TOKEN_PATH {token} is readable by others (mode 644); chmod 600 it"
    assert token_problem({**on, "RAY_AUTH_TOKEN": "ab" * 32}) is None  # Ray uses the variable first, never the file


@pytest.mark.slow
def test_watchdog_takes_the_group_down_with_its_starter() -> None:
    """The starter (standing in for a Ray worker) dies without cleaning up; its command's group goes too."""
    code = (
        "import subprocess, sys, time\n"
        "from pipeline.cluster.procs import _start_watchdog\n"
        "p = subprocess.Popen(['bash', '-c', 'sleep 300 & sleep 300'], start_new_session=True)\n"
        "_start_watchdog(p.pid)\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(300)\n"
    )
    starter = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert starter.stdout is not None
    pgid = int(starter.stdout.readline())
    try:
        assert group_alive(pgid)
        ticks = process_start_ticks(starter.pid)
        starter.kill()
        starter.wait()
        assert ticks is not None and not alive(starter.pid, ticks)
        deadline = time.monotonic() + 15
        while group_alive(pgid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not group_alive(pgid), "the orphaned command outlived its starter"
    finally:
        if group_alive(pgid):
            os.killpg(pgid, signal.SIGKILL)


@pytest.mark.slow
def test_plan_refuses_what_the_nodes_could_not_run(tmp_path: Path) -> None:
    from pipeline.cluster.driver import SweepOptions, plan_sweep

    env = base_env()
    store = tmp_path / "store"
    repo, bare = sweep_repo(tmp_path, env, push=False)
    options = SweepOptions(address="127.0.0.2:1", overrides=(f"{ALPHA}=2.5,3.5",))
    uri = {"MLFLOW_TRACKING_URI": "http://127.0.0.1:1"}
    with pytest.raises(ConfigError, match="not in the git remote"):
        plan_sweep(repo, options, uri)
    subprocess.run(["git", "push", "-q", "origin", "main"], cwd=repo, env=env, check=True, capture_output=True)
    with pytest.raises(ConfigError, match="MLFLOW_TRACKING_URI"):
        plan_sweep(repo, options, {})
    plan = plan_sweep(repo, options, uri)
    assert [j.experiment.name for j in plan.jobs] == [f"{RUN}-alpha2p5", f"{RUN}-alpha3p5"]
    job = plan.jobs[0]
    assert (job.git_url, job.dvc.url, job.dvc.name) == (str(bare), str(store.resolve()), "store")
    assert job.env == uri and job.commit == plan.commit and len({j.sweep_id for j in plan.jobs}) == 1


# --------------------------------------------------------------------------- the cluster (slow)


def run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: int = 600, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


def ports_free(base: int, offsets: range) -> bool:
    for off in offsets:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("", base + off))
            except OSError:
                return False
    return True


def free_base(span: int) -> int:
    """A port with ``span`` free ports from it (Ray's servers bind every interface)."""
    for base in range(20000 + (os.getpid() * 97) % 30000, 60000, 337):
        if ports_free(base, range(span)):
            return base
    raise RuntimeError("no free port block")


def pids_matching(pattern: str) -> list[int]:
    """Processes whose command line contains ``pattern``."""
    out = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if pattern in cmdline:
                out.append(int(proc.name))
    return out


def children_of(pids: set[int]) -> set[int]:
    out = set()
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                ppid = int((proc / "stat").read_text().rpartition(")")[2].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid in pids:
                out.add(int(proc.name))
    return out


def kill_pids(pids: set[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@dataclass
class World:
    repo: Path  # the tiny baseline: origin = git_remote, default DVC remote = dvc_remote
    env: dict[str, str]
    git_remote: Path
    dvc_remote: Path
    address: str
    mlflow_uri: str
    head_id: str
    worker_id: str
    worker_raylet_port: int
    workdir: Path
    commit: str
    tmp: Path
    ray_dir: Path
    base_port: int


def wait_http(url: str, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"{url}: the server exited ({proc.returncode})")
        try:
            with urllib.request.urlopen(url, timeout=2) as resp:  # noqa: S310 - a loopback URL built here
                if resp.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"{url}: no answer in {timeout_s:.0f} s")


@dataclass
class Cluster:
    """The trial cluster of scripts/ray_local_cluster.sh: a head and a worker raylet on loopback, token auth on."""

    address: str
    env: dict[str, str]  # the tests' environment, with the cluster's RAY_AUTH_MODE and RAY_AUTH_TOKEN_PATH
    ray_dir: Path
    base_port: int
    token_path: Path
    head_id: str
    worker_id: str


def cluster_nodes(ray_dir: Path, env: dict[str, str]) -> dict[int, str]:
    """node-manager port -> node id of every alive node (`ray_local_cluster.sh status`)."""
    status = run(["bash", str(REPO / "scripts/ray_local_cluster.sh"), "status", "--dir", str(ray_dir)], REPO, env).stdout
    return {int(port): node for node, _, port, state, *_ in (line.split() for line in status.splitlines()) if state == "alive"}


@pytest.fixture(scope="module")
def cluster() -> Iterator[Cluster]:
    base = free_base(320)
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH_")},
        "PATH": f"{VENV_BIN}:{os.environ.get('PATH', '/usr/bin:/bin')}",
        "MUJOCO_GL": "osmesa",
        "RAY_USAGE_STATS_ENABLED": "0",
        "GIT_AUTHOR_NAME": "t",
        "GIT_AUTHOR_EMAIL": "t@t",
        "GIT_COMMITTER_NAME": "t",
        "GIT_COMMITTER_EMAIL": "t@t",
    }
    # Short: Ray's sockets live under it, and AF_UNIX paths end at 107 bytes.
    ray_dir = Path(tempfile.mkdtemp(prefix="dlo-ray-"))
    raylets: set[int] = set()
    try:
        started = run(
            [
                "bash",
                str(REPO / "scripts/ray_local_cluster.sh"),
                "start",
                "--dir",
                str(ray_dir),
                "--port",
                str(base),
                "--ip",
                LOOPBACK,
            ],
            REPO,
            env,
            timeout=120,
        )
        exported = re.search(r"^export (RAY_ADDRESS=\S+ RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=\S+)$", started.stdout, re.M)
        assert exported, started.stdout
        auth = dict(kv.split("=", 1) for kv in exported.group(1).split())
        env.update(auth)  # every client of the tests (the sweep driver included) uses the cluster's token
        raylets = set(pids_matching(f"--node_manager_port={base + 1}") + pids_matching(f"--node_manager_port={base + 21}"))
        nodes = cluster_nodes(ray_dir, env)
        assert set(nodes) == {base + 1, base + 21}, nodes
        yield Cluster(
            auth["RAY_ADDRESS"], env, ray_dir, base, Path(auth["RAY_AUTH_TOKEN_PATH"]), nodes[base + 1], nodes[base + 21]
        )
    finally:
        raylets.update(p for port in RAYLET_OFFSETS for p in pids_matching(f"--node_manager_port={base + port}"))
        workers = children_of(raylets)  # Ray worker processes: their own groups, children of a raylet
        subprocess.run(["bash", str(REPO / "scripts/ray_local_cluster.sh"), "stop", "--dir", str(ray_dir)], env=env, timeout=60)
        kill_pids(raylets | workers)
        kill_pids(set(pids_matching(str(ray_dir))))  # anything else started with its folder
        shutil.rmtree(ray_dir, ignore_errors=True)
    assert not [p for port in RAYLET_OFFSETS for p in pids_matching(f"--node_manager_port={base + port}")]


# A client of the cluster: connects, then runs one task on each node that writes a marker file.
CLIENT = """
import logging, sys
from pathlib import Path
import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
address, out, *nodes = sys.argv[1:]
try:
    ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
except Exception as exc:
    print("refused:", type(exc).__name__, exc)
    sys.exit(3)
@ray.remote(num_cpus=0)
def mark(path):
    Path(path).write_text(ray.get_runtime_context().get_node_id())
ray.get([mark.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n, soft=False)).remote(f"{out}.{n[:8]}") for n in nodes], timeout=120)
print("ran on", len(nodes), "nodes")
"""
DRIVER_CLIENT = """
import sys
from pipeline.cluster.driver import _connect
from pipeline.core.config import ConfigError
try:
    _connect(sys.argv[1])
except ConfigError as exc:
    print(exc)
    sys.exit(2)
"""


@pytest.mark.slow
def test_trial_cluster_refuses_clients_without_its_token(cluster: Cluster, tmp_path: Path) -> None:
    """Issue 28, item 2: Ray's servers listen on every interface, so the trial cluster asks every
    client for its token. Without it (or with another one) ray.init is refused, no task runs (no
    marker), the sweep driver says so in one line, and a `ray start --address` cannot join as a node;
    with it, tasks run on both nodes."""
    token = cluster.token_path
    assert token.parent == cluster.ray_dir and re.fullmatch(r"[0-9a-f]{64}", token.read_text())
    assert stat.S_IMODE(token.stat().st_mode) == 0o600 and stat.S_IMODE(cluster.ray_dir.stat().st_mode) == 0o700
    home = tmp_path / "home"  # no ~/.ray/auth_token to fall back on
    home.mkdir()
    # A refused ray.init retries the GCS for ~20 s by default; 3 s is enough to be refused.
    outside = {k: v for k, v in cluster.env.items() if not k.startswith("RAY_AUTH_")} | {
        "HOME": str(home),
        "RAY_gcs_server_port_wait_time_s": "3",
        "PYTHONPATH": str(REPO),
    }
    nodes = [cluster.head_id, cluster.worker_id]
    cases = {
        "no token": (outside, CLIENT),
        "wrong token": ({**outside, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": "0" * 64}, CLIENT),
        "driver, no token": (outside, DRIVER_CLIENT),
        "token": ({**cluster.env, "HOME": str(home), "PYTHONPATH": str(REPO)}, CLIENT),
    }
    join_dir = Path(tempfile.mkdtemp(prefix="dlo-rj-"))
    first = cluster.base_port + 260  # ports no node of the module uses (slot 3's)
    join = [
        str(VENV_BIN / "ray"), "start", "--address", cluster.address, "--node-ip-address", LOOPBACK,
        "--temp-dir", str(join_dir / "t"), "--num-cpus", "1", "--disable-usage-stats",
        "--node-manager-port", str(first), "--object-manager-port", str(first + 1),
        "--min-worker-port", str(first + 2), "--max-worker-port", str(first + 12),
    ]  # fmt: skip
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-c", code, cluster.address, str(tmp_path / name.replace(" ", "_")), *nodes],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for name, (env, code) in cases.items()
    }
    joiner = subprocess.Popen(
        join, cwd=tmp_path, env=outside, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    try:
        out = {name: proc.communicate(timeout=240)[0] for name, proc in procs.items()}
        joined = joiner.communicate(timeout=240)[0]
    finally:
        for proc in (*procs.values(), joiner):
            if proc.poll() is None:
                proc.kill()
        try:
            os.killpg(joiner.pid, signal.SIGKILL)  # whatever the refused `ray start` may have left
        except ProcessLookupError:
            pass
        shutil.rmtree(join_dir, ignore_errors=True)
    codes = {name: proc.returncode for name, proc in procs.items()}
    assert codes == {"no token": 3, "wrong token": 3, "driver, no token": 2, "token": 0}, out
    for name in ("no token", "wrong token"):
        assert "refused: ConnectionError" in out[name] and "Authentication token is missing or incorrect" in out[name], out[name]
    assert (
        f"--address {cluster.address}: the Ray cluster refused this client: no token or the wrong one" in out["driver, no token"]
    )
    assert joiner.returncode != 0 and "AuthenticationError" in joined, joined
    markers = sorted(p.name for p in tmp_path.iterdir() if p.is_file())
    assert markers == sorted(f"token.{n[:8]}" for n in nodes), markers  # only the client with the token ran anything
    assert set(cluster_nodes(cluster.ray_dir, cluster.env)) == {cluster.base_port + 1, cluster.base_port + 21}  # nobody joined


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, tiny_baseline: TinyBaseline, cluster: Cluster) -> Iterator[World]:
    tmp = tmp_path_factory.mktemp("cluster")
    base = cluster.base_port
    mlflow_port = base + 310
    env = {**cluster.env, "MLFLOW_TRACKING_URI": f"http://127.0.0.1:{mlflow_port}"}
    mlflow = subprocess.Popen(
        [
            "bash",
            str(REPO / "scripts/mlflow_server.sh"),
            "--dir",
            str(tmp / "mlflow"),
            "--port",
            str(mlflow_port),
            "--workers",
            "1",
        ],
        env=env,
        stdout=open(tmp / "mlflow.log", "w"),  # noqa: SIM115 - closed with the process
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )

    def stop_everything() -> None:
        kill_pids(set(pids_matching(str(tmp))))  # anything started with our folders (the cluster's go with it)
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(mlflow.pid, sig)
            except ProcessLookupError:
                break
            time.sleep(2)
        mlflow.wait(timeout=30)

    try:
        # The session's reproduced tiny baseline (tests/tiny_repo.py); its stage runs went to a
        # store of their own: the server holds only the sweeps'.
        repo = copy_repo(tiny_baseline.root, tmp / "repo")
        git_remote = tmp / "remote.git"
        dvc_remote = tmp / "dvc-remote"
        run(["git", "init", "-q", "--bare", "-b", "main", str(git_remote)], tmp, env)
        run(["git", "remote", "add", "origin", str(git_remote)], repo, env)
        run([str(VENV_BIN / "dvc"), "remote", "add", "-d", "store", str(dvc_remote)], repo, env)
        run(["git", "add", "-A"], repo, env)
        run(["git", "commit", "-qm", "tiny baseline, remotes"], repo, env)
        run(["git", "push", "-q", "origin", "main"], repo, env)
        run([str(VENV_BIN / "dvc"), "push"], repo, env)
        commit = run(["git", "rev-parse", "HEAD"], repo, env).stdout.strip()
        wait_http(f"http://127.0.0.1:{mlflow_port}/health", 120, mlflow)
        yield World(
            repo, env, git_remote, dvc_remote, cluster.address, env["MLFLOW_TRACKING_URI"],
            cluster.head_id, cluster.worker_id, base + 21, tmp / "work", commit, tmp, cluster.ray_dir, base,
        )  # fmt: skip
    finally:
        stop_everything()


def sweep_cmd(world: World, *args: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "pipeline.tools.sweep",
        "submit",
        "--address",
        world.address,
        "--workdir",
        str(world.workdir),
        *args,
    ]


def exp_show(world: World) -> dict[str, dict[str, Any]]:
    """name -> data of every experiment on the baseline, as `dvc exp show --json` has it here."""
    rows = json.loads(run([str(VENV_BIN / "dvc"), "exp", "show", "--json"], world.repo, world.env).stdout)
    base = next(r for r in rows if r["rev"] == world.commit)
    return {e["name"]: e["revs"][0]["data"] for e in base.get("experiments") or []}


def record(data: dict[str, Any]) -> dict[str, Any]:
    return data["params"]["params.yaml"]["data"]["cluster"]


def metrics(data: dict[str, Any]) -> dict[str, Any]:
    return {path: m["data"] for path, m in data["metrics"].items()}


def untimed(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: untimed(v) for k, v in obj.items() if not TIMING.search(k)}
    if isinstance(obj, list):
        return [untimed(v) for v in obj]
    return obj


def mlflow_train_runs(world: World) -> dict[str, Any]:
    """dvc.exp_name -> the train run tagged with it, in the study of RUN (alpha_sweep)."""
    from mlflow import MlflowClient

    client = MlflowClient(world.mlflow_uri)
    exp = client.get_experiment_by_name("alpha_sweep")
    assert exp is not None
    # Finished ones: a killed attempt's run carries the experiment's name too (with its own attempt).
    where = f"tags.stage = 'train' and tags.run_key = '{RUN}' and attributes.status = 'FINISHED'"
    runs = client.search_runs([exp.experiment_id], filter_string=where)
    return {r.data.tags["dvc.exp_name"]: r for r in runs if "dvc.exp_name" in r.data.tags}


class Lines:
    """A process's stdout, read as it comes."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        assert proc.stdout is not None
        self._thread = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._thread.start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if m := re.search(pattern, line):
                    return m
            time.sleep(0.2)
        raise AssertionError(f"no line matching {pattern!r} in {timeout_s:.0f} s:\n" + "\n".join(self.lines[-30:]))

    def text(self) -> str:
        self._thread.join(timeout=10)
        return "\n".join(self.lines)


@dataclass
class Sweep:
    """The module's one sweep: two experiments, the worker node killed under one of them."""

    returncode: int
    stdout: str
    stderr: str
    shown: dict[str, dict[str, Any]]  # dvc exp show, by experiment name
    names: list[str]
    victim: str  # the experiment whose node was killed
    survivor: str
    replacement_id: str  # the node that joined after the kill


@pytest.fixture(scope="module")
def sweep(world: World) -> Sweep:
    """Submit two alpha values; once one runs on the worker node, SIGKILL that node's raylet and
    start a replacement node, so the lost experiment is retried on it while the other runs on."""
    names = [f"{RUN}-alpha3p5", f"{RUN}-alpha4p0"]
    env = {**world.env, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        sweep_cmd(world, "-S", f"{ALPHA}=3.5,4.0"),
        cwd=world.repo,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        out = Lines(proc)
        victim = out.wait_for(rf"^sweep: (\S+): run on node {world.worker_id[:8]}", 300).group(1)
        time.sleep(3)  # well inside its dvc exp run: stages running, nothing pushed
        raylet = pids_matching(f"--node_manager_port={world.worker_raylet_port}")
        assert raylet, "worker raylet not found"
        kill_pids(set(raylet))
        cluster = ["bash", str(REPO / "scripts/ray_local_cluster.sh")]
        where = ["--dir", str(world.ray_dir), "--port", str(world.base_port), "--ip", LOOPBACK]
        run([*cluster, "add-worker", "--slot", "2", *where], REPO, world.env, timeout=120)
        status = run([*cluster, "status", "--dir", str(world.ray_dir)], REPO, world.env).stdout
        (replacement,) = (line.split()[0] for line in status.splitlines() if f" {world.base_port + 41} alive" in line)
        proc.wait(timeout=900)
        stdout = out.text()
    finally:
        if proc.poll() is None:
            proc.kill()
    stderr = proc.stderr.read() if proc.stderr else ""
    survivor = next(n for n in names if n != victim)
    return Sweep(proc.returncode, stdout, stderr, exp_show(world), names, victim, survivor, replacement)


@pytest.mark.slow
def test_sweep_runs_one_experiment_per_node_and_collects_them(world: World, sweep: Sweep) -> None:
    assert sweep.returncode == 0, sweep.stdout[-3000:] + sweep.stderr[-3000:]
    shown, names = sweep.shown, sweep.names
    for name in names:
        assert re.search(rf"^{name}\s+done\s+node [0-9a-f]{{8}}", sweep.stdout, re.M), sweep.stdout
        assert name in shown, f"{name} not in dvc exp show: {sorted(shown)}"
    nodes = {name: record(shown[name])["node_id"] for name in names}
    # The survivor ran where it started (the head); the lost one finished on the node that replaced its own.
    assert nodes == {sweep.survivor: world.head_id, sweep.victim: sweep.replacement_id}, nodes
    # The swept run itself was retrained and re-evaluated at each alpha (its evaluation, copied onto its MLflow
    # training run; dvc exp show lists the headline only).
    runs = mlflow_train_runs(world)
    own = {name: runs[name].data.metrics["eval_sim/paper_rmse_mean"] for name in names}
    assert own[names[0]] != own[names[1]], own
    headline = {name: metrics(shown[name])["reports/headline.json"] for name in names}
    rl = {name: headline[name]["soft"]["paper"]["rl"] for name in names}
    assert all(0.0 < v < 0.5 for v in rl.values()), rl
    # Table I's RL follows the group's choice on selection goals: it moves with RUN's alpha only where that alpha won.
    chosen = {name: headline[name]["soft"]["rl_alpha"] for name in names}
    for name, alpha in zip(names, (3.5, 4.0), strict=True):
        assert chosen[name] in (OTHER_ALPHA, alpha), chosen
    if all(a == OTHER_ALPHA for a in chosen.values()):
        assert rl[names[0]] == rl[names[1]], rl  # the same runs, kept as they were
    else:
        assert rl[names[0]] != rl[names[1]], rl
    for name, alpha in zip(names, ("3.5", "4.0"), strict=True):
        assert shown[name]["params"]["params.yaml"]["data"]["experiments"][RUN]["alpha"] == float(alpha)
    for name, alpha in zip(names, ("3.5", "4.0"), strict=True):
        assert runs[name].data.params["alpha"] == alpha
        assert runs[name].info.run_name == f"soft-2x-a{alpha.replace('.', 'p')}-s0", runs[name].info.run_name
        assert runs[name].data.tags["cluster.node_id"] == nodes[name]
        assert runs[name].data.tags["dvc.exp_rev"] == shown[name]["rev"]  # added once pushed
        assert runs[name].info.status == "FINISHED"
    # `dvc plots diff` compares them here.
    plots = json.loads(run([str(VENV_BIN / "dvc"), "plots", "diff", *names, "--json"], world.repo, world.env).stdout)
    revisions = {rev for figures in plots["data"].values() for fig in figures for rev in fig.get("revisions", [])}
    assert set(names) <= revisions, revisions


@pytest.mark.slow
def test_lost_worker_is_retried_on_another_node_and_nothing_is_half_pushed(world: World, sweep: Sweep) -> None:
    stdout, shown, victim = sweep.stdout, sweep.shown, sweep.victim
    assert sweep.returncode == 0, stdout[-3000:] + sweep.stderr[-3000:]
    new = sweep.replacement_id[:8]
    assert re.search(rf"^sweep: {victim}: run on node {world.worker_id[:8]}$", stdout, re.M), stdout  # attempt 1
    assert record(shown[victim])["node_id"] == sweep.replacement_id and record(shown[victim])["attempt"] == 2
    assert re.search(rf"^sweep: {victim}: \w+ on node {new} \(attempt 2\)", stdout, re.M), stdout
    assert re.search(rf"^{victim}\s+done\s+node {new}.*attempt 2", stdout, re.M), stdout
    assert record(shown[sweep.survivor])["attempt"] == 1
    assert not pids_matching(f"--name {victim}"), "the killed attempt's dvc exp run outlived its node"
    tagged = mlflow_train_runs(world)[victim]
    assert tagged.data.tags["cluster.node_id"] == sweep.replacement_id and tagged.data.tags["cluster.attempt"] == "2"
    from mlflow import MlflowClient

    alpha = shown[victim]["params"]["params.yaml"]["data"]["experiments"][RUN]["alpha"]
    client = MlflowClient(world.mlflow_uri)
    study = client.get_experiment_by_name("alpha_sweep")
    assert study is not None
    attempts = client.search_runs([study.experiment_id], filter_string=f"tags.stage = 'train' and params.alpha = '{alpha}'")
    # The killed attempt's train run, if it had opened one, was closed as KILLED by the retry's (same host).
    assert sorted(r.info.status for r in attempts) in (["FINISHED"], ["FINISHED", "KILLED"]), [r.info.status for r in attempts]
    assert all(r.data.tags["cluster.attempt"] == ("2" if r.info.status == "FINISHED" else "1") for r in attempts)

    # Nothing half-pushed: every experiment ref in the git remote has all its outputs in the DVC remote.
    check = world.tmp / "check"
    run(["git", "clone", "-q", str(world.git_remote), str(check)], world.tmp, world.env)
    run(["git", "fetch", "-q", "origin", "+refs/exps/*:refs/exps/*"], check, world.env)
    refs = run(["git", "for-each-ref", "--format=%(refname) %(objectname)", "refs/exps"], check, world.env).stdout.split("\n")
    pushed = dict(line.split() for line in refs if line.strip())
    assert set(pushed) == {exp_ref(world.commit, n) for n in sweep.names}, pushed
    for ref, sha in pushed.items():
        run(["git", "checkout", "-q", "--detach", sha], check, world.env)
        status = json.loads(run([str(VENV_BIN / "dvc"), "status", "--cloud", "--json"], check, world.env).stdout or "{}")
        gaps = {p: s for p, s in status.items() if s != "deleted"}  # deleted = in the remote, not in this empty cache
        assert not gaps, f"{ref}: outputs not in the DVC remote: {gaps}"


@pytest.mark.slow
def test_rerun_of_a_pushed_experiment_does_nothing(world: World, sweep: Sweep) -> None:
    name = sweep.survivor
    spec = next(s for s in expand_sweep([f"{ALPHA}=3.5,4.0"]) if s.name == name)
    job = ExperimentJob(
        spec, record(sweep.shown[name])["sweep"], world.commit, str(world.git_remote), DvcRemote(str(world.dvc_remote)),
        env={"MLFLOW_TRACKING_URI": world.mlflow_uri}, workdir=str(world.tmp / "rerun"),
    )  # fmt: skip
    again = run_experiment(job, NodeInfo("test", "127.0.0.1"))
    assert (again.state, again.reused, again.exp_rev) == ("done", True, sweep.shown[name]["rev"])
    other = run_experiment(replace(job, sweep_id="another"), NodeInfo("test", "127.0.0.1"))
    assert other.state == "failed" and "another sweep" in (other.error or "")
    refused = run(sweep_cmd(world, "-S", f"{ALPHA}=3.5"), world.repo, world.env, check=False)
    assert refused.returncode == 2 and "already exist" in refused.stderr, refused.stderr
