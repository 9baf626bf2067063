"""scripts/mlflow_ui.sh in a real browser: the MLflow UI lists a sweep's runs with
their ratio and alpha params and RMSE metrics.

A temporary SQLite store gets three aug_sweep train runs made the way the
pipeline makes them (pipeline.edges.mlflow_runs.stage_run with the sweep axes as
top-level params, eval_sim/* metrics added as evaluate_sim adds them). The
UI is started through the script on a free localhost port with
MLFLOW_TRACKING_URI pointing at that store, and headless Chromium (Debian's
/usr/bin/chromium driven by Playwright) opens the experiment's runs page,
turns on the param and metric columns through the "Columns" menu, checks the
cells, then opens the compare-runs page. Screenshots go to the test's
temporary folder (the README's come from scripts/, from a real pipeline run).
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.edges import mlflow_runs

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "mlflow_ui.sh"
CHROMIUM = Path(os.environ.get("CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
STUDY = "aug_sweep"
# (ratio, rmse_mean, rmse_std): values with 3 decimals, shown unrounded on both pages.
SWEEP = ((1, 0.041, 0.014), (4, 0.023, 0.009), (8, 0.025, 0.010))
START_TIMEOUT_S = 120
PAGE_TIMEOUT_MS = 90_000  # first page load compiles MLflow's JS bundle on 2 shared cores


@dataclass(frozen=True)
class SweepRun:
    name: str
    run_id: str
    ratio: int
    alpha: float
    rmse_mean: float
    rmse_std: float


@dataclass(frozen=True)
class SweepStore:
    uri: str
    experiment_id: str
    runs: tuple[SweepRun, ...]


def require_chromium() -> Path:
    if not CHROMIUM.exists():
        pytest.fail(
            f"Chromium not found at {CHROMIUM}: the MLflow UI browser test needs it. "
            "Install it with: bash scripts/setup.sh --test",
            pytrace=False,
        )
    return CHROMIUM


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def sweep_store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> SweepStore:
    from pipeline.edges.evaluation_stage import record_evaluation

    uri = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    runs = []
    for ratio, mean, std in SWEEP:
        name = f"soft-{ratio}x-a2p5-s0"
        params = {
            "material": "soft",
            "ratio": ratio,
            "alpha": 2.5,
            "seed": 0,
            "strategy": "intra",
            "train": {"td3plusbc": {"n_steps": 40}},
        }
        with mlflow_runs.stage_run("train", STUDY, name, params) as run:
            pass
        assert run.run_id is not None
        # What evaluate_sim records: its own run, nested under the train run, and the
        # scalars copied onto the train run.
        out_json = tmp_path / f"{name}.json"
        metrics = {"mode": "sim", "rmse_mean": mean, "rmse_std": std}
        out_json.write_text(json.dumps(metrics))
        record_evaluation(metrics, "evaluate_sim", STUDY, f"evaluate_sim-{name}", {"run": name}, [], out_json, run.run_id)
        runs.append(SweepRun(name, run.run_id, ratio, 2.5, mean, std))
    exp = mlflow_runs.make_client().get_experiment_by_name(STUDY)
    return SweepStore(uri, str(exp.experiment_id), tuple(runs))


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """Stop the server and its workers: the script's process group, which this test started."""
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


@pytest.fixture
def ui_url(sweep_store: SweepStore, tmp_path: Path) -> Iterator[str]:
    port = free_port()
    log_path = tmp_path / "mlflow_ui.log"
    env = {**os.environ, "MLFLOW_TRACKING_URI": sweep_store.uri}
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            ["bash", str(SCRIPT), "--port", str(port)], stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"mlflow_ui.sh exited with {proc.returncode}:\n{log_path.read_text()}", pytrace=False)
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"MLflow UI not up after {START_TIMEOUT_S} s:\n{log_path.read_text()}", pytrace=False)
            time.sleep(0.5)
        log_text = log_path.read_text()
        # The script's defaults: this store, localhost only.
        assert f"store {sweep_store.uri}" in log_text
        assert f"Uvicorn running on http://127.0.0.1:{port}" in log_text
        yield url
    finally:
        _stop(proc)
    # The script's whole process group is gone: nothing listens on the port any more.
    with pytest.raises(OSError):
        urllib.request.urlopen(f"{url}/health", timeout=2)
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)


@pytest.fixture
def chromium() -> Path:
    """Checked before the store and server fixtures, so a missing browser fails at once."""
    return require_chromium()


