"""The report opens in headless Chromium with no console errors and no network access, and shows the table.

The report comes from a small synthetic sweep (dashboards.demo) in a real sqlite MLflow store, through
the same pipeline as `hiqc report`.
"""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dashboards.browser import CHROMIUM, open_in_chromium
from dashboards.demo import DemoSweep, write_demo_sweep
from dashboards.report import generate_report

pytestmark = pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"no Chromium at {CHROMIUM} (apt-get install chromium)")

ANTMAZE, SCENE = "antmaze-large-navigate-v0", "scene-play-v0"


@pytest.fixture(scope="module")
def report_html(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("browser")
    uri = f"sqlite:///{root}/mlflow.db"
    demo = DemoSweep(experiment="browser-demo", methods=("gcbc", "hiql", "hiqc"), envs=(ANTMAZE, SCENE), seeds=(0, 1),
                     eval_every=250_000, log_every=250_000, sensitivity=False,
                     running=(("gcbc", SCENE, 1),), failed=(("hiql", ANTMAZE, 0),), missing=())
    write_demo_sweep(uri, demo)
    return generate_report("browser-demo", root / "report", tracking_uri=uri, n_resamples=1_000).html_path


def test_report_renders_the_table_without_console_errors(report_html, tmp_path):
    screenshot = tmp_path / "report.png"
    check = open_in_chromium(report_html, screenshot)
    assert check.errors == ()
    assert check.table_box is not None and check.table_box["width"] > 300 and check.table_box["height"] > 80
    for text in ("Task", "GCBC", "HIQL", "HiQC", "antmaze-large", "scene-play", "Overall"):
        assert text in check.table_text

    image = Image.open(screenshot).convert("L")
    assert image.size[1] == check.page_height
    box = check.table_box
    table = np.asarray(image.crop((int(box["x"]), int(box["y"]), int(box["x"] + box["width"]),
                                   int(box["y"] + box["height"]))))
    dark = np.mean(table < 128)
    assert 0.01 < dark < 0.5, f"the table's area looks blank or solid ({dark:.1%} dark pixels)"


def test_screenshot_can_be_cropped_to_the_top_of_the_page(report_html, tmp_path):
    screenshot = tmp_path / "top.png"
    check = open_in_chromium(report_html, screenshot, max_height=700)
    assert check.page_height > 700
    assert Image.open(screenshot).size == (1400, 700)


def test_console_errors_and_network_requests_are_reported(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text('<!doctype html><html><head><link rel="icon" href="data:,"></head><body>'
                    '<img src="https://example.invalid/logo.png"><script>console.error("boom")</script>'
                    "</body></html>")
    errors = open_in_chromium(page).errors
    assert "console error: boom" in errors
    assert "network request blocked: https://example.invalid/logo.png" in errors
