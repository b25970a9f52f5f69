"""Aggregate metrics across tasks: interquartile mean (IQM) and probability of improvement.

These are the definitions of rliable (Agarwal et al., 2021, "Deep RL at the Edge of the Statistical
Precipice"), with the same stratified bootstrap (runs resampled within each task). rliable itself is not
used: its current release (1.2.0) passes `random_state` to `arch.bootstrap`, which arch >= 6 no longer
accepts, and arch 5.x has no wheels built against NumPy 2, so rliable cannot run with the project's
NumPy/pandas (no upstream issue found in google-research/rliable). The definitions are a few lines on
top of scipy (`trim_mean`, the Mann-Whitney U statistic) and are tested against scipy's own functions.

Scores are given per task: one 1-D array of per-seed scores for each task, so tasks may have different
numbers of seeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from dashboards.aggregate import Column, ResultTable
from dashboards.bootstrap import DEFAULT_BOOTSTRAP_SEED, DEFAULT_RESAMPLES, Estimate, bootstrap_ci

IQM_TRIM = 0.25  # cut the lowest and highest quarter of all (run, task) scores


def interquartile_mean(*per_task: np.ndarray, axis: int = -1) -> np.ndarray:
    """IQM of all (seed, task) scores pooled, vectorized over leading axes."""
    pooled = np.concatenate(per_task, axis=axis)
    return stats.trim_mean(pooled, IQM_TRIM, axis=axis)


def probability_of_improvement(*per_task_x_then_y: np.ndarray, axis: int = -1) -> np.ndarray:
    """P(X > Y): the mean over tasks of P(x > y) + P(x = y)/2 for a random seed of X and one of Y.

    Takes the tasks' samples of X followed by the same tasks' samples of Y (so that the bootstrap
    resamples every one of them independently). Per task this is the Mann-Whitney U statistic divided
    by n_x * n_y.
    """
    if axis != -1:
        raise ValueError("probability_of_improvement reduces the last axis")
    n_tasks = len(per_task_x_then_y) // 2
    per_task = []
    for x, y in zip(per_task_x_then_y[:n_tasks], per_task_x_then_y[n_tasks:]):
        greater = x[..., :, None] > y[..., None, :]
        equal = x[..., :, None] == y[..., None, :]
        per_task.append(np.mean(greater + 0.5 * equal, axis=(-2, -1)))
    return np.mean(per_task, axis=0)


def iqm_ci(
    per_task: Sequence[Sequence[float]], n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_BOOTSTRAP_SEED
) -> Estimate:
    return bootstrap_ci(per_task, interquartile_mean, n_resamples, seed)


def improvement_ci(
    per_task_x: Sequence[Sequence[float]],
    per_task_y: Sequence[Sequence[float]],
    n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_BOOTSTRAP_SEED,
) -> Estimate:
    """Probability of improvement of X over Y on the same tasks (same order), with its interval."""
    if len(per_task_x) != len(per_task_y) or not per_task_x:
        raise ValueError("probability of improvement needs the same non-empty list of tasks for X and Y")
    return bootstrap_ci([*per_task_x, *per_task_y], probability_of_improvement, n_resamples, seed)


REFERENCE_COLUMN = Column("hiqc")


@dataclass(frozen=True)
class SuiteSummary:
    """IQM of every column and the reference column's probability of improvement over each other one.

    Only columns with a score on every task of the table take part, so that all cover the same tasks.
    """

    envs: tuple[str, ...]
    iqm: dict[Column, Estimate]
    reference: Column | None  # None when the reference column does not cover every task
    improvement: dict[Column, Estimate]  # P(reference > column) for each other column
    left_out: tuple[Column, ...]  # columns without a score on some task
    n_resamples: int


def summarize(table: ResultTable, reference: Column = REFERENCE_COLUMN) -> SuiteSummary:
    complete = [column for column in table.columns if table.overall[column] is not None]
    per_task = {column: [table.cells[(env, column)].scores for env in table.envs] for column in complete}
    iqm = {column: iqm_ci(scores, table.n_resamples, table.bootstrap_seed) for column, scores in per_task.items()}
    has_reference = reference in per_task
    improvement = {
        column: improvement_ci(per_task[reference], scores, table.n_resamples, table.bootstrap_seed)
        for column, scores in per_task.items()
        if has_reference and column != reference
    }
    return SuiteSummary(
        envs=table.envs,
        iqm=iqm,
        reference=reference if has_reference else None,
        improvement=improvement,
        left_out=tuple(column for column in table.columns if column not in per_task),
        n_resamples=table.n_resamples,
    )
