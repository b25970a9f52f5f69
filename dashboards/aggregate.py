"""From runs to the paper's numbers: per-run success, per method x task means with CIs, Overall.

A run's score at an evaluation step is its success averaged over the env's five evaluation tasks
(decisions: evaluation protocol). Which evaluation of a run counts is the *step selection*:

- ``"final"``: the last evaluation, which must be at the run's last logged step;
- ``"best"``: the best evaluation over the run's history (optimistic: it picks the checkpoint on the
  very numbers it reports);
- an integer N: the evaluation at step N exactly.

A cell (task x column) is the mean over seeds of the scores of its FINISHED runs, with a 95%
percentile-bootstrap interval over seeds. A column is a method together with the variant of its
overrides, so an ablation (``hiqc`` with ``policy=gaussian``) is a column of its own. Every expected
run of a cell is accounted for by exactly one status: used, running, failed, killed, no evaluation
at the selected step, or missing (no run at all). Only "used" runs enter a mean.

Expected runs: a default-variant column is expected on every task and seed that any default-variant
run of the sweep has; a column of another variant (an ablation or a grid point, usually run on fewer
tasks or seeds) only on the tasks and seeds it has runs for.
"""

from __future__ import annotations

import re
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dashboards.bootstrap import (
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_RESAMPLES,
    Estimate,
    bootstrap_ci,
    mean_ci,
    mean_of_means,
)
from dashboards.fetch import RunRecord, SweepRuns
from dashboards.names import env_sort_key, method_name, method_sort_key
from hiqc.errors import fail
from hiqc.schema import DEFAULT_VARIANT, EVAL_TASK_METRICS, PROGRESS_METRIC

StepSelection = Literal["final", "best"] | int

# Run statuses, in the order they are shown.
USED = "used"
RUNNING = "running"
FAILED = "failed"
KILLED = "killed"
NO_EVAL = "no eval at step"
MISSING = "missing"
RUN_STATUSES: tuple[str, ...] = (USED, RUNNING, FAILED, KILLED, NO_EVAL, MISSING)

_MLFLOW_STATUS_TO_RUN_STATUS = {"RUNNING": RUNNING, "SCHEDULED": RUNNING, "FAILED": FAILED, "KILLED": KILLED}


@dataclass(frozen=True, order=True)
class Column:
    """A table column: a method and the variant of its overrides (``default`` when none)."""

    method: str
    variant: str = DEFAULT_VARIANT

    @property
    def is_default(self) -> bool:
        return self.variant == DEFAULT_VARIANT

    @property
    def label(self) -> str:
        name = method_name(self.method)
        return name if self.is_default else f"{name} ({self.variant})"

    def sort_key(self) -> tuple:
        return (not self.is_default, method_sort_key(self.method), natural_sort_key(self.variant))


@dataclass(frozen=True)
class RunIssue:
    """A run that exists but does not enter the table, and why."""

    run: RunRecord
    status: str
    detail: str


@dataclass(frozen=True)
class Cell:
    """One task x column: the used seeds' scores, their mean with CI, and every run's status."""

    env: str
    column: Column
    seeds: tuple[int, ...]  # used seeds, sorted
    scores: tuple[float, ...]  # their scores (success fraction), same order
    steps: tuple[int, ...]  # the evaluation step each score was taken at
    estimate: Estimate | None  # None when no seed is used
    expected_seeds: int
    status_counts: dict[str, int]  # every RUN_STATUSES key; sums to expected_seeds
    missing_seeds: tuple[int, ...]  # expected seeds without any run


