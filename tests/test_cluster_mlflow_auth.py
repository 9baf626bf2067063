"""scripts/mlflow_server.sh, the multi-node recipe's tracking server (issue 28, item 2): beyond
loopback it needs --auth (MLflow's basic-auth app) or an explicit --no-auth, and with --auth an
anonymous client can neither read nor create experiments, while the generated credentials can."""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import stat
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts/mlflow_server.sh"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
@pytest.mark.parametrize("host", ["0.0.0.0", "10.1.2.3", "head"])
def test_a_reachable_host_needs_auth_or_an_explicit_no_auth(host: str, tmp_path: Path) -> None:
    port = free_port()
    proc = subprocess.run(
        ["bash", str(SCRIPT), "--dir", str(tmp_path / "m"), "--host", host, "--port", str(port)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"mlflow_server: --host {host} is reachable from other machines: give --auth"), line
    assert not (tmp_path / "m").exists()  # refused before anything was made


def request(url: str, body: dict | None = None, auth: tuple[str, str] | None = None) -> tuple[int, str]:
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})  # noqa: S310 - loopback
    if auth:
        req.add_header("Authorization", "Basic " + base64.b64encode(f"{auth[0]}:{auth[1]}".encode()).decode())
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:  # noqa: S310 - a loopback URL built here
            return resp.status, resp.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def healthy(url: str) -> bool:
    try:
        return request(url)[0] == 200
    except OSError:  # not listening yet
        return False


@pytest.mark.slow
def test_auth_server_refuses_anonymous_clients(tmp_path: Path) -> None:
    pytest.importorskip("flask_wtf", reason="MLflow's basic-auth app needs Flask-WTF (pip install 'mlflow[auth]')")
    port = free_port()
    store = tmp_path / "m"
    log = open(tmp_path / "server.log", "w")  # noqa: SIM115 - closed below
    server = subprocess.Popen(
        ["bash", str(SCRIPT), "--dir", str(store), "--port", str(port), "--workers", "1", "--auth"],
        env={**os.environ, "MLFLOW_AUTH_ADMIN_PASSWORD": ""},  # empty: the script generates one
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while not healthy(f"{base}/health"):
            assert server.poll() is None and time.monotonic() < deadline, (tmp_path / "server.log").read_text()[-3000:]
            time.sleep(0.5)
        creds = store / "auth" / "credentials.env"
        for secret in (creds, store / "auth" / "flask_secret", store / "auth" / "basic_auth.ini"):
            assert stat.S_IMODE(secret.stat().st_mode) == 0o600, secret
        assert stat.S_IMODE((store / "auth").stat().st_mode) == 0o700
        values = dict(line.split("=", 1) for line in creds.read_text().splitlines())
        admin = (values["MLFLOW_TRACKING_USERNAME"], values["MLFLOW_TRACKING_PASSWORD"])
        assert admin[0] == "admin" and len(admin[1]) == 48
        create = f"{base}/api/2.0/mlflow/experiments/create"
        search = f"{base}/api/2.0/mlflow/experiments/search?max_results=10"
        assert request(create, {"name": "anonymous"})[0] == 401
        assert request(search)[0] == 401
        assert request(create, {"name": "wrong"}, ("admin", "not-the-password"))[0] == 401
        status, body = request(create, {"name": "admin's"}, admin)
        assert status == 200 and "experiment_id" in body, body
        status, body = request(search, auth=admin)
        names = {e["name"] for e in json.loads(body)["experiments"]}
        assert status == 200 and names == {"Default", "admin's"}, body  # the anonymous and wrong ones were never made
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(server.pid, sig)
            except ProcessLookupError:
                break
            time.sleep(2)
        server.wait(timeout=30)
        log.close()
