"""Per-task differences between two columns of a table, with bootstrap CIs (`hiqc compare`).

The difference on a task is mean(A) - mean(B) over seeds; its interval resamples A's seeds and B's
seeds independently (seeds are not paired across methods). The Overall difference is the mean of the
per-task differences over the tasks both columns have scores on, its interval resampling seeds within
each task of each column.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dashboards.aggregate import Cell, Column, ResultTable
from dashboards.bootstrap import Estimate, bootstrap_ci, difference_of_means, mean_of_means
from dashboards.names import env_name
from dashboards.tables import NO_VALUE, cell_text, percent
from hiqc.errors import fail


@dataclass(frozen=True)
class TaskDifference:
    env: str
    first: Cell | None
    second: Cell | None
    difference: Estimate | None  # None unless both columns have a score on the task


@dataclass(frozen=True)
class Comparison:
    first: Column
    second: Column
    tasks: tuple[TaskDifference, ...]
    overall: Estimate | None  # over the tasks where both have scores
    n_common_tasks: int
    n_resamples: int


def mean_difference_over_tasks(*first_then_second: np.ndarray, axis: int = -1) -> np.ndarray:
    """Mean over tasks of mean(A) - mean(B); takes A's per-task samples, then B's, same task order."""
    n_tasks = len(first_then_second) // 2
    return mean_of_means(*first_then_second[:n_tasks], axis=axis) - mean_of_means(
        *first_then_second[n_tasks:], axis=axis
    )


def compare_columns(table: ResultTable, first: Column, second: Column) -> Comparison:
    for column in (first, second):
        if column not in table.columns:
            known = ", ".join(known_column.method for known_column in table.default_columns) or "none"
            fail(f"method {column.method!r} has no {column.variant} runs in this sweep (methods: {known})")
    tasks, common = [], []
    for env in table.envs:
        first_cell, second_cell = table.cell(env, first), table.cell(env, second)
        difference = None
        if first_cell and second_cell and first_cell.scores and second_cell.scores:
            difference = bootstrap_ci(
                (first_cell.scores, second_cell.scores), difference_of_means, table.n_resamples, table.bootstrap_seed
            )
            common.append((first_cell.scores, second_cell.scores))
        tasks.append(TaskDifference(env, first_cell, second_cell, difference))
    overall = None
    if common:
        overall = bootstrap_ci(
            [a for a, _ in common] + [b for _, b in common],
            mean_difference_over_tasks,
            table.n_resamples,
            table.bootstrap_seed,
        )
    return Comparison(first, second, tuple(tasks), overall, len(common), table.n_resamples)


def format_comparison(comparison: Comparison) -> str:
    """A plain-text table; differences in percentage points, '*' where the CI excludes zero."""
    header = [
        "Task",
        comparison.first.label,
        comparison.second.label,
        f"{comparison.first.label} - {comparison.second.label}",
    ]
    rows = [header]
    for task in comparison.tasks:
        rows.append(
            [env_name(task.env), cell_text(task.first), cell_text(task.second), difference_text(task.difference)]
        )
    rows.append([f"Overall ({comparison.n_common_tasks} tasks)", "", "", difference_text(comparison.overall)])
    widths = [max(len(row[index]) for row in rows) for index in range(len(header))]
    lines = ["  ".join(text.ljust(width) for text, width in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * width for width in widths))
    lines.append("")
    lines.append(
        f"Differences in percentage points with 95% percentile-bootstrap CIs ({comparison.n_resamples} "
        f"resamples, seeds resampled independently per method and task); * marks a CI that "
        f"excludes 0."
    )
    return "\n".join(lines)


def difference_text(estimate: Estimate | None) -> str:
    """A difference in percentage points with its CI, `+5 [+2,+8] *` (the star: the CI excludes 0)."""
    if estimate is None:
        return NO_VALUE
    excludes_zero = estimate.low > 0 or estimate.high < 0
    text = f"{_signed(estimate.value)} [{_signed(estimate.low)},{_signed(estimate.high)}]"
    return text + (" *" if excludes_zero else "")


def _signed(fraction: float) -> str:
    value = percent(fraction)
    return f"+{value}" if value > 0 else str(value)