@dataclass(frozen=True)
class ResultTable:
    """The paper's main table for one sweep and step selection."""

    envs: tuple[str, ...]  # rows, in the paper's order
    columns: tuple[Column, ...]
    cells: dict[tuple[str, Column], Cell]  # only the expected (task, column) pairs
    overall: dict[Column, Estimate | None]  # None unless the column has a score on every task
    step: StepSelection
    n_resamples: int
    bootstrap_seed: int
    issues: tuple[RunIssue, ...]

    def cell(self, env: str, column: Column) -> Cell | None:
        return self.cells.get((env, column))

    def select(self, columns: Iterable[Column], envs: Iterable[str] | None = None) -> ResultTable:
        """The sub-table of some columns (and tasks, by default all they have cells for).

        Overall is recomputed over the sub-table's tasks.
        """
        wanted = set(columns)
        wanted_envs = set(self.envs if envs is None else envs)
        return assemble_table(
            {key: cell for key, cell in self.cells.items() if key[1] in wanted and key[0] in wanted_envs},
            self.step,
            self.n_resamples,
            self.bootstrap_seed,
            tuple(issue for issue in self.issues if column_of(issue.run) in wanted and issue.run.env in wanted_envs),
        )

    @property
    def default_columns(self) -> tuple[Column, ...]:
        return tuple(column for column in self.columns if column.is_default)

    @property
    def variant_columns(self) -> tuple[Column, ...]:
        return tuple(column for column in self.columns if not column.is_default)

    @property
    def status_totals(self) -> dict[str, int]:
        totals = Counter({status: 0 for status in RUN_STATUSES})
        for cell in self.cells.values():
            totals.update(cell.status_counts)
        return dict(totals)

    @property
    def seed_counts(self) -> Counter:
        """How many cells have each number of used seeds."""
        return Counter(len(cell.seeds) for cell in self.cells.values())

    @property
    def selected_steps(self) -> tuple[int, ...]:
        return tuple(sorted({step for cell in self.cells.values() for step in cell.steps}))


def column_of(run: RunRecord) -> Column:
    return Column(run.method, run.variant)


def natural_sort_key(text: str) -> tuple:
    """Sort 'chunk_size=5' before 'chunk_size=10'."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", text))


def eval_scores(run: RunRecord) -> tuple[tuple[int, float], ...]:
    """(step, success over the five tasks) at every evaluation of a FINISHED run.

    Raises HiqcError when a task metric is missing from the run, or missing at a step where the
    others were logged, or holds a value outside [0, 1].
    """
    histories = {key: dict(run.histories.get(key, ())) for key in EVAL_TASK_METRICS}
    never_logged = [key for key, history in histories.items() if not history]
    if never_logged:
        fail(f"run {run.name} ({run.run_id}) is FINISHED but has no {', '.join(never_logged)}")
    all_steps = set().union(*histories.values())
    for key, history in histories.items():
        lacking = sorted(all_steps - set(history))
        if lacking:
            fail(
                f"run {run.name} ({run.run_id}) has no {key} at step {lacking[0]}, "
                f"where the other task metrics are logged"
            )
        bad = [value for value in history.values() if not 0.0 <= value <= 1.0]
        if bad:
            fail(f"run {run.name} ({run.run_id}) has {key} = {bad[0]}, outside [0, 1]")
    return tuple(
        (step, float(np.mean([histories[key][step] for key in EVAL_TASK_METRICS]))) for step in sorted(all_steps)
    )


def last_logged_step(run: RunRecord) -> int:
    """The last step the run logged anything the dashboards read (evaluations and progress)."""
    return max(step for key, step in run.last_steps.items() if key in EVAL_TASK_METRICS or key == PROGRESS_METRIC)


def select_score(run: RunRecord, step: StepSelection) -> tuple[int, float] | str:
    """(step, score) of a FINISHED run under the step selection, or why it has none."""
    scores = eval_scores(run)
    if step == "final":
        last_eval_step, score = scores[-1]
        last_step = last_logged_step(run)
        if last_eval_step < last_step:
            return f"last evaluation at step {last_eval_step}, before the run's last step {last_step}"
        return last_eval_step, score
    if step == "best":
        return max(scores, key=lambda point: (point[1], -point[0]))  # earliest of equal bests
    by_step = dict(scores)
    if step not in by_step:
        return f"no evaluation at step {step} (evaluated at {_describe_steps(by_step)})"
    return step, by_step[step]


def build_table(
    sweep: SweepRuns,
    step: StepSelection = "final",
    n_resamples: int = DEFAULT_RESAMPLES,
    bootstrap_seed: int = DEFAULT_BOOTSTRAP_SEED,
) -> ResultTable:
    """Aggregate the sweep into the paper's table. Raises HiqcError if no run has a usable score."""
    runs_by_cell: dict[tuple[str, Column], dict[int, RunRecord]] = defaultdict(dict)
    for run in sweep.runs:
        runs_by_cell[(run.env, column_of(run))][run.seed] = run

    expected = _expected_runs(sweep.runs)
    cells: dict[tuple[str, Column], Cell] = {}
    issues: list[RunIssue] = []
    for (env, column), seeds in expected.items():
        counts = {status: 0 for status in RUN_STATUSES}
        used: list[tuple[int, int, float]] = []  # (seed, step, score)
        missing: list[int] = []
        for seed in sorted(seeds):
            run = runs_by_cell[(env, column)].get(seed)
            if run is None:
                counts[MISSING] += 1
                missing.append(seed)
                continue
            status, detail, selected = _run_status(run, step)
            counts[status] += 1
            if selected is None:
                issues.append(RunIssue(run, status, detail))
            else:
                used.append((seed, *selected))
        scores = tuple(score for _, _, score in used)
        cells[(env, column)] = Cell(
            env=env,
            column=column,
            seeds=tuple(seed for seed, _, _ in used),
            scores=scores,
            steps=tuple(selected_step for _, selected_step, _ in used),
            estimate=mean_ci(scores, n_resamples, bootstrap_seed) if scores else None,
            expected_seeds=len(seeds),
            status_counts=counts,
            missing_seeds=tuple(missing),
        )

    if not any(cell.scores for cell in cells.values()):
        totals = sum((Counter(cell.status_counts) for cell in cells.values()), Counter())
        summary = ", ".join(f"{totals[status]} {status}" for status in RUN_STATUSES if totals[status])
        fail(f"no FINISHED run of experiment {sweep.experiment_name!r} has an evaluation at step {step} ({summary})")

    return assemble_table(
        cells,
        step,
        n_resamples,
        bootstrap_seed,
        tuple(sorted(issues, key=lambda issue: (issue.status, issue.run.name))),
    )


