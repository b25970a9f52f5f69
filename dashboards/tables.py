"""The paper's main table as Markdown, CSV, LaTeX and HTML, plus a long-form CSV of every cell.

Cells read like the paper's: success in percent, rounded half up to an integer, with the 95% CI in
brackets, `87 [81,92]`. The best cell of each task row (and of the Overall row) is bold, every cell
that ties with it at the shown precision too. A cell with fewer used seeds than expected says how many
it has, `87 [81,92] (n=3)`; a cell with none shows an em dash. The caption states the step selection,
the CI method, the number of resamples and the seed counts; the footer accounts for every expected
run: used in a mean, running, failed, killed, without an evaluation at the selected step, or missing.
"""

from __future__ import annotations

import csv
import html
import io
import math

from dashboards.aggregate import RUN_STATUSES, USED, Cell, Column, ResultTable
from dashboards.bootstrap import CONFIDENCE_LEVEL, Estimate
from dashboards.names import env_name

OVERALL = "Overall"
NO_VALUE = "—"


def percent(fraction: float) -> int:
    """Percent rounded half up (87.5 -> 88), after removing float noise (0.285 -> 28.5, not 28.4999)."""
    return math.floor(round(fraction * 100, 9) + 0.5)


def format_estimate(estimate: Estimate) -> str:
    return f"{percent(estimate.value)} [{percent(estimate.low)},{percent(estimate.high)}]"


def cell_text(cell: Cell | None) -> str:
    if cell is None or cell.estimate is None:
        return NO_VALUE
    text = format_estimate(cell.estimate)
    return text if len(cell.seeds) == cell.expected_seeds else f"{text} (n={len(cell.seeds)})"


def overall_text(estimate: Estimate | None) -> str:
    return NO_VALUE if estimate is None else format_estimate(estimate)


def bold_cells(table: ResultTable) -> set[tuple[str, Column]]:
    """(row, column) pairs shown bold: the best displayed mean of each row and all its ties.

    Rows are env ids and OVERALL. Ties are judged on the displayed (rounded) percent, so two cells
    that read the same are both bold.
    """
    rows: dict[str, dict[Column, Estimate]] = {
        env: {
            column: cell.estimate
            for column in table.columns
            if (cell := table.cell(env, column)) is not None and cell.estimate is not None
        }
        for env in table.envs
    }
    rows[OVERALL] = {column: estimate for column, estimate in table.overall.items() if estimate is not None}
    bold = set()
    for row, estimates in rows.items():
        if estimates:
            best = max(percent(estimate.value) for estimate in estimates.values())
            bold.update((row, column) for column, estimate in estimates.items() if percent(estimate.value) == best)
    return bold


def caption(table: ResultTable) -> str:
    return (
        f"Success rate (%) at {step_text(table)}, averaged over the five evaluation tasks of each environment, "
        f"then over seeds (FINISHED runs only). Brackets: {CONFIDENCE_LEVEL:.0%} CI, percentile "
        f"bootstrap over seeds with {table.n_resamples} resamples; {seed_count_text(table)}. "
        f"Overall: mean of the task means, its CI from resampling seeds within each task; shown only "
        f"for columns with a score on every task. Bold: best per row, ties at the shown precision "
        f"included."
    )


def step_text(table: ResultTable) -> str:
    """Which evaluation of each run the table holds."""
    if table.step == "final":
        steps = table.selected_steps
        if not steps:  # a table whose runs all failed or are missing (an environment's per-goal table)
            at = "no run finished"
        elif len(steps) == 1:
            at = f"step {steps[0]:,}"
        else:
            at = f"steps {steps[0]:,} to {steps[-1]:,}"
        when = f"the final evaluation of each run ({at})"
    elif table.step == "best":
        when = (
            "the best evaluation of each run over its history (optimistic: the checkpoint is "
            "picked on the same evaluations that are reported)"
        )
    else:
        when = f"the evaluation at step {table.step:,}"
    return when


def seed_count_text(table: ResultTable) -> str:
    counts = table.seed_counts
    if len(counts) == 1:
        (n_seeds,) = counts
        return f"{n_seeds} seed{'s' if n_seeds != 1 else ''} per cell"
    parts = ", ".join(
        f"{cells} cell{'s' if cells != 1 else ''} with {n}" for n, cells in sorted(counts.items(), reverse=True)
    )
    return f"seeds per cell: {parts} (cells marked n=… have fewer than expected)"


def status_text(table: ResultTable) -> str:
    """One line accounting for every expected run of the table."""
    totals = table.status_totals
    parts = [f"{totals[status]} {status}" for status in RUN_STATUSES if status == USED or totals[status]]
    return f"Runs: {sum(totals.values())} expected; " + ", ".join(parts) + "."


def grid(table: ResultTable, row_header: str = "Task") -> list[list[str]]:
    """The table as rows of strings, header first, without bold."""
    rows = [[row_header, *(column.label for column in table.columns)]]
    for env in table.envs:
        rows.append([env_name(env), *(cell_text(table.cell(env, column)) for column in table.columns)])
    rows.append([OVERALL, *(overall_text(table.overall[column]) for column in table.columns)])
    return rows


