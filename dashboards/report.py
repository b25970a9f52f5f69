"""Everything `hiqc report` writes: the tables, the figures, and one self-contained report.html.

Output directory layout::

    table.md  table.csv  table.tex   the paper's table (see dashboards.tables); with `--against paper`,
                                     table.md also holds the comparison with the paper (dashboards.paper)
    cells.csv                        every cell as raw numbers, with seeds and run statuses
    plots/<name>.png, plots/<name>.svg
    report.html                      the table, the figures (embedded), the runs and the provenance

All of it is rendered into a hidden staging folder inside the output directory first and moved into
place only once everything has been rendered, report.html last; an error leaves the previous outputs (or
nothing) behind, never a half-written set.
"""

from __future__ import annotations

import base64
import html
import os
import shutil
import struct
import tempfile
from collections import Counter, defaultdict
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from matplotlib.figure import Figure

from dashboards.aggregate import (
    RUN_STATUSES,
    USED,
    ResultTable,
    StepSelection,
    build_table,
    learning_curves,
    sensitivity_curves,
)
from dashboards.bootstrap import DEFAULT_BOOTSTRAP_SEED, DEFAULT_RESAMPLES
from dashboards.fetch import SweepRuns, load_runs
from dashboards.names import axis_name, env_name
from dashboards.paper import PaperComparison, compare_with_paper
from dashboards.paper import to_html as paper_html
from dashboards.paper import to_markdown as paper_markdown
from dashboards.plots import (
    GAUSSIAN_POLICY,
    PNG_DPI,
    aggregate_figure,
    improvement_figure,
    learning_curves_figure,
    paper_figure,
    policy_ablation_figure,
    save_figure,
    sensitivity_figure,
)
from dashboards.suite_metrics import SuiteSummary, summarize
from dashboards.tables import (
    cells_csv,
    format_estimate,
    seed_count_text,
    status_text,
    to_csv,
    to_html,
    to_latex,
    to_markdown,
)

REPORT_FILE = "report.html"
PLOTS_DIR = "plots"
TABLE_FILES = ("table.md", "table.csv", "table.tex", "cells.csv")
CSS_PIXELS_PER_INCH = 100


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
) -> Report:
    """Read the sweep from MLflow and write the report into `out_dir`. Raises HiqcError on bad input."""
    runs = load_runs(experiment, tracking_uri, sweep)
    return write_report(runs, out_dir, step, n_resamples, bootstrap_seed, against_paper)


