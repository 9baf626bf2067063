"""README screenshots from a real pipeline run (a script, not a test).

    python scripts/readme_screenshots.py [--store sqlite:///<repo>/mlflow.db] [--rrd reports/rerun/sim/<run>.rrd]
                                         [--out reports/screenshots]

Starts the MLflow UI (scripts/mlflow_ui.sh) on the given store, opens the
``aug_sweep`` and ``alpha_sweep`` experiments in the model-training view,
selects every training run, opens the compare view and waits until its
parallel-coordinates plot is drawn, then screenshots it
(``mlflow_aug_sweep_compare.png``, ``mlflow_alpha_sweep_compare.png``) and the
runs table (``mlflow_runs.png``). Then it serves one evaluation recording with
``rerun --serve-web`` and screenshots the web viewer: goal against reached
shape (``rerun_evaluation.png``). Everything listens on 127.0.0.1 only and is
stopped at the end. Headless Chromium is Debian's /usr/bin/chromium.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
ML_VIEW = "workflowType=machine_learning"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_http(url: str, timeout_s: float = 180) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.5)
    raise SystemExit(f"{url}: not up after {timeout_s:.0f} s")


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def experiment_runs(store: str, name: str) -> tuple[str, list[str]] | None:
    """Experiment id and its top-level (training) run ids."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=store)
    exp = client.get_experiment_by_name(name)
    if exp is None:
        return None
    runs = client.search_runs([exp.experiment_id], filter_string="tags.stage = 'train'", max_results=100)
    return str(exp.experiment_id), [r.info.run_id for r in runs]


def mlflow_shots(page, url: str, store: str, out: Path) -> list[Path]:  # noqa: ANN001
    shots = []
    for study in ("aug_sweep", "alpha_sweep"):
        found = experiment_runs(store, study)
        if found is None or not found[1]:
            print(f"{study}: no training runs in {store}; skipped")
            continue
        exp_id, run_ids = found
        page.goto(f"{url}/#/experiments/{exp_id}?{ML_VIEW}")
        page.wait_for_selector("[row-id]", timeout=120_000)
        if study == "aug_sweep":
            page.screenshot(path=str(out / "mlflow_runs.png"))
            shots.append(out / "mlflow_runs.png")
        page.goto(f"{url}/#/compare-runs?runs={json.dumps(run_ids)}&experiments={json.dumps([exp_id])}&{ML_VIEW}")
        page.get_by_text(f"Comparing {len(run_ids)} Runs").wait_for(timeout=120_000)
        # The sweep axis against the evaluation RMSE, as a user sets up the parallel-coordinates plot.
        page.get_by_role("button", name="Clear All").click()
        for label, value in (("Parameters:", "ratio" if study == "aug_sweep" else "alpha"), ("Metrics:", "eval_sim/rmse_mean")):
            box = page.get_by_text(label, exact=True).locator("xpath=following::input[1]")
            box.click()
            box.fill(value)
            page.keyboard.press("Enter")
            page.keyboard.press("Escape")
        # plotly draws the plot into an SVG: wait for its axes.
        page.wait_for_selector(".js-plotly-plot .parcoords", timeout=120_000)
        time.sleep(2.0)
        path = out / f"mlflow_{study}_compare.png"
        page.screenshot(path=str(path), full_page=False)
        shots.append(path)
    return shots


def rerun_shot(page, rrd: Path, out: Path) -> Path | None:  # noqa: ANN001
    rerun = Path(sys.executable).parent / "rerun"
    web, grpc = free_port(), free_port()
    proc = subprocess.Popen(
        [str(rerun), "--bind", "127.0.0.1", "--serve-web", "--web-viewer-port", str(web), "--port", str(grpc), str(rrd)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        wait_http(f"http://127.0.0.1:{web}")
        page.goto(f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy")
        time.sleep(25)  # the wasm viewer compiles and streams the recording
        path = out / "rerun_evaluation.png"
        page.screenshot(path=str(path))
        return path
    finally:
        stop(proc)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", default=f"sqlite:///{REPO / 'mlflow.db'}")
    parser.add_argument(
        "--rrd", type=Path, default=None, help="an evaluation recording (default: the first in reports/rerun/sim)"
    )
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "screenshots")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    ui = subprocess.Popen(
        ["bash", str(REPO / "scripts" / "mlflow_ui.sh"), "--port", str(port), "--store", args.store],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    shots: list[Path] = []
    try:
        url = f"http://127.0.0.1:{port}"
        wait_http(f"{url}/health")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=CHROMIUM,
                args=[
                    "--headless=new",
                    "--no-sandbox",
                    "--use-angle=swiftshader",
                    "--enable-unsafe-swiftshader",
                    "--ignore-gpu-blocklist",
                ],
            )
            ctx = browser.new_context(viewport={"width": 1600, "height": 1000})
            ctx.add_init_script(
                "localStorage.setItem('mlflow.assistant.fab.autoOpenedOnFirstLoad_v1', 'true');"
                "localStorage.setItem('mlflow.assistant.panelOpen_v1', 'false');"
            )
            page = ctx.new_page()
            shots += mlflow_shots(page, url, args.store, args.out)
            rrd = args.rrd or next(iter(sorted((REPO / "reports" / "rerun" / "sim").glob("*.rrd"))), None)
            if rrd is not None and (shot := rerun_shot(page, rrd, args.out)) is not None:
                shots.append(shot)
            browser.close()
    finally:
        stop(ui)
    for s in shots:
        print(s)
    return 0 if shots else 1


if __name__ == "__main__":
    sys.exit(main())
