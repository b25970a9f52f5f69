"""The report opens in headless Chromium with no console errors and no network access, and shows the table.

The report is written by the real pipeline (`dashboards.report.write_report`) from runs built in memory,
which skips creating an MLflow store (test_dashboards.py covers reading one).
"""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dashboards.browser import CHROMIUM, open_in_chromium
from dashboards.fetch import RunRecord, SweepRuns
from dashboards.report import write_report
from hiqc.schema import EVAL_TASK_METRICS, PROGRESS_METRIC

pytestmark = pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"no Chromium at {CHROMIUM} (apt-get install chromium)")

ANTMAZE, SCENE = "antmaze-large-navigate-v0", "scene-play-v0"
STEPS = (1, 500, 1000)


def trial(method, env, seed, final, status="FINISHED", variant="default"):
    histories = {}
    if status == "FINISHED":
        histories = {key: tuple((step, final * step / STEPS[-1]) for step in STEPS) for key in EVAL_TASK_METRICS}
    return RunRecord(
        run_id=f"{method}{env}{seed}{variant}",
        name=f"{method}/{env}/s{seed}",
        status=status,
        sweep="browser",
        method=method,
        env=env,
        seed=seed,
        variant=variant,
        axes={},
        git_commit="abc1234",
        versions={"mlflow": "3.18.0"},
        failure="loss became NaN" if status == "FAILED" else None,
        last_steps={key: STEPS[-1] for key in (*histories, PROGRESS_METRIC)},
        histories=histories,
    )


@pytest.fixture(scope="module")
def report_html(tmp_path_factory) -> Path:
    finals = {"gcbc": 0.2, "hiql": 0.5, "hiqc": 0.7}
    runs = [
        trial(method, env, seed, final + 0.03 * seed)
        for method, final in finals.items()
        for env in (ANTMAZE, SCENE)
        for seed in range(3)
        if (method, env, seed) != ("hiql", SCENE, 2)
    ]
    runs += [trial("hiql", SCENE, 2, 0.0, status="FAILED"), trial("gcbc", ANTMAZE, 3, 0.0, status="RUNNING")]
    runs += [trial("hiqc", env, seed, 0.4, variant="policy=gaussian") for env in (ANTMAZE, SCENE) for seed in range(2)]
    sweep = SweepRuns(
        experiment_name="browser",
        experiment_id="1",
        tracking_uri="sqlite:///unused.db",
        sweep_filter=None,
        runs=tuple(runs),
        untagged_run_ids=(),
        specs={"browser": "name: browser\n"},
    )
    return write_report(sweep, tmp_path_factory.mktemp("report"), n_resamples=1_000).html_path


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
    table = np.asarray(
        image.crop((int(box["x"]), int(box["y"]), int(box["x"] + box["width"]), int(box["y"] + box["height"])))
    )
    dark = np.mean(table < 128)
    assert 0.01 < dark < 0.5, f"the table's area looks blank or solid ({dark:.1%} dark pixels)"


def test_screenshot_can_be_cropped_to_the_top_of_the_page(report_html, tmp_path):
    screenshot = tmp_path / "top.png"
    check = open_in_chromium(report_html, screenshot, max_height=700)
    assert check.page_height > 700
    assert Image.open(screenshot).size == (1400, 700)


def test_console_errors_and_network_requests_are_reported(tmp_path):
    page = tmp_path / "broken.html"
    page.write_text(
        '<!doctype html><html><head><link rel="icon" href="data:,"></head><body>'
        '<img src="https://example.invalid/logo.png"><script>console.error("boom")</script>'
        "</body></html>"
    )
    errors = open_in_chromium(page).errors
    assert "console error: boom" in errors
    assert "network request blocked: https://example.invalid/logo.png" in errors


def blue_fraction(pixels: np.ndarray) -> float:
    """Share of pixels near matplotlib's tab:blue (31, 119, 180)."""
    return float(np.mean(np.abs(pixels.astype(int) - (31, 119, 180)).sum(axis=-1) < 60))


def test_single_task_figures_show_a_certain_improvement_and_an_uncut_title(tmp_path):
    """One task, HiQC above GCBC on every seed: P(HiQC > GCBC) = 1 with the interval [1, 1], which must
    still be drawn; and the learning curves' one panel is narrower than its title, which must not be cut."""
    runs = [
        trial(method, SCENE, seed, final + 0.01 * seed)
        for method, final in (("gcbc", 0.2), ("hiqc", 0.7))
        for seed in range(3)
    ]
    sweep = SweepRuns(
        experiment_name="one-task",
        experiment_id="1",
        tracking_uri="sqlite:///unused.db",
        sweep_filter=None,
        runs=tuple(runs),
        untagged_run_ids=(),
        specs={},
    )
    report = write_report(sweep, tmp_path / "report", n_resamples=200)
    screenshot = tmp_path / "page.png"
    check = open_in_chromium(report.html_path, screenshot)
    assert check.errors == ()
    page = np.asarray(Image.open(screenshot).convert("RGB"))

    def crop(stem):
        box = check.figure_boxes[f"figure-{stem}"]
        return page[int(box["y"]) : int(box["y"] + box["height"]), int(box["x"]) : int(box["x"] + box["width"])]

    improvement = crop("improvement")
    # The point at P = 1 sits right of the frame's inner edge and is drawn in blue.
    right = improvement[:, int(0.6 * improvement.shape[1]) :]
    assert blue_fraction(right) > 0.0005, "no mark at P = 1"
    curves = crop("learning_curves")
    title = curves[: int(0.18 * curves.shape[0])].mean(axis=-1) < 128
    columns = np.nonzero(title.any(axis=0))[0]
    assert columns.size and columns[0] > 2 and columns[-1] < title.shape[1] - 3, "the title touches the image edge"