def to_markdown(
    table: ResultTable, caption_text: str | None = None, row_header: str = "Task", status_line: str | None = None
) -> str:
    bold = bold_cells(table)
    header, *body = grid(table, row_header)
    keys = [*table.envs, OVERALL]
    lines = [_markdown_row(header), "|" + "---|" * len(header)]
    for key, row in zip(keys, body):
        label = f"**{row[0]}**" if key == OVERALL else row[0]
        cells = [f"**{text}**" if (key, column) in bold else text for column, text in zip(table.columns, row[1:])]
        lines.append(_markdown_row([label, *cells]))
    return "\n".join([*lines, "", caption_text or caption(table), "", status_line or status_text(table), ""])


def to_csv(table: ResultTable, row_header: str = "Task") -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(grid(table, row_header))
    return buffer.getvalue()


def cells_csv(table: ResultTable) -> str:
    """Long form, one row per (task, column) and one for each column's Overall, with raw numbers."""
    bold = bold_cells(table)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(
        [
            "env",
            "method",
            "variant",
            "mean",
            "ci_low",
            "ci_high",
            "bold",
            "seeds",
            "scores",
            "steps",
            "expected_seeds",
            *RUN_STATUSES,
        ]
    )
    for env in table.envs:
        for column in table.columns:
            cell = table.cell(env, column)
            if cell is None:
                continue
            estimate = cell.estimate
            writer.writerow(
                [
                    env,
                    column.method,
                    column.variant,
                    *(("", "", "") if estimate is None else (estimate.value, estimate.low, estimate.high)),
                    (env, column) in bold,
                    " ".join(map(str, cell.seeds)),
                    " ".join(map(repr, cell.scores)),
                    " ".join(map(str, cell.steps)),
                    cell.expected_seeds,
                    *(cell.status_counts[status] for status in RUN_STATUSES),
                ]
            )
    for column in table.columns:
        estimate = table.overall[column]
        if estimate is not None:
            writer.writerow(
                [
                    OVERALL,
                    column.method,
                    column.variant,
                    estimate.value,
                    estimate.low,
                    estimate.high,
                    (OVERALL, column) in bold,
                    "",
                    "",
                    "",
                    "",
                    *("" for _ in RUN_STATUSES),
                ]
            )
    return buffer.getvalue()


def to_latex(
    table: ResultTable, caption_text: str | None = None, label: str = "tab:main-results", row_header: str = "Task"
) -> str:
    """A booktabs `table` environment with the caption."""
    bold = bold_cells(table)
    header, *body = grid(table, row_header)
    keys = [*table.envs, OVERALL]
    lines = [
        r"\begin{table}[t]",
        r"\centering",
        r"\caption{" + _latex_escape(caption_text or caption(table)) + "}",
        r"\label{" + label + "}",
        r"\resizebox{\textwidth}{!}{%",
        r"\begin{tabular}{l" + "c" * (len(header) - 1) + "}",
        r"\toprule",
        " & ".join(_latex_escape(text) for text in header) + r" \\",
        r"\midrule",
    ]
    for key, row in zip(keys, body):
        if key == OVERALL:
            lines.append(r"\midrule")
        cells = [_latex_cell(text, (key, column) in bold) for column, text in zip(table.columns, row[1:])]
        lines.append(" & ".join([_latex_escape(row[0]), *cells]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}}", r"\end{table}", ""]
    return "\n".join(lines)


def to_html(
    table: ResultTable, caption_text: str | None = None, row_header: str = "Task", status_line: str | None = None
) -> str:
    """An HTML <table> (no page around it); each cell's title lists its seeds and scores."""
    bold = bold_cells(table)
    header, *body = grid(table, row_header)
    keys = [*table.envs, OVERALL]
    out = [
        '<div class="scroll"><table class="results">',
        f"<caption>{html.escape(caption_text or caption(table))}</caption>",
        "<thead><tr>",
    ]
    out += [f"<th>{html.escape(text)}</th>" for text in header]
    out.append("</tr></thead><tbody>")
    for key, row in zip(keys, body):
        out.append('<tr class="overall">' if key == OVERALL else "<tr>")
        out.append(f'<th scope="row">{html.escape(row[0])}</th>')
        for column, text in zip(table.columns, row[1:]):
            content = html.escape(text)
            if (key, column) in bold:
                content = f"<strong>{content}</strong>"
            title = "" if key == OVERALL else _cell_title(table.cell(key, column))
            out.append(f'<td title="{html.escape(title)}">{content}</td>' if title else f"<td>{content}</td>")
        out.append("</tr>")
    out += ["</tbody>", "</table></div>", f'<p class="status">{html.escape(status_line or status_text(table))}</p>']
    return "\n".join(out)


def _cell_title(cell: Cell | None) -> str:
    if cell is None:
        return ""
    used = ", ".join(f"seed {seed}: {percent(score)}%" for seed, score in zip(cell.seeds, cell.scores))
    others = ", ".join(f"{n} {status}" for status, n in cell.status_counts.items() if status != USED and n)
    return "; ".join(part for part in (used, others) if part)


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(text.replace("|", r"\|") for text in cells) + " |"


def _latex_cell(text: str, is_bold: bool) -> str:
    text = "--" if text == NO_VALUE else _latex_escape(text)
    return rf"\textbf{{{text}}}" if is_bold else text


_LATEX_SPECIALS = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "…": r"\ldots{}",
    "—": "--",
}


def _latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIALS.get(char, char) for char in text)
