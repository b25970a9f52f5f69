"""Per-goal tables: each environment's success on each of its five evaluation tasks (`task1`..`task5`),
per method, with the mean and 95% CI over seeds, as OGBench's appendix tables print them.

A goal's cell holds the same runs, at the same evaluation steps, as the method's cell of the main table,
so its Overall row is that cell. The paper prints no per-goal values: `--against paper` leaves these
tables alone.

Written as goals.md, goals.csv (one block per environment) and goals.tex (one table per environment).
"""

from __future__ import annotations

import csv
import html
import io
from dataclasses import dataclass, replace

from dashboards.aggregate import Cell, ResultTable, assemble_table, column_of
from dashboards.bootstrap import CONFIDENCE_LEVEL, mean_ci
from dashboards.fetch import SweepRuns
from dashboards.names import env_name
from dashboards.tables import grid, seed_count_text, status_text, step_text, to_html, to_latex, to_markdown
from hiqc.schema import EVAL_TASK_METRICS, TASK_IDS, task_result

GOAL_HEADER = "Goal"
GOALS = tuple(task_result(task) for task in TASK_IDS)


@dataclass(frozen=True)
class GoalTable:
    """The goals (rows) of one environment by the main table's columns."""

    env: str
    table: ResultTable
    status: str  # the status line of the environment's runs (each goal's cell holds the same runs)

    @property
    def caption(self) -> str:
        table = self.table
        return (
            f"Success rate (%) on each evaluation task (goal) of {env_name(self.env)} at {step_text(table)}, "
            f"over seeds (FINISHED runs only). Brackets: {CONFIDENCE_LEVEL:.0%} CI, percentile bootstrap over "
            f"seeds with {table.n_resamples} resamples; {seed_count_text(table)}. Overall: the mean over the "
            f"goals, the environment's cell of the main table. The paper prints no per-goal values."
        )


def goal_tables(sweep: SweepRuns, table: ResultTable) -> list[GoalTable]:
    """For each environment of `table`, in its order, the table of its goals by `table`'s columns."""
    runs = {(run.env, column_of(run), run.seed): run for run in sweep.runs}
    tables = []
    for env in table.envs:
        cells: dict[tuple[str, object], Cell] = {}
        for column in table.columns:
            cell = table.cell(env, column)
            if cell is None:
                continue
            used = [(runs[(env, column, seed)], step) for seed, step in zip(cell.seeds, cell.steps)]
            for goal, metric in zip(GOALS, EVAL_TASK_METRICS):
                scores = tuple(dict(run.histories[metric])[step] for run, step in used)
                estimate = mean_ci(scores, table.n_resamples, table.bootstrap_seed) if scores else None
                cells[(goal, column)] = replace(cell, env=goal, scores=scores, estimate=estimate)
        goals = assemble_table(cells, table.step, table.n_resamples, table.bootstrap_seed, ())
        # The goals share their seeds (one run scores all five), so the Overall row is the main table's
        # cell, its CI from resampling runs, not goals independently.
        goals = replace(goals, overall={column: table.cell(env, column).estimate for column in goals.columns})
        tables.append(GoalTable(env, goals, status_text(table.select(table.columns, [env]))))
    return tables


def goals_markdown(tables: list[GoalTable]) -> str:
    return "\n".join(
        f"### {env_name(goals.env)}\n\n" + to_markdown(goals.table, goals.caption, GOAL_HEADER, goals.status)
        for goals in tables
    )


def goals_csv(tables: list[GoalTable]) -> str:
    """One block of rows per environment, each row led by the environment's id."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    for goals in tables:
        header, *rows = grid(goals.table, GOAL_HEADER)
        writer.writerow(["env", *header])
        writer.writerows([goals.env, *row] for row in rows)
    return buffer.getvalue()


def goals_latex(tables: list[GoalTable]) -> str:
    return "\n".join(to_latex(goals.table, goals.caption, f"tab:goals-{goals.env}", GOAL_HEADER) for goals in tables)


def goals_html(tables: list[GoalTable]) -> str:
    return "\n".join(
        f"<h3>{html.escape(env_name(goals.env))}</h3>\n"
        + to_html(goals.table, goals.caption, GOAL_HEADER, goals.status)
        for goals in tables
    )
