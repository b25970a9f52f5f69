"""Success over training and along a sensitivity grid: the report's learning curves and its k/c
sensitivity plots, from the same per-run scores as the tables (`dashboards.aggregate`)."""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from dashboards.aggregate import Column, StepSelection, column_of, eval_scores, select_score
from dashboards.bootstrap import DEFAULT_BOOTSTRAP_SEED, DEFAULT_RESAMPLES, Estimate, mean_ci
from dashboards.fetch import SweepRuns
from dashboards.names import env_sort_key, method_sort_key


@dataclass(frozen=True)
class Curve:
    """Success over training steps for one task x column, across its FINISHED runs."""

    steps: np.ndarray
    mean: np.ndarray
    low: np.ndarray  # lowest seed at each step
    high: np.ndarray  # highest seed at each step


@dataclass(frozen=True)
class SensitivityPoint:
    axis_value: str
    estimate: Estimate


@dataclass(frozen=True)
class SensitivityCurve:
    """Success against one grid axis for a method on a task, other axes held at fixed values."""

    axis: str
    method: str
    env: str
    fixed_axes: tuple[tuple[str, str], ...]
    points: tuple[SensitivityPoint, ...]  # in increasing axis value


def learning_curves(sweep: SweepRuns) -> dict[tuple[str, Column], Curve]:
    """Mean success over the FINISHED runs of each task x column at every evaluation step."""
    by_cell: dict[tuple[str, Column], list[dict[int, float]]] = defaultdict(list)
    for run in sweep.runs:
        if run.status == "FINISHED":
            by_cell[(run.env, column_of(run))].append(dict(eval_scores(run)))
    curves = {}
    for key, per_run in by_cell.items():
        steps = np.array(sorted(set().union(*per_run)))
        values = np.array([[scores.get(int(step), np.nan) for step in steps] for scores in per_run])
        curves[key] = Curve(
            steps=steps, mean=np.nanmean(values, axis=0), low=np.nanmin(values, axis=0), high=np.nanmax(values, axis=0)
        )
    return curves


def sensitivity_curves(
    sweep: SweepRuns,
    step: StepSelection = "final",
    n_resamples: int = DEFAULT_RESAMPLES,
    bootstrap_seed: int = DEFAULT_BOOTSTRAP_SEED,
) -> list[SensitivityCurve]:
    """For each grid axis of the sweep (`hiqc.axis.<key>` tags), success against the axis value."""
    scores: dict[tuple, list[float]] = defaultdict(list)
    for run in sweep.runs:
        if run.status != "FINISHED" or not run.axes:
            continue
        selected = select_score(run, step)
        if isinstance(selected, str):
            continue  # counted as "no eval at step" in the table
        for axis, value in run.axes.items():
            fixed = tuple((other, run.axes[other]) for other in sorted(run.axes) if other != axis)
            scores[(axis, run.method, run.env, fixed, value)].append(selected[1])

    grouped: dict[tuple, list[SensitivityPoint]] = defaultdict(list)
    for (axis, method, env, fixed, value), values in scores.items():
        grouped[(axis, method, env, fixed)].append(
            SensitivityPoint(value, mean_ci(values, n_resamples, bootstrap_seed))
        )
    curves = [
        SensitivityCurve(
            axis, method, env, fixed, tuple(sorted(points, key=lambda point: axis_value_sort_key(point.axis_value)))
        )
        for (axis, method, env, fixed), points in grouped.items()
    ]
    return sorted(
        curves, key=lambda curve: (curve.axis, method_sort_key(curve.method), env_sort_key(curve.env), curve.fixed_axes)
    )


def axis_value_sort_key(value: str) -> tuple:
    """Numeric axis values in numeric order, then any others alphabetically."""
    try:
        return (0, float(value), "")
    except ValueError:
        return (1, math.inf, value)
