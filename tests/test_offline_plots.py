"""Offline plots: ``scripts/plots.sh`` (``dvc plots show`` with the vendored Vega) and the report page, in Chromium.

The plot data are the report's own ``plots/`` CSVs (:func:`pipeline.report.outputs.plot_files`)
of test_report's input set, in a tiny DVC repo whose ``dvc.yaml`` holds the
repo's real ``plots:`` section. The browser may load ``file://`` URLs only:
every other request is aborted by a Playwright route and recorded, and the
test asserts there was none. A plot counts as drawn when vega-embed put a
canvas (or SVG) in its div with enough non-blank pixels, and no page or
console error came up.
"""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from pipeline.core.config import Params
from pipeline.report.config import Provenance, load_report_params
from pipeline.report.inputs import InputPaths, collect_inputs
from pipeline.report.outputs import plot_files, write_report
from tests.test_mlflow_ui import CHROMIUM_ARGS, require_chromium
from tests.test_report import Inputs, build_inputs

REPO = Path(__file__).resolve().parents[1]
DVC = REPO / ".venv" / "bin" / "dvc"
PAGE_TIMEOUT_MS = 60_000
MIN_INK_PIXELS = 500  # a drawn plot has axes, labels and marks; an empty 600x400 canvas has none


@pytest.fixture(scope="module")
def report_inputs(tmp_path_factory: pytest.TempPathFactory, write_params: Callable[..., Path]) -> Inputs:
    return build_inputs(tmp_path_factory.mktemp("inputs"), write_params)


@pytest.fixture(scope="module")
def report_data(report_inputs: Inputs) -> Any:
    paths = InputPaths(report_inputs.eval_dir, report_inputs.tracking_dir, report_inputs.models_dir)
    return collect_inputs(load_report_params(Params.read(report_inputs.params)), paths)


@pytest.fixture
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(require_chromium()), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def offline_page(browser: Any, width: int = 1400) -> tuple[Any, list[str], list[str]]:
    """A page that can load file:// only; returns it, the URLs it tried beyond that, and its errors."""
    context = browser.new_context(viewport={"width": width, "height": 900}, offline=True)
    left: list[str] = []
    errors: list[str] = []

    def route(r: Any) -> None:
        if r.request.url.startswith("file://"):
            r.continue_()
        else:
            left.append(r.request.url)
            r.abort()

    context.route("**/*", route)
    page = context.new_page()
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    return page, left, errors


INK_JS = """
els => els.map(el => {
    if (el.tagName.toLowerCase() === 'svg') return el.querySelectorAll('path, line, rect, text').length * 100;
    const px = el.getContext('2d').getImageData(0, 0, el.width, el.height).data;
    let ink = 0;
    for (let i = 0; i < px.length; i += 4) if (px[i + 3] > 0 && (px[i] < 240 || px[i + 1] < 240 || px[i + 2] < 240)) ink++;
    return ink;
})
"""


@pytest.mark.slow
def test_dvc_plots_page_draws_offline(report_data: Any, tmp_path: Path, browser: Any) -> None:
    repo = tmp_path / "repo"
    plots = repo / "reports" / "plots"
    for rel, content in plot_files(report_data).items():
        (plots / rel).parent.mkdir(parents=True, exist_ok=True)
        (plots / rel).write_bytes(content)
    definitions = yaml.safe_load((REPO / "dvc.yaml").read_text())["plots"]
    (repo / "dvc.yaml").write_text(yaml.safe_dump({"plots": definitions}, sort_keys=False))
    env = {**os.environ, "DVC_NO_ANALYTICS": "1"}
    subprocess.run([str(DVC), "init", "--no-scm", "-q"], cwd=repo, check=True, env=env)
    done = subprocess.run(
        ["bash", str(REPO / "scripts" / "plots.sh"), "-o", "out"], cwd=repo, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    index = repo / "out" / "index.html"
    text = index.read_text()
    assert "cdn.jsdelivr.net" not in text and 'src="vendor/vega.min.js"' in text
    assert {p.name for p in (repo / "out" / "vendor").iterdir()} >= {"vega.min.js", "vega-lite.min.js", "vega-embed.min.js"}
    n_plots = text.count("vegaEmbed('#")  # one per plot; a folder definition (training/) gives one per file
    assert n_plots > len(definitions)
    assert_drawn_offline(browser, index, n_plots)

    # Plain `dvc plots show` in a checkout: the repo's .dvc/config points DVC at the template that
    # loads the vendored copies from pipeline/report/vendor/ (here a copy of that folder).
    shutil.copytree(REPO / "pipeline" / "report" / "vendor", repo / "pipeline" / "report" / "vendor")
    template = configparser.ConfigParser()
    template.read(REPO / ".dvc" / "config")
    setting = template["plots"]["html_template"]
    subprocess.run([str(DVC), "config", "plots.html_template", setting], cwd=repo, check=True, env=env)
    done = subprocess.run([str(DVC), "plots", "show"], cwd=repo, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    index = repo / "dvc_plots" / "index.html"
    text = index.read_text()
    assert "cdn.jsdelivr.net" not in text and 'src="../pipeline/report/vendor/vega.min.js"' in text
    assert_drawn_offline(browser, index, text.count("vegaEmbed('#"))


def assert_drawn_offline(browser: Any, index: Path, n_plots: int) -> None:
    """Every one of the page's ``n_plots`` plots has ink, and no request left the machine."""
    page, left, errors = offline_page(browser)
    page.goto(index.as_uri())
    drawn = page.locator(".vega-embed canvas, .vega-embed svg.marks")
    drawn.nth(n_plots - 1).wait_for(timeout=PAGE_TIMEOUT_MS)
    page.wait_for_timeout(500)  # vega renders asynchronously after inserting the canvas
    ink = page.eval_on_selector_all(".vega-embed canvas, .vega-embed svg.marks", INK_JS)
    assert len(ink) == n_plots, ink
    assert min(ink) > MIN_INK_PIXELS, ink
    assert left == [], f"requests left the machine: {left}"
    assert errors == []
    page.context.close()


@pytest.mark.slow
def test_report_page_keeps_the_run_table_in_its_own_scroll_box(report_data: Any, tmp_path: Path, browser: Any) -> None:
    out = tmp_path / "reports"
    write_report(report_data, out, Provenance("0" * 40, False))
    page, left, errors = offline_page(browser, width=1000)
    page.goto((out / "index.html").as_uri())
    box = page.locator("div.scroll", has=page.locator("table.runs"))
    assert box.count() == 1
    widths = page.evaluate(
        "() => { const b = document.querySelector('div.scroll');"
        " return [document.documentElement.scrollWidth, window.innerWidth, b.scrollWidth, b.clientWidth]; }"
    )
    page_width, viewport, table_width, box_width = widths
    assert page_width <= viewport, widths  # the page itself does not scroll sideways
    assert table_width > box_width, widths  # the wide run table scrolls inside its box
    assert left == [] and errors == []
    page.context.close()
    shutil.rmtree(out)
