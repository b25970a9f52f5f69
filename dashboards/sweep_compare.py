"""Two sweeps side by side (`hiqc compare A B`): did a code change make any baseline better or worse?

A run of sweep A and a run of sweep B are paired when they compute the same thing except for the code
version (:func:`pairing_key`): the same method, environment and seed, and the same run identity without
its source hash, or, where a run was recorded before runs carried identities, the same resolved
configuration as logged in MLflow (less where the data was read from). For each method and environment cell of both
sweeps' tables, over its paired runs at the step selection: A's mean, B's mean, and B - A with a 95%
percentile-bootstrap CI that resamples the pairs (the seeds), and a verdict: better (the CI is above 0),
worse (below 0) or no evidence. Training is bit-exact, so two sweeps of the same code give the same
numbers: every difference is 0, its CI [0, 0].
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass

from dashboards.aggregate import MISSING, Column, ResultTable, column_of
from dashboards.bootstrap import Estimate, mean_ci
from dashboards.compare import difference_text
from dashboards.fetch import RunRecord, SweepRuns
from dashboards.names import env_name
from dashboards.tables import NO_VALUE, percent
from hiqc.errors import fail

BETTER, WORSE, NO_EVIDENCE = "better", "worse", "no evidence"
# Params that say where a run read its data from, not what it computed.
LOCATION_PARAMS = frozenset({"dataset_dir"})


def pairing_key(run: RunRecord, by_identity: bool) -> tuple:
    """What a run computes, apart from the code version: (method, env, seed, what). `what` is the run's
    identity without its source hash when `by_identity` (every run of both sweeps carries one), else its
    logged params less the location ones."""
    if by_identity:
        return (run.method, run.env, run.seed, run.identity)
    params = tuple(sorted((key, value) for key, value in run.params.items() if key not in LOCATION_PARAMS))
    return (run.method, run.env, run.seed, params)


@dataclass(frozen=True)
class CellDifference:
    env: str
    column: Column
    pairs: int
    first_mean: float | None  # over the paired runs; None without a pair
    second_mean: float | None
    difference: Estimate | None  # B - A

    @property
    def verdict(self) -> str:
        if self.difference is None or self.difference.low <= 0 <= self.difference.high:
            return NO_EVIDENCE
        return BETTER if self.difference.low > 0 else WORSE

    def drops_below(self, points: float) -> bool:
        """B is worse than A by more than `points` percentage points, and the CI excludes 0."""
        return self.verdict == WORSE and self.difference.value * 100 < -points

    @property
    def label(self) -> str:
        return f"{self.column.label} on {env_name(self.env)}"


@dataclass(frozen=True)
class SweepComparison:
    first: str  # the sweeps' names
    second: str
    cells: tuple[CellDifference, ...]  # the cells of both tables, in table order
    only_first: tuple[tuple[str, Column], ...]
    only_second: tuple[tuple[str, Column], ...]
    n_resamples: int


def compare_sweeps(
    first_name: str, first: tuple[SweepRuns, ResultTable], second_name: str, second: tuple[SweepRuns, ResultTable]
) -> SweepComparison:
    """Raises HiqcError when the two tables have no cell in common."""
    first_runs, first_table = first
    second_runs, second_table = second
    first_cells, second_cells = _with_runs(first_table), _with_runs(second_table)
    common = first_cells & second_cells
    if not common:
        fail(
            f"sweeps {first_name!r} and {second_name!r} have no method and environment in common "
            f"({first_name}: {_cells_text(first_cells)}; {second_name}: {_cells_text(second_cells)})"
        )
    by_identity = all(run.identity for run in (*first_runs.runs, *second_runs.runs))
    first_scores = _used_scores(first_runs, first_table, by_identity)
    second_scores = _used_scores(second_runs, second_table, by_identity)
    cells = []
    for env in first_table.envs:
        for column in first_table.columns:
            if (env, column) not in common:
                continue
            a, b = first_scores.get((env, column), {}), second_scores.get((env, column), {})
            paired = sorted(set(a) & set(b), key=lambda key: key[2])  # by seed
            if not paired:
                cells.append(CellDifference(env, column, 0, None, None, None))
                continue
            first_values, second_values = [a[key] for key in paired], [b[key] for key in paired]
            differences = [y - x for x, y in zip(first_values, second_values)]
            difference = mean_ci(differences, first_table.n_resamples, first_table.bootstrap_seed)
            cells.append(
                CellDifference(
                    env,
                    column,
                    len(paired),
                    sum(first_values) / len(paired),
                    sum(second_values) / len(paired),
                    difference,
                )
            )
    return SweepComparison(
        first_name,
        second_name,
        tuple(cells),
        _ordered(first_cells - second_cells, first_table),
        _ordered(second_cells - first_cells, second_table),
        first_table.n_resamples,
    )


def drop_line(cell: CellDifference, points: float) -> str:
    """The line naming a cell that dropped by more than `points` percentage points."""
    shown = difference_text(cell.difference).removesuffix(" *")
    return f"dropped: {cell.label}: {shown} points, more than {points:g} below A with a CI excluding 0"


def format_sweep_comparison(comparison: SweepComparison) -> str:
    rows = [_header(comparison)] + [_row(cell) for cell in comparison.cells]
    widths = [max(len(row[index]) for row in rows) for index in range(len(rows[0]))]
    lines = ["  ".join(text.ljust(width) for text, width in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * width for width in widths))
    for name, cells in ((comparison.first, comparison.only_first), (comparison.second, comparison.only_second)):
        if cells:
            lines.append(f"only in {name}: " + ", ".join(f"{column.label} on {env_name(env)}" for env, column in cells))
    lines += ["", _note(comparison)]
    return "\n".join(lines)


def to_markdown(comparison: SweepComparison) -> str:
    rows = [_header(comparison)] + [_row(cell) for cell in comparison.cells]
    lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    lines += ["| " + " | ".join(row) + " |" for row in rows[1:]]
    for name, cells in ((comparison.first, comparison.only_first), (comparison.second, comparison.only_second)):
        if cells:
            lines += ["", f"Only in {name}: " + ", ".join(f"{c.label} on {env_name(e)}" for e, c in cells) + "."]
    return "\n".join([*lines, "", _note(comparison), ""])


def to_csv(comparison: SweepComparison) -> str:
    """Raw numbers (fractions), one row per cell of both sweeps, then the cells of one sweep only."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(
        ["env", "method", "variant", "in", "pairs", "mean_a", "mean_b", "difference", "ci_low", "ci_high", "verdict"]
    )
    for cell in comparison.cells:
        estimate = cell.difference
        writer.writerow(
            [
                cell.env,
                cell.column.method,
                cell.column.variant,
                "both",
                cell.pairs,
                *("" if value is None else value for value in (cell.first_mean, cell.second_mean)),
                *(("", "", "") if estimate is None else (estimate.value, estimate.low, estimate.high)),
                cell.verdict,
            ]
        )
    for name, cells in ((comparison.first, comparison.only_first), (comparison.second, comparison.only_second)):
        for env, column in cells:
            writer.writerow([env, column.method, column.variant, name, 0, "", "", "", "", "", ""])
    return buffer.getvalue()


