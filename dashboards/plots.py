"""The report's figures, drawn with matplotlib's object API (no pyplot state, so always headless).

Each function returns a `Figure`, or None when the sweep has nothing to draw for it (no grid axis, no
Gaussian-policy runs, ...); :func:`save_figure` writes it as PNG and SVG. Success is shown in percent.
Error bars are the same 95% percentile-bootstrap intervals as in the table.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from dashboards.aggregate import Column, ResultTable
from dashboards.bootstrap import Estimate
from dashboards.curves import Curve, SensitivityCurve, axis_value_sort_key
from dashboards.names import axis_name, env_name, method_name
from dashboards.paper import PaperComparison
from dashboards.suite_metrics import SuiteSummary

FLOW_POLICY = Column("hiqc")
GAUSSIAN_POLICY = Column("hiqc", "policy=gaussian")
PNG_DPI = 150
_PANEL_COLUMNS = 3
# Characters of a figure title per inch of figure width (at matplotlib's default title size, with a margin).
_TITLE_CHARS_PER_INCH = 9


def save_figure(figure: Figure, directory: Path, stem: str) -> tuple[Path, Path]:
    """Write `stem.png` and `stem.svg` into `directory`; SVG ids and metadata are made reproducible."""
    png, svg = directory / f"{stem}.png", directory / f"{stem}.svg"
    figure.savefig(png, dpi=PNG_DPI, metadata={"Software": None})
    with matplotlib.rc_context({"svg.hashsalt": stem}):
        figure.savefig(svg, metadata={"Date": None, "Creator": None})
    return png, svg


def column_colors(columns: Sequence[Column]) -> dict[Column, tuple]:
    """One color per column, stable for a given table, the same in every figure."""
    palette = matplotlib.colormaps["tab10" if len(columns) <= 10 else "tab20"]
    return {column: palette(index % palette.N) for index, column in enumerate(columns)}


def aggregate_figure(table: ResultTable, summary: SuiteSummary) -> Figure | None:
    """Bars per method: mean success over tasks (the Overall row) and IQM, each with its 95% CI."""
    columns = [column for column in table.columns if column in summary.iqm]
    if not columns:
        return None
    colors = column_colors(table.columns)
    figure = Figure(figsize=(max(6.0, 1.3 * len(columns) + 2), 4.2), layout="constrained")
    panels = figure.subplots(1, 2, sharey=True)
    for axes, title, estimates in (
        (panels[0], f"Mean over {len(table.envs)} tasks", [table.overall[column] for column in columns]),
        (panels[1], "Interquartile mean (IQM)", [summary.iqm[column] for column in columns]),
    ):
        _bars(axes, np.arange(len(columns)), estimates, [colors[column] for column in columns])
        axes.set_xticks(np.arange(len(columns)), [column.label for column in columns], rotation=45, ha="right")
        axes.set_title(title)
        axes.grid(axis="y", alpha=0.3)
    panels[0].set_ylabel("success rate (%)")
    figure.suptitle(f"Aggregated performance, 95% CI ({summary.n_resamples} bootstrap resamples)")
    return figure


def improvement_figure(summary: SuiteSummary) -> Figure | None:
    """P(reference > baseline) with its 95% CI, one row per baseline, as in rliable's figure."""
    if summary.reference is None or not summary.improvement:
        return None
    baselines = list(summary.improvement)
    figure = Figure(figsize=(6.0, 0.35 * len(baselines) + 1.6), layout="constrained")
    axes = figure.subplots()
    positions = np.arange(len(baselines))[::-1]
    for position, baseline in zip(positions, baselines):
        estimate = summary.improvement[baseline]
        axes.plot(
            [estimate.low, estimate.high],
            [position, position],
            linewidth=6,
            alpha=0.5,
            color="tab:blue",
            solid_capstyle="butt",
        )
        # A dot as well as the tick: an interval of width 0 (P = 1 on every resample, say) still shows.
        axes.plot([estimate.value], [position], marker="o", markersize=5, color="tab:blue")
        axes.plot([estimate.value], [position], marker="|", markersize=14, color="black")
    axes.axvline(0.5, color="gray", linestyle="--", linewidth=1)
    axes.set_yticks(positions, [baseline.label for baseline in baselines])
    axes.set_ylim(-0.6, len(baselines) - 0.4)
    # A margin on both sides: a probability of exactly 0 or 1 is drawn whole, not cut by the frame.
    axes.set_xlim(-0.04, 1.04)
    axes.set_xlabel(f"P({summary.reference.label} > baseline)")
    tasks = len(summary.envs)
    axes.set_title(f"Probability of improvement over {tasks} task{'s' * (tasks != 1)}")
    axes.grid(axis="x", alpha=0.3)
    return figure