def write_report(
    sweep: SweepRuns,
    out_dir: Path,
    step: StepSelection = "final",
    n_resamples: int = DEFAULT_RESAMPLES,
    bootstrap_seed: int = DEFAULT_BOOTSTRAP_SEED,
    against_paper: bool = False,
) -> Report:
    """Aggregate `sweep` and write every output into `out_dir` (created if needed); with `against_paper`,
    the paper's main table beside the measured one (table.md, report.html and a figure)."""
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
        for name, text in zip(TABLE_FILES, (markdown, to_csv(main), to_latex(main), cells_csv(table))):
            (staging / name).write_text(text, encoding="utf-8")
        page = _report_html(sweep, table, main, variants, summary, paper, figures, staging / PLOTS_DIR)
        (staging / REPORT_FILE).write_text(page, encoding="utf-8")
        _publish(staging, out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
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


_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; margin: 2rem auto;
       max-width: 1500px; padding: 0 1.5rem; color: #1d1d1f; line-height: 1.45; }
h1 { font-size: 1.6rem; margin-bottom: 0.2rem; } h2 { font-size: 1.25rem; margin-top: 2.2rem;
     border-bottom: 1px solid #ddd; padding-bottom: 0.2rem; } h3 { font-size: 1.05rem; }
.meta { color: #555; margin-top: 0; }
table { border-collapse: collapse; font-size: 0.9rem; margin: 0.6rem 0; }
th, td { padding: 0.3rem 0.55rem; border-bottom: 1px solid #e3e3e3; text-align: center; white-space: nowrap; }
thead th { border-bottom: 2px solid #333; } tbody th { text-align: left; font-weight: 600; }
tr.overall th, tr.overall td { border-top: 2px solid #333; }
table.results strong { font-weight: 800; } table.results td strong { color: #000; }
caption { caption-side: bottom; text-align: left; color: #555; font-size: 0.82rem; padding-top: 0.5rem;
          white-space: normal; max-width: 1100px; }
td.left, th.left { text-align: left; white-space: normal; }
.status { color: #333; } .note { color: #555; font-size: 0.9rem; }
figure { margin: 1rem 0; } figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.85rem; }
pre { background: #f6f8fa; padding: 0.8rem; white-space: pre-wrap; font-size: 0.8rem; border-radius: 4px; }
.scroll { overflow-x: auto; }
"""


def _report_html(
    sweep: SweepRuns,
    table: ResultTable,
    main: ResultTable,
    variants: ResultTable | None,
    summary: SuiteSummary,
    paper: PaperComparison | None,
    figures: list[tuple[str, str, str]],
    plots_dir: Path,
) -> str:
    title = f"hiqc report: {sweep.experiment_name}"
    generated = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    parts = [
        "<!doctype html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        '<link rel="icon" href="data:,">',  # no favicon request: the page must not touch the network
        f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="meta">Experiment {_code(sweep.experiment_name)} ({_code(sweep.experiment_id)}) at '
        f"{_code(sweep.tracking_uri)}"
        + (f", sweep {_code(sweep.sweep_filter)}" if sweep.sweep_filter else "")
        + f"; step selection {_code(str(table.step))}; generated {generated}.</p>",
        '<section id="results"><h2>Main results</h2>',
        to_html(main),
        "</section>",
        *(
            ('<section id="against-paper"><h2>Against the paper</h2>', paper_html(paper), "</section>")
            if paper is not None
            else ()
        ),
        *(
            ('<section id="variants"><h2>Variants (ablations and grid points)</h2>', to_html(variants), "</section>")
            if variants is not None
            else ()
        ),
        '<section id="aggregate-metrics"><h2>Aggregate metrics across tasks</h2>',
        _summary_html(summary),
        "</section>",
        '<section id="figures"><h2>Figures</h2>',
        _figures_html(figures, plots_dir, table),
        "</section>",
        '<section id="runs"><h2>Runs</h2>',
        _runs_html(sweep, table),
        "</section>",
        '<section id="provenance"><h2>Provenance</h2>',
        _provenance_html(sweep, table),
        "</section>",
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"


def _summary_html(summary: SuiteSummary) -> str:
    if not summary.iqm:
        return '<p class="note">No column has a score on every task, so no aggregate metric is computed.</p>'
    reference = summary.reference.label if summary.reference else None
    header = ["Method", "IQM (%)"] + ([f"P({reference} &gt; method)"] if reference else [])
    rows = []
    for column, iqm in summary.iqm.items():
        cells = [html.escape(column.label), format_estimate(iqm)]
        if reference:
            improvement = summary.improvement.get(column)
            cells.append(
                "reference"
                if improvement is None
                else f"{improvement.value:.2f} [{improvement.low:.2f},{improvement.high:.2f}]"
            )
        rows.append(cells)
    parts = [_simple_table(header, rows, escape_header=False)]
    notes = [
        f"Over the {len(summary.envs)} tasks of the table; 95% CIs from a stratified bootstrap with "
        f"{summary.n_resamples} resamples (seeds resampled within each task)."
    ]
    if summary.left_out:
        notes.append("Left out (no score on some task): " + ", ".join(c.label for c in summary.left_out) + ".")
    if reference is None:
        notes.append("No probability of improvement: HiQC (default variant) has no score on every task.")
    parts.append(f'<p class="note">{html.escape(" ".join(notes))}</p>')
    return "\n".join(parts)


def _figures_html(figures: list[tuple[str, str, str]], plots_dir: Path, table: ResultTable) -> str:
    parts = []
    for stem, heading, caption in figures:
        png = (plots_dir / f"{stem}.png").read_bytes()
        width = _png_width(png) * CSS_PIXELS_PER_INCH // PNG_DPI  # every figure at the same scale
        parts.append(
            f'<figure id="figure-{stem}"><h3>{html.escape(heading)}</h3>'
            f'<img alt="{html.escape(heading)}" width="{width}" '
            f'src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'
            f"<figcaption>{html.escape(caption)} Files: plots/{stem}.png, plots/{stem}.svg."
            f"</figcaption></figure>"
        )
    drawn = {stem for stem, _, _ in figures}
    absent = []
    if not any(stem.startswith("sensitivity_") for stem in drawn):
        absent.append("no sensitivity curves: no run has an hiqc.axis.chunk_size or hiqc.axis.subgoal_steps tag")
    if "policy_ablation" not in drawn:
        absent.append(f"no policy ablation: no task has scores for both HiQC and HiQC ({GAUSSIAN_POLICY.variant})")
    if absent:
        parts.append('<p class="note">' + html.escape("; ".join(absent).capitalize() + ".") + "</p>")
    return "\n".join(parts)


def _runs_html(sweep: SweepRuns, table: ResultTable) -> str:
    header = ["Method", *RUN_STATUSES, "Seeds used"]
    rows = []
    for column in table.columns:
        counts, seeds = Counter(), set()
        for env in table.envs:
            cell = table.cell(env, column)
            if cell is not None:
                counts.update(cell.status_counts)
                seeds.update(cell.seeds)
        rows.append(
            [
                html.escape(column.label),
                *(str(counts[status]) for status in RUN_STATUSES),
                " ".join(map(str, sorted(seeds))),
            ]
        )
    parts = [
        f'<p class="status">{html.escape(status_text(table))} Only "{USED}" runs enter the means; '
        f"missing means no MLflow run exists for an expected (task, seed).</p>",
        _simple_table(header, rows),
    ]
    if table.issues:
        issue_rows = [
            [
                html.escape(issue.run.name),
                html.escape(issue.status),
                _code(issue.run.run_id),
                html.escape(issue.detail),
            ]
            for issue in table.issues
        ]
        parts.append("<h3>Runs not in the table</h3>")
        parts.append(_simple_table(["Run", "Status", "Run id", "Why"], issue_rows, left_columns=(0, 3)))
    missing = [
        [html.escape(column.label), html.escape(env_name(env)), " ".join(map(str, cell.missing_seeds))]
        for env in table.envs
        for column in table.columns
        if (cell := table.cell(env, column)) is not None and cell.missing_seeds
    ]
    if missing:
        parts.append("<h3>Missing runs (no MLflow run)</h3>")
        parts.append(_simple_table(["Method", "Task", "Seeds"], missing))
    if sweep.untagged_run_ids:
        parts.append(
            f'<p class="note">{len(sweep.untagged_run_ids)} run(s) of the experiment have no '
            f"hiqc.method/env/seed tags and are not part of the sweep: "
            + ", ".join(_code(run_id) for run_id in sweep.untagged_run_ids)
            + ".</p>"
        )
    return "\n".join(parts)


def _provenance_html(sweep: SweepRuns, table: ResultTable) -> str:
    commits = Counter(run.git_commit or "(no hiqc.git_commit tag)" for run in sweep.runs)
    versions: dict[str, Counter] = defaultdict(Counter)
    for run in sweep.runs:
        for package, version in run.versions.items():
            versions[package][version] += 1
    parts = [
        "<h3>Git commits</h3>",
        _simple_table(["Commit", "Runs"], [[_code(commit), str(n)] for commit, n in commits.most_common()]),
        "<h3>Package versions</h3>",
        _simple_table(
            ["Package", "Version (runs)"],
            [
                [
                    html.escape(package),
                    html.escape(", ".join(f"{version} ({n})" for version, n in counts.most_common())),
                ]
                for package, counts in sorted(versions.items())
            ],
        )
        if versions
        else '<p class="note">No run has an hiqc.versions tag.</p>',
        "<h3>Seeds</h3>",
        f'<p class="note">{html.escape(seed_count_text(table).capitalize())}; the seeds each method used are '
        f"listed under Runs.</p>",
    ]
    for sweep_name in sorted({*sweep.specs, *sweep.spec_problems}):
        parts.append(f"<h3>Sweep spec: {html.escape(sweep_name or '(untagged sweep)')}</h3>")
        if sweep_name in sweep.specs:
            parts.append(f"<pre>{html.escape(sweep.specs[sweep_name])}</pre>")
        else:
            parts.append(f'<p class="note">{html.escape(sweep.spec_problems[sweep_name])}</p>')
    return "\n".join(parts)


def _png_width(png: bytes) -> int:
    """Width in pixels from the PNG header (the IHDR chunk comes first: bytes 16-19)."""
    return struct.unpack(">I", png[16:20])[0]


def _simple_table(
    header: list[str], rows: list[list[str]], escape_header: bool = True, left_columns: tuple[int, ...] = (0,)
) -> str:
    """Rows are already HTML-escaped."""

    def cell(tag: str, index: int, content: str) -> str:
        return f'<{tag} class="left">{content}</{tag}>' if index in left_columns else f"<{tag}>{content}</{tag}>"

    head = "".join(cell("th", index, html.escape(text) if escape_header else text) for index, text in enumerate(header))
    body = "".join(
        "<tr>" + "".join(cell("td", index, text) for index, text in enumerate(row)) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _code(text: str) -> str:
    return f"<code>{html.escape(text)}</code>"
