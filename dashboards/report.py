"""Everything `hiqc report` writes: the tables, the figures, and one self-contained report.html.

Output directory layout::

    table.md  table.csv  table.tex   the paper's table (see dashboards.tables); with `--against paper`,
                                     table.md also holds the comparison with the paper (dashboards.paper)
    cells.csv                        every cell as raw numbers, with seeds and run statuses
    goals.md  goals.csv  goals.tex   success on each goal of each environment (see dashboards.goals)
    plots/<name>.png, plots/<name>.svg
    report.html                      the table, the figures (embedded), the runs and the provenance

All of it is rendered into a hidden staging folder inside the output directory first and moved into
place only once everything has been rendered, report.html last; an error leaves the previous outputs (or
nothing) behind, never a half-written set.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from matplotlib.figure import Figure

from dashboards.aggregate import ResultTable, StepSelection, build_table
from dashboards.bootstrap import DEFAULT_BOOTSTRAP_SEED, DEFAULT_RESAMPLES
from dashboards.curves import learning_curves, sensitivity_curves
from dashboards.export import check_export_directory, write_export
from dashboards.fetch import SweepRuns, load_runs
from dashboards.goals import goal_tables, goals_csv, goals_latex, goals_markdown
from dashboards.names import axis_name
from dashboards.paper import PaperComparison, compare_with_paper
from dashboards.paper import to_markdown as paper_markdown
from dashboards.plots import (
    GAUSSIAN_POLICY,
    aggregate_figure,
    improvement_figure,
    learning_curves_figure,
    paper_figure,
    policy_ablation_figure,
    save_figure,
    sensitivity_figure,
)
from dashboards.report_html import report_page
from dashboards.suite_metrics import SuiteSummary, summarize
from dashboards.tables import cells_csv, to_csv, to_latex, to_markdown
from orchestration.embedded_tracking import EmbeddedTracking

REPORT_FILE = "report.html"
PLOTS_DIR = "plots"
TABLE_FILES = ("table.md", "table.csv", "table.tex", "cells.csv", "goals.md", "goals.csv", "goals.tex")


@dataclass(frozen=True)
class Report:
    """What was written, for the command's summary line."""

    out_dir: Path
    html_path: Path
    table: ResultTable  # every column: the default variants and any ablation or grid variants
    main: ResultTable  # the columns of table.md: the default variants (all columns if the sweep has none)
    figures: tuple[str, ...]  # stems of plots/<stem>.png|svg


def generate_report(
    experiment: str,
    out_dir: Path,
    tracking_uri: str | None = None,
    step: StepSelection = "final",
    sweep: str | None = None,
    n_resamples: int = DEFAULT_RESAMPLES,
    bootstrap_seed: int = DEFAULT_BOOTSTRAP_SEED,
    against_paper: bool = False,
    cache_dir: Path | None = None,
    export: Path | None = None,
    force: bool = False,
    embedded: EmbeddedTracking | None = None,
) -> Report:
    """Read the sweep from MLflow (`tracking_uri`, or a sweep's `embedded` tracking, through the results
    cache in `cache_dir`: see `load_runs`) and write
    the report into `out_dir`, and its raw data into `export` if given (see `dashboards.export`; `force`
    replaces an export directory that holds something). Raises HiqcError on bad input."""
    if export is not None:
        check_export_directory(export, force)
    runs = load_runs(experiment, tracking_uri, sweep, cache_dir, embedded)
    return write_report(runs, out_dir, step, n_resamples, bootstrap_seed, against_paper, export, force)