@pytest.mark.slow
def test_mlflow_ui_lists_sweep_runs_with_params_and_metrics(
    chromium: Path, sweep_store: SweepStore, ui_url: str, tmp_path: Path
) -> None:
    from playwright.sync_api import expect, sync_playwright

    screenshots = tmp_path / "screenshots"
    screenshots.mkdir()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(chromium), args=CHROMIUM_ARGS)
        try:
            context = browser.new_context(viewport={"width": 1600, "height": 800})
            # Keep the (offline, useless here) assistant side panel closed so the table has the width.
            context.add_init_script(
                "localStorage.setItem('mlflow.assistant.fab.autoOpenedOnFirstLoad_v1', 'true');"
                "localStorage.setItem('mlflow.assistant.panelOpen_v1', 'false');"
            )
            page = context.new_page()
            # As a user opens it: the experiment's own URL lands on its runs table (the
            # experiments are tagged as model training), not on the GenAI onboarding page.
            page.goto(f"{ui_url}/#/experiments/{sweep_store.experiment_id}?workflowType=machine_learning")
            for run in sweep_store.runs:
                expect(page.get_by_text(run.name, exact=True)).to_be_visible(timeout=PAGE_TIMEOUT_MS)
            expect(page.get_by_text("Send your first trace")).to_have_count(0)
            # One row per policy: the evaluation runs are nested under their training run.
            for run in sweep_store.runs:
                expect(page.get_by_text(f"evaluate_sim-{run.name}", exact=True)).to_have_count(0)

            # A user's way to see the sweep axes and results: tick them in the Columns menu.
            page.get_by_role("button", name="Columns").click()
            menu = page.get_by_role("dialog")
            for column in ("Dataset", "Source", "Models", "eval_sim/rmse_mean", "eval_sim/rmse_std", "ratio", "alpha", "seed"):
                menu.get_by_text(column, exact=True).click()
            page.keyboard.press("Escape")
            expect(menu).to_be_hidden()

            for run in sweep_store.runs:
                row = page.locator(f'[row-id="{run.run_id}"]')
                expect(row.get_by_text(run.name, exact=True)).to_be_visible()
                for col_id, text in (
                    ("params.`ratio`", str(run.ratio)),
                    ("params.`alpha`", str(run.alpha)),
                    ("metrics.`eval_sim/rmse_mean`", str(run.rmse_mean)),
                    ("metrics.`eval_sim/rmse_std`", str(run.rmse_std)),
                ):
                    cell = row.locator(f'[col-id="{col_id}"]')
                    expect(cell).to_be_visible()
                    expect(cell).to_have_text(text)
            # Exactly one row per policy (the nested evaluation runs stay folded under it); the grid
            # renders each row once per column block, so compare the distinct row ids.
            row_ids = page.eval_on_selector_all("[row-id]", "els => [...new Set(els.map(e => e.getAttribute('row-id')))]")
            assert sorted(row_ids) == sorted(r.run_id for r in sweep_store.runs)
            page.screenshot(path=str(screenshots / "mlflow_runs.png"))

            ids = json.dumps([r.run_id for r in sweep_store.runs])
            page.goto(f"{ui_url}/#/compare-runs?runs={ids}&experiments={json.dumps([sweep_store.experiment_id])}")
            expect(page.get_by_text(f"Comparing {len(sweep_store.runs)} Runs")).to_be_visible(timeout=PAGE_TIMEOUT_MS)
            # The compare page's columns follow the order of runs= in its URL.
            by_run = [next(r for r in sweep_store.runs if r.run_id == rid) for rid in json.loads(ids)]
            # Params: a table, one row per param, one column per run.
            for key, values in (("ratio", [str(r.ratio) for r in by_run]), ("alpha", [str(r.alpha) for r in by_run])):
                row = page.locator("tr").filter(has=page.locator("td, th", has_text=re.compile(rf"^{key}$")))
                expect(row).to_have_count(1)
                expect(row.locator("td, th")).to_have_text([key, *values])
            # Metrics: a virtualised grid (names, then values row by row), not a table.
            names = ("eval_sim/rmse_mean", "eval_sim/rmse_std")
            for name in names:
                expect(page.get_by_text(name, exact=True).last).to_be_visible()
            values = [str(getattr(r, n.split("/")[1])) for n in names for r in by_run]
            section = page.locator("div", has=page.get_by_text(names[-1], exact=True)).filter(has_text=values[0]).last
            expect(section).to_contain_text(re.compile(r"\s*".join(map(re.escape, [*names, *values]))))
            # The page scrolls inside its main panel, so full_page would not help: a tall viewport does.
            page.set_viewport_size({"width": 1600, "height": 2000})
            page.get_by_text("Run details", exact=True).scroll_into_view_if_needed()
            page.screenshot(path=str(screenshots / "mlflow_compare.png"))
        finally:
            browser.close()
    for name in ("mlflow_runs.png", "mlflow_compare.png"):
        assert (screenshots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_mlflow_ui_script_rejects_bad_arguments() -> None:
    def run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=30, env=env)

    helped = run("--help")
    assert helped.returncode == 0 and "--port" in helped.stdout and "127.0.0.1" in helped.stdout
    bad_port = run("--port", "70000")
    assert bad_port.returncode == 2 and "--port must be 1-65535" in bad_port.stderr
    unknown = run("--bind", "x")
    assert unknown.returncode == 2 and "unknown argument --bind" in unknown.stderr
    remote = run(env={**os.environ, "MLFLOW_TRACKING_URI": "http://tracking.example:5000"})
    assert remote.returncode == 2 and "is a server, not a local store" in remote.stderr
