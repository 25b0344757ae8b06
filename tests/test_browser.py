"""What a user sees, in a real browser: MLflow's own UI over a store the harness wrote, and the
committed reports' HTML, in headless Chromium (Debian's package) driven by Playwright.

Needs /usr/bin/chromium (or BENCH_CHROMIUM) and the playwright package (`.[test]`); .ci/run installs
Chromium. Without them the tests are skipped with the reason, unless BENCH_REQUIRE_SERVICES=1.
BENCH_SCREENSHOTS=DIR saves each page the UI tests looked at (docs/ui/ was made so).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from bench.tracking.uris import ui_url
from conftest import LOGGED, MLFLOW_SERVER_ENV, QUICK, free_port, run_cli, unavailable

pytestmark = pytest.mark.xdist_group("test_browser")  # its module fixtures are made once: one pytest-xdist worker runs the whole file

SHOTS = os.environ.get("BENCH_SCREENSHOTS")  # a folder: each UI test also saves its page there as PNG
REPORTS = sorted((Path(__file__).resolve().parents[1] / "reports").glob("*/report.html"))
# As the machine's notes say: without the background-networking flags Chromium keeps dialling out.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def browser():
    executable = os.environ.get("BENCH_CHROMIUM", "/usr/bin/chromium")
    if not Path(executable).is_file():
        unavailable("Chromium", f"Chromium is not installed at {executable}: apt-get install -y chromium, or run .ci/services.sh")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        unavailable("Chromium", "playwright is not installed: pip install -e '.[test]'")
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    """A finished afa run in a SQLite store, served by `mlflow server` on loopback: (url, run)."""
    workdir = tmp_path_factory.mktemp("ui")
    result = run_cli(["model=afa", *QUICK, *LOGGED], workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    uri = f"sqlite:///{workdir / 'mlflow.db'}"
    client = MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("bench").experiment_id])
    port = free_port()
    command = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    process = subprocess.Popen(command, cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True, env={**os.environ, **MLFLOW_SERVER_ENV})
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                urllib.request.urlopen(url + "/health", timeout=2).close()
                break
            except OSError:
                assert process.poll() is None and time.monotonic() < deadline, "mlflow server did not come up"
                time.sleep(0.5)
        yield url, run
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:  # its graceful shutdown outlasted 30 s on 2 cores shared with 5 trainings
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=10)


def shot(page, name: str) -> None:
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / f"{name}.png"))


def test_the_run_page_shows_the_run_its_source_and_its_datasets(browser, ui):
    url, run = ui
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(ui_url(url, run.info.experiment_id, run.info.run_id))  # the link `python -m bench` prints
    page.get_by_text("Datasets", exact=True).wait_for(timeout=60_000)
    page.get_by_text(f"minimal ({run.inputs.dataset_inputs[0].dataset.digest})").wait_for(timeout=30_000)
    page.get_by_text("__main__.py").first.wait_for()  # mlflow.source.name
    page.get_by_text(run.data.tags["mlflow.source.git.commit"][:7]).first.wait_for()
    page.get_by_text("test/mse", exact=True).first.wait_for(timeout=30_000)
    shot(page, "run")


def test_the_run_charts_its_per_step_curve(browser, ui):
    url, run = ui
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(ui_url(url, run.info.experiment_id, run.info.run_id).replace("?", "/model-metrics?"))
    search = page.get_by_placeholder("Search metric charts")
    search.wait_for(timeout=60_000)
    search.fill("test/mse_t")
    page.get_by_text(f"{run.info.run_name} (test/mse_t)").wait_for(timeout=30_000)  # the line chart's legend
    page.get_by_text("Step", exact=True).first.wait_for(timeout=30_000)  # the x axis: over steps t, not one bar
    shot(page, "run-charts")


def test_the_runs_view_lists_the_run_as_model_training(browser, ui):
    url, run = ui
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(ui_url(url, run.info.experiment_id))
    page.get_by_text(run.info.run_name, exact=True).wait_for(timeout=60_000)
    page.get_by_text("minimal (", exact=False).first.wait_for(timeout=30_000)  # the Dataset column
    assert page.get_by_text("Send your first trace").count() == 0  # not the GenAI onboarding page
    shot(page, "runs")
    page.goto(ui_url(url, run.info.experiment_id).replace("/runs?", "/models?"))  # the logged model, from its run
    page.get_by_text(run.info.run_name, exact=True).wait_for(timeout=60_000)
    shot(page, "models")
    if SHOTS:  # for the record: the bare experiment address opens the browser's last workflow (GenAI by default)
        page.goto(f"{url}/#/experiments/{run.info.experiment_id}")
        page.wait_for_timeout(5000)
        shot(page, "experiment-without-the-link")


@pytest.mark.parametrize("report", REPORTS, ids=[path.parent.name for path in REPORTS])
def test_committed_report_html_shows_its_images(browser, report):
    page = browser.new_page()
    page.goto(report.as_uri())
    page.wait_for_load_state("load")
    images = page.eval_on_selector_all("img", "images => images.map(i => [i.getAttribute('alt') || i.src.slice(0, 40), i.complete && i.naturalWidth > 0])")
    assert images, f"{report} has no images"
    assert [name for name, shown in images if not shown] == [], f"images that do not load in {report}"