def learning_curves_figure(table: ResultTable, curves: dict[tuple[str, Column], Curve]) -> Figure | None:
    """One panel per task: mean success over FINISHED runs against steps, band from lowest to highest seed."""
    envs = [env for env in table.envs if any((env, column) in curves for column in table.columns)]
    if not envs:
        return None
    colors = column_colors(table.columns)
    n_rows = -(-len(envs) // _PANEL_COLUMNS)
    n_cols = min(len(envs), _PANEL_COLUMNS)
    figure = Figure(figsize=(4.2 * n_cols, 3.2 * n_rows + 0.8), layout="constrained")
    panels = np.atleast_1d(figure.subplots(n_rows, n_cols, squeeze=False)).ravel()
    for axes, env in zip(panels, envs):
        for column in table.columns:
            curve = curves.get((env, column))
            if curve is None:
                continue
            axes.plot(curve.steps, 100 * curve.mean, color=colors[column], label=column.label, linewidth=1.6)
            axes.fill_between(
                curve.steps, 100 * curve.low, 100 * curve.high, color=colors[column], alpha=0.15, linewidth=0
            )
        axes.set_title(env_name(env))
        axes.set_ylim(-2, 102)
        axes.set_xlabel("gradient step")
        axes.grid(alpha=0.3)
    for axes in panels[len(envs) :]:
        axes.set_visible(False)
    for axes in panels[::n_cols]:
        axes.set_ylabel("success rate (%)")
    handles, labels = _unique_legend_entries(panels[: len(envs)])
    figure.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 2 * n_cols), frameon=False)
    figure.suptitle(
        fitted_title("Learning curves (FINISHED runs; line: mean over seeds, band: lowest to highest seed)", figure)
    )
    return figure


def fitted_title(title: str, figure: Figure) -> str:
    """`title` broken into lines that fit the figure's width (one panel is narrower than the title)."""
    return textwrap.fill(title, width=int(figure.get_figwidth() * _TITLE_CHARS_PER_INCH))


def paper_figure(comparison: PaperComparison) -> Figure | None:
    """Measured against the paper: one point per (method, task) with both 95% CIs, and the diagonal."""
    if not comparison.cells:
        return None
    methods = list(comparison.methods)
    colors = column_colors([Column(method) for method in methods])
    figure = Figure(figsize=(6.4, 5.6), layout="constrained")
    axes = figure.subplots()
    axes.plot([0, 100], [0, 100], color="gray", linestyle="--", linewidth=1, label="measured = paper")
    for method in methods:
        cells = [cell for cell in comparison.cells if cell.method == method]
        axes.errorbar(
            [100 * cell.paper.value for cell in cells],
            [100 * cell.measured.value for cell in cells],
            xerr=_error_bars([cell.paper for cell in cells]),
            yerr=_error_bars([cell.measured for cell in cells]),
            fmt="o",
            capsize=3,
            color=colors[Column(method)],
            label=method_name(method),
        )
    axes.set_xlim(-3, 103)
    axes.set_ylim(-3, 103)
    axes.set_aspect("equal")
    axes.set_xlabel("paper: success rate (%)")
    axes.set_ylabel("measured: success rate (%)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small", loc="upper left")
    axes.set_title(fitted_title("Measured against the paper (one point per method and task, 95% CIs)", figure))
    return figure


