"""The paper's main table shipped in dashboards/ equals the paper's LaTeX cell for cell, and a report
`--against paper` sets it beside the measured table (table.md and report.html)."""

import html
import re
from pathlib import Path

import pytest

from dashboards.fetch import RunRecord, SweepRuns
from dashboards.names import ENV_DISPLAY_NAMES
from dashboards.paper import ABOVE, BELOW, REPRODUCED, compare_with_paper, load_paper_table
from dashboards.report import write_report
from hiqc.schema import EVAL_TASK_METRICS, PROGRESS_METRIC

PAPER_TEX = Path(__file__).resolve().parents[2] / "shared" / "paper" / "hiqc.tex"
# The paper's column headers, in its order, as registry method names.
PAPER_COLUMNS = {
    "BC": "gcbc",
    "QC": "qc",
    "HBC": "hgcbc",
    "HBCAC": "hgcbcac",
    "DQC": "dqc",
    "CRL": "crl",
    "GCIQL": "gciql",
    "HiQL": "hiql",
    "HiQC": "hiqc",
}
TASK_IDS = {name: env for env, name in ENV_DISPLAY_NAMES.items()}
ANTMAZE, POINTMAZE_MEDIUM = "antmaze-large-navigate-v0", "pointmaze-medium-navigate-v0"


def paper_tex_cells() -> dict[tuple[str, str], tuple[int, int, int]]:
    """(task, method) -> (mean, low, high) parsed from the LaTeX table labelled tab:main_results."""
    if not PAPER_TEX.is_file():
        pytest.skip(f"the paper's source {PAPER_TEX} is not present (it sits beside the repository, not in it)")
    tex = PAPER_TEX.read_text(encoding="utf-8")
    start = tex.index(r"\label{tab:main_results}")
    table = tex[start : tex.index(r"\end{tabular}", start)]
    header = re.search(r"\\textbf\{Task\}(.*?)\\\\", table).group(1)
    methods = [PAPER_COLUMNS[name] for name in re.findall(r"\\textbf\{([^}]*)\}", header)]
    cells = {}
    for line in table.splitlines():
        values = re.findall(r"\\res\{(\d+)\}\{(\d+),(\d+)\}", line)
        if not values:
            continue
        name = re.sub(r"\\textbf\{(.*)\}", r"\1", line.split("&")[0].strip())
        task = "overall" if name == "Overall" else TASK_IDS[name]
        assert len(values) == len(methods), line
        cells.update({(task, method): tuple(map(int, value)) for method, value in zip(methods, values)})
    return cells


def test_shipped_table_equals_the_papers_latex_cell_for_cell():
    tex = paper_tex_cells()
    paper = load_paper_table()
    shipped = {key: estimate for key, estimate in paper.cells.items()}
    shipped.update({("overall", method): estimate for method, estimate in paper.overall.items()})
    assert len(tex) == 90 and set(shipped) == set(tex)
    for key, (mean, low, high) in tex.items():
        estimate = shipped[key]
        assert (round(100 * estimate.value), round(100 * estimate.low), round(100 * estimate.high)) == (
            mean,
            low,
            high,
        ), key


def trial(method, env, seed, final):
    histories = {key: ((1000, final),) for key in EVAL_TASK_METRICS}
    return RunRecord(
        run_id=f"{method}{env}{seed}",
        name=f"{method}/{env}/s{seed}",
        status="FINISHED",
        sweep="against",
        method=method,
        env=env,
        seed=seed,
        variant="default",
        axes={},
        git_commit="abc",
        versions={},
        failure=None,
        last_steps={**{key: 1000 for key in histories}, PROGRESS_METRIC: 1000},
        histories=histories,
    )


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    # On antmaze-large the paper has HIQL 88 [86,89], HiQC 93 [92,94], GCBC 27 [24,30].
    finals = {"hiql": (0.87, 0.88, 0.89), "hiqc": (0.50, 0.52, 0.54), "gcbc": (0.60, 0.62, 0.64)}
    runs = [
        trial(method, env, seed, score)
        for method, scores in finals.items()
        for seed, score in enumerate(scores)
        for env in (ANTMAZE, POINTMAZE_MEDIUM)
    ]
    sweep = SweepRuns(
        experiment_name="against",
        experiment_id="1",
        tracking_uri="sqlite:///unused.db",
        sweep_filter=None,
        runs=tuple(runs),
        untagged_run_ids=(),
        specs={"against": "name: against\n"},
    )
    out = tmp_path_factory.mktemp("report")
    return write_report(sweep, out, n_resamples=1_000, against_paper=True)


def test_cells_get_the_papers_value_difference_and_verdict(report_dir):
    comparison = compare_with_paper(report_dir.main)
    by_method = {cell.method: cell for cell in comparison.cells}
    assert set(by_method) == {"gcbc", "hiql", "hiqc"} and {cell.env for cell in comparison.cells} == {ANTMAZE}
    assert [by_method[m].verdict for m in ("hiql", "hiqc", "gcbc")] == [REPRODUCED, BELOW, ABOVE]
    assert by_method["hiqc"].difference == pytest.approx(0.52 - 0.93)
    assert comparison.unknown_envs == (POINTMAZE_MEDIUM,)
    assert len(comparison.uncovered_envs) == 8 and ANTMAZE not in comparison.uncovered_envs
    assert comparison.inconsistent_overall == ("hiql",)
    hiql = next(item for item in comparison.overall if item.method == "hiql")
    # The sweep's tasks are not all the paper's: its Overall is not compared with the paper's.
    assert hiql.measured is None and hiql.paper_all_cells == pytest.approx(339 / 900)


def test_table_md_and_report_html_show_the_comparison(report_dir):
    markdown = (report_dir.out_dir / "table.md").read_text()
    page = html.unescape(report_dir.html_path.read_text())
    for text in (markdown, page):
        assert "HiQC: reproduced on 0 of 1 task, above on 0, below on 1" in text
        assert "HIQL: reproduced on 1 of 1 task, above on 0, below on 0" in text
        assert "GCBC: reproduced on 0 of 1 task, above on 1, below on 0" in text
        assert "The paper has no results on pointmaze-medium-navigate-v0: not compared." in text
        assert "The paper's Overall for HIQL is 42 as printed, but the mean of its own cells is 37.7." in text
        assert "not averaged in" in text and "antmaze-giant" in text
    assert "| HiQC | antmaze-large | 52 [50,54] | 93 [92,94] | -41.0 | * |" in markdown
    assert "| HIQL | antmaze-large | 88 [87,89] | 88 [86,89] | +0.0 |  |" in markdown
    assert 'id="figure-against_paper"' in page and "against_paper" in report_dir.figures
    assert (report_dir.out_dir / "plots" / "against_paper.svg").is_file()


def test_without_against_there_is_no_comparison(tmp_path, report_dir):
    report = write_report(
        SweepRuns("plain", "1", "sqlite:///unused.db", None, (trial("hiqc", ANTMAZE, 0, 0.5),), (), {}),
        tmp_path,
        n_resamples=100,
    )
    assert "Against the paper" not in (tmp_path / "table.md").read_text()
    assert "against_paper" not in report.figures