def _run_status(run: RunRecord, step: StepSelection) -> tuple[str, str, tuple[int, float] | None]:
    if run.status != "FINISHED":
        status = _MLFLOW_STATUS_TO_RUN_STATUS.get(run.status, FAILED)
        detail = run.failure if status == FAILED and run.failure else f"MLflow status {run.status}"
        return status, detail, None
    selected = select_score(run, step)
    if isinstance(selected, str):
        return NO_EVAL, selected, None
    return USED, "", selected


def _expected_runs(runs: Iterable[RunRecord]) -> dict[tuple[str, Column], set[int]]:
    runs = list(runs)
    default_runs = [run for run in runs if run.variant == DEFAULT_VARIANT]
    default_envs = {run.env for run in default_runs}
    default_seeds = {run.seed for run in default_runs}
    expected: dict[tuple[str, Column], set[int]] = {}
    for column in {column_of(run) for run in runs}:
        if column.is_default:
            expected.update({(env, column): default_seeds for env in default_envs})
        else:
            runs_of_column = [run for run in runs if column_of(run) == column]
            seeds = {run.seed for run in runs_of_column}
            expected.update({(run.env, column): seeds for run in runs_of_column})
    return expected


def assemble_table(
    cells: dict[tuple[str, Column], Cell],
    step: StepSelection,
    n_resamples: int,
    bootstrap_seed: int,
    issues: tuple[RunIssue, ...],
) -> ResultTable:
    envs = tuple(sorted({env for env, _ in cells}, key=env_sort_key))
    columns = tuple(sorted({column for _, column in cells}, key=Column.sort_key))
    overall = {}
    for column in columns:
        per_task = [cells[(env, column)].scores if (env, column) in cells else () for env in envs]
        overall[column] = bootstrap_ci(per_task, mean_of_means, n_resamples, bootstrap_seed) if all(per_task) else None
    return ResultTable(
        envs=envs,
        columns=columns,
        cells=cells,
        overall=overall,
        step=step,
        n_resamples=n_resamples,
        bootstrap_seed=bootstrap_seed,
        issues=issues,
    )


def _describe_steps(steps: Iterable[int]) -> str:
    ordered = sorted(steps)
    return ", ".join(map(str, ordered)) if len(ordered) <= 4 else f"{ordered[0]}..{ordered[-1]}"
