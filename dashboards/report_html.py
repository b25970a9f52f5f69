"""report.html: the tables, the figures (embedded as PNG), the runs and the provenance of a sweep, in one
self-contained page that makes no network request."""

from __future__ import annotations

import base64
import html
import struct
from collections import Counter, defaultdict
from datetime import UTC, datetime
from pathlib import Path

from dashboards.aggregate import RUN_STATUSES, USED, ResultTable
from dashboards.fetch import SweepRuns
from dashboards.goals import GoalTable, goals_html
from dashboards.names import env_name
from dashboards.paper import PaperComparison
from dashboards.paper import to_html as paper_html
from dashboards.pictures import pictures_html
from dashboards.plots import GAUSSIAN_POLICY, PNG_DPI
from dashboards.suite_metrics import SuiteSummary
from dashboards.tables import format_estimate, seed_count_text, status_text, to_html

CSS_PIXELS_PER_INCH = 100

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


def report_page(
    sweep: SweepRuns,
    table: ResultTable,
    main: ResultTable,
    goals: list[GoalTable],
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
        '<section id="goals"><h2>Success per goal</h2>',
        goals_html(goals),
        "</section>",
        '<section id="aggregate-metrics"><h2>Aggregate metrics across tasks</h2>',
        _summary_html(summary),
        "</section>",
        '<section id="episodes"><h2>What the agents did</h2>',
        pictures_html(sweep, main),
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