def sensitivity_figure(curves: Sequence[SensitivityCurve], axis: str) -> Figure | None:
    """Success against one grid axis, one line per method and task (other axes fixed), with 95% CIs."""
    curves = [curve for curve in curves if curve.axis == axis]
    if not curves:
        return None
    values = sorted({point.axis_value for curve in curves for point in curve.points}, key=axis_value_sort_key)
    position = {value: index for index, value in enumerate(values)}
    figure = Figure(figsize=(max(5.5, 0.9 * len(values) + 3), 4.0), layout="constrained")
    axes = figure.subplots()
    for curve in curves:
        x = [position[point.axis_value] for point in curve.points]
        y = np.array([100 * point.estimate.value for point in curve.points])
        error = _error_bars([point.estimate for point in curve.points])
        fixed = ", ".join(f"{key}={value}" for key, value in curve.fixed_axes)
        label = f"{method_name(curve.method)} on {env_name(curve.env)}" + (f" ({fixed})" if fixed else "")
        axes.errorbar(x, y, yerr=error, marker="o", capsize=3, label=label)
    axes.set_xticks(range(len(values)), values)
    axes.set_xlabel(axis_name(axis))
    axes.set_ylabel("success rate (%)")
    axes.set_ylim(-2, 102)
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    axes.set_title(f"Sensitivity to {axis_name(axis)} (mean over seeds, 95% CI)")
    return figure


def policy_ablation_figure(table: ResultTable) -> Figure | None:
    """HiQC with its flow policy (default) vs a Gaussian policy, per task, with 95% CIs."""
    envs = [
        env
        for env in table.envs
        if _has_estimate(table, env, FLOW_POLICY) and _has_estimate(table, env, GAUSSIAN_POLICY)
    ]
    if not envs:
        return None
    figure = Figure(figsize=(max(6.0, 1.1 * len(envs) + 2), 4.2), layout="constrained")
    axes = figure.subplots()
    positions = np.arange(len(envs))
    width = 0.38
    for offset, column, label, color in (
        (-width / 2, FLOW_POLICY, "flow policy (default)", "tab:blue"),
        (width / 2, GAUSSIAN_POLICY, "Gaussian policy", "tab:orange"),
    ):
        estimates = [table.cells[(env, column)].estimate for env in envs]
        _bars(axes, positions + offset, estimates, [color] * len(envs), width=width, label=label)
    axes.set_xticks(positions, [env_name(env) for env in envs], rotation=30, ha="right")
    axes.set_ylabel("success rate (%)")
    axes.set_title("HiQC policy ablation: flow vs Gaussian (mean over seeds, 95% CI)")
    axes.legend()
    axes.grid(axis="y", alpha=0.3)
    return figure


def _bars(
    axes,
    positions: np.ndarray,
    estimates: Sequence[Estimate],
    colors: Sequence,
    width: float = 0.7,
    label: str | None = None,
) -> None:
    values = np.array([100 * estimate.value for estimate in estimates])
    error = _error_bars(estimates)
    axes.bar(
        positions, values, width=width, color=colors, yerr=error, capsize=4, label=label, error_kw={"elinewidth": 1.2}
    )
    axes.set_ylim(0, max(100.0, float(np.max(values + error[1])) + 2))


def _error_bars(estimates: Sequence[Estimate]) -> np.ndarray:
    """matplotlib's (2, n) yerr in percent; clipped at 0 because float noise can put a bound past the mean."""
    error = np.array(
        [
            [estimate.value - estimate.low for estimate in estimates],
            [estimate.high - estimate.value for estimate in estimates],
        ]
    )
    return 100 * np.clip(error, 0.0, None)


def _has_estimate(table: ResultTable, env: str, column: Column) -> bool:
    cell = table.cell(env, column)
    return cell is not None and cell.estimate is not None


def _unique_legend_entries(panels) -> tuple[list, list[str]]:
    handles, labels = [], []
    for axes in panels:
        for handle, label in zip(*axes.get_legend_handles_labels()):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    return handles, labels