def _with_runs(table: ResultTable) -> set[tuple[str, Column]]:
    """The cells with at least one run (a table also has cells it expects and no run of which exists)."""
    return {key for key, cell in table.cells.items() if cell.status_counts[MISSING] < cell.expected_seeds}


def _used_scores(
    sweep: SweepRuns, table: ResultTable, by_identity: bool
) -> dict[tuple[str, Column], dict[tuple, float]]:
    """Each cell's used runs' scores, by pairing key."""
    runs = {(run.env, column_of(run), run.seed): run for run in sweep.runs}
    return {
        (env, column): {
            pairing_key(runs[(env, column, seed)], by_identity): score for seed, score in zip(cell.seeds, cell.scores)
        }
        for (env, column), cell in table.cells.items()
    }


def _header(comparison: SweepComparison) -> list[str]:
    a, b = comparison.first, comparison.second
    return ["Method", "Task", f"A: {a}", f"B: {b}", "B - A", "Verdict", "Pairs"]


def _row(cell: CellDifference) -> list[str]:
    return [
        cell.column.label,
        env_name(cell.env),
        _mean_text(cell.first_mean),
        _mean_text(cell.second_mean),
        difference_text(cell.difference),
        cell.verdict,
        str(cell.pairs),
    ]


def _mean_text(value: float | None) -> str:
    return NO_VALUE if value is None else str(percent(value))


def _note(comparison: SweepComparison) -> str:
    return (
        f"Means (%) over the runs paired by method, environment, resolved config and seed; B - A in percentage "
        f"points with a 95% paired percentile-bootstrap CI over seeds ({comparison.n_resamples} resamples); "
        f"* marks a CI that excludes 0."
    )


def _ordered(cells: set[tuple[str, Column]], table: ResultTable) -> tuple[tuple[str, Column], ...]:
    return tuple((env, column) for env in table.envs for column in table.columns if (env, column) in cells)


def _cells_text(cells: set[tuple[str, Column]]) -> str:
    methods = sorted({column.label for _, column in cells})
    envs = sorted({env_name(env) for env, _ in cells})
    return f"{', '.join(methods)} on {', '.join(envs)}"