def write_report(
    sweep: SweepRuns,
    out_dir: Path,
    step: StepSelection = "final",
    n_resamples: int = DEFAULT_RESAMPLES,
    bootstrap_seed: int = DEFAULT_BOOTSTRAP_SEED,
    against_paper: bool = False,
    export: Path | None = None,
    force: bool = False,
) -> Report:
    """Aggregate `sweep` and write every output into `out_dir` (created if needed); with `against_paper`,
    the paper's main table beside the measured one (table.md, report.html and a figure); with `export`,
    the raw data there."""
    table = build_table(sweep, step, n_resamples, bootstrap_seed)
    main = table.select(table.default_columns) if table.default_columns else table
    variants = _variants_table(table) if table.default_columns and table.variant_columns else None
    summary = summarize(main)
    paper = compare_with_paper(main) if against_paper else None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".report-partial-", dir=out_dir))
    try:
        figures = _render_figures(sweep, table, main, summary, paper, staging / PLOTS_DIR)
        markdown = to_markdown(main) + ("\n" + paper_markdown(paper) if paper else "")
        goals = goal_tables(sweep, main)
        texts = (markdown, to_csv(main), to_latex(main), cells_csv(table))
        texts += (goals_markdown(goals), goals_csv(goals), goals_latex(goals))
        for name, text in zip(TABLE_FILES, texts, strict=True):
            (staging / name).write_text(text, encoding="utf-8")
        page = report_page(sweep, table, main, goals, variants, summary, paper, figures, staging / PLOTS_DIR)
        (staging / REPORT_FILE).write_text(page, encoding="utf-8")
        _publish(staging, out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if export is not None:
        write_export(sweep, table, main, export, force)
    return Report(out_dir, out_dir / REPORT_FILE, table, main, tuple(stem for stem, _, _ in figures))


def _variants_table(table: ResultTable) -> ResultTable:
    """The ablation and grid columns next to their method's default column, on the tasks they ran on."""
    methods = {column.method for column in table.variant_columns}
    envs = {env for env, column in table.cells if not column.is_default}
    return table.select([column for column in table.columns if column.method in methods], envs)


def _render_figures(
    sweep: SweepRuns,
    table: ResultTable,
    main: ResultTable,
    summary: SuiteSummary,
    paper: PaperComparison | None,
    plots_dir: Path,
) -> list[tuple[str, str, str]]:
    """Save every figure the sweep has data for; returns (stem, heading, caption) of each."""
    plots_dir.mkdir()
    sensitivity = sensitivity_curves(sweep, table.step, table.n_resamples, table.bootstrap_seed)
    candidates: list[tuple[str, str, str, Figure | None]] = [
        (
            "aggregate",
            "Aggregated performance",
            "Mean success over tasks (the Overall row) and interquartile mean over all (seed, task) scores, "
            "with 95% stratified-bootstrap CIs (seeds resampled within each task).",
            aggregate_figure(main, summary),
        ),
        (
            "improvement",
            "Probability of improvement",
            "Probability that a random seed of the reference method beats a random seed of the baseline on a "
            "random task (ties count half), with its 95% stratified-bootstrap CI; 0.5 means no difference.",
            improvement_figure(summary),
        ),
        (
            "learning_curves",
            "Learning curves",
            "Success over the five evaluation tasks at every evaluation of the FINISHED runs of the main "
            "table's methods.",
            learning_curves_figure(main, learning_curves(sweep)),
        ),
    ]
    if paper is not None:
        candidates.append(
            (
                "against_paper",
                "Measured against the paper",
                "Each point is one (method, task) cell of the main table: the paper's mean (x) against the "
                "measured mean (y), with both 95% CIs; on the dashed line they agree.",
                paper_figure(paper),
            )
        )
    for axis in sorted({curve.axis for curve in sensitivity}):
        candidates.append(
            (
                f"sensitivity_{axis}",
                f"Sensitivity to {axis_name(axis)}",
                f"Runs tagged hiqc.axis.{axis}, at the table's step selection.",
                sensitivity_figure(sensitivity, axis),
            )
        )
    candidates.append(
        (
            "policy_ablation",
            "Policy ablation: flow vs Gaussian",
            f"HiQC runs with variant {GAUSSIAN_POLICY.variant} against the default (flow) policy, on "
            f"the tasks that have both.",
            policy_ablation_figure(table),
        )
    )
    rendered = []
    for stem, heading, caption, figure in candidates:
        if figure is not None:
            save_figure(figure, plots_dir, stem)
            rendered.append((stem, heading, caption))
    return rendered


def _publish(staging: Path, out_dir: Path) -> None:
    """Move the rendered outputs over the previous ones; report.html goes last and marks completion."""
    (out_dir / REPORT_FILE).unlink(missing_ok=True)
    previous_plots = out_dir / PLOTS_DIR
    if previous_plots.exists():
        os.replace(previous_plots, staging / "previous-plots")  # removed with the staging folder
    os.replace(staging / PLOTS_DIR, previous_plots)
    for name in TABLE_FILES:
        os.replace(staging / name, out_dir / name)
    os.replace(staging / REPORT_FILE, out_dir / REPORT_FILE)
