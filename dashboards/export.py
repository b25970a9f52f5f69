"""The raw data of a report, for one's own statistics (`hiqc report ... --export DIR`).

The export directory holds:

- `scores.csv`: one row per method, variant, environment, task, seed and evaluation step of every
  FINISHED run, with that evaluation's success rate on the task (and the run's id);
- `runs.csv`: every expected run of the table, with its status (`dashboards.aggregate.RUN_STATUSES`)
  and, for a used run, the evaluation step the table takes;
- `scores.npz`: the final scores as rliable expects them: for each method of the main table, an array
  with one row per seed (run) and one column per environment (task), NaN where that seed has no
  score on that environment;
- `export.json`: the step selection, the bootstrap's resamples and seed, the environments of the
  npz columns and the seeds of its rows.

:func:`table_from_export` rebuilds the table from those files alone; its Markdown is the report's
table.md. An export directory that exists and holds anything is refused unless replaced (`--force`):
the export is written into a folder beside it and renamed into place, so a reader finds the old
export or the new one whole, never a mix.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from dashboards.aggregate import (
    MISSING,
    RUN_STATUSES,
    USED,
    Cell,
    Column,
    ResultTable,
    assemble_table,
    column_of,
)
from dashboards.bootstrap import mean_ci
from dashboards.fetch import SweepRuns
from hiqc.errors import fail
from hiqc.schema import EVAL_TASK_METRICS, TASK_IDS, task_result

SCORES_CSV, RUNS_CSV, SCORES_NPZ, MANIFEST = "scores.csv", "runs.csv", "scores.npz", "export.json"
SCORE_FIELDS = ("method", "variant", "env", "task", "seed", "step", "success", "run_id")
RUN_FIELDS = ("method", "variant", "env", "seed", "status", "step", "run_id")


def check_export_directory(directory: Path, force: bool) -> None:
    """Before anything is read: `directory` may receive an export (one line naming it otherwise)."""
    if directory.exists() and not directory.is_dir():
        fail(f"--export: {directory} is a file; give a directory (new, empty, or replaced with --force)")
    if directory.is_dir() and any(directory.iterdir()) and not force:
        fail(f"--export: {directory} exists and is not empty; give a new or empty directory, or --force to replace it")


def write_export(sweep: SweepRuns, table: ResultTable, main: ResultTable, directory: Path, force: bool) -> None:
    """Write the export of `table` (every column; `main`: the columns of table.md) into `directory`."""
    directory = Path(directory)
    check_export_directory(directory, force)
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.partial-", dir=directory.parent))
    try:
        (staging / SCORES_CSV).write_text(_scores_csv(sweep, table), encoding="utf-8")
        (staging / RUNS_CSV).write_text(_runs_csv(sweep, table), encoding="utf-8")
        seeds = _write_npz(main, staging / SCORES_NPZ)
        manifest = {
            "step": table.step,
            "n_resamples": table.n_resamples,
            "bootstrap_seed": table.bootstrap_seed,
            "main_columns": [[column.method, column.variant] for column in main.columns],
            "npz_tasks": list(main.envs),
            "npz_seeds": seeds,
        }
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
        _replace_directory(staging, directory)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def table_from_export(directory: Path) -> ResultTable:
    """The table of table.md, rebuilt from an export: its cells, statuses, means and CIs."""
    directory = Path(directory)
    manifest = json.loads((directory / MANIFEST).read_text(encoding="utf-8"))
    success: dict[tuple[str, str, int], float] = {}  # (run id, task, step) -> success rate
    for row in _rows(directory / SCORES_CSV):
        success[(row["run_id"], row["task"], int(row["step"]))] = float(row["success"])
    main_columns = {Column(method, variant) for method, variant in manifest["main_columns"]}
    by_cell: dict[tuple[str, Column], list[dict]] = defaultdict(list)
    for row in _rows(directory / RUNS_CSV):
        column = Column(row["method"], row["variant"])
        if column in main_columns:
            by_cell[(row["env"], column)].append(row)
    n_resamples, seed = manifest["n_resamples"], manifest["bootstrap_seed"]
    cells = {}
    for (env, column), rows in by_cell.items():
        rows.sort(key=lambda row: int(row["seed"]))
        used = [row for row in rows if row["status"] == USED]
        scores = tuple(
            float(np.mean([success[(row["run_id"], task_result(task), int(row["step"]))] for task in TASK_IDS]))
            for row in used
        )
        cells[(env, column)] = Cell(
            env=env,
            column=column,
            seeds=tuple(int(row["seed"]) for row in used),
            scores=scores,
            steps=tuple(int(row["step"]) for row in used),
            estimate=mean_ci(scores, n_resamples, seed) if scores else None,
            expected_seeds=len(rows),
            status_counts={status: sum(row["status"] == status for row in rows) for status in RUN_STATUSES},
            missing_seeds=tuple(int(row["seed"]) for row in rows if row["status"] == MISSING),
        )
    return assemble_table(cells, manifest["step"], n_resamples, seed, ())


def _scores_csv(sweep: SweepRuns, table: ResultTable) -> str:
    order = {env: index for index, env in enumerate(table.envs)}
    runs = sorted(
        (run for run in sweep.runs if run.histories and column_of(run) in table.columns and run.env in order),
        key=lambda run: (column_of(run).sort_key(), order[run.env], run.seed),
    )
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(SCORE_FIELDS)
    for run in runs:
        for task, metric in zip(TASK_IDS, EVAL_TASK_METRICS):
            for step, value in run.histories[metric]:
                writer.writerow(
                    [run.method, run.variant, run.env, task_result(task), run.seed, step, repr(value), run.run_id]
                )
    return buffer.getvalue()


def _runs_csv(sweep: SweepRuns, table: ResultTable) -> str:
    """Every expected run of every cell: the used ones with the step the table takes."""
    runs: dict[tuple[str, Column], dict[int, object]] = defaultdict(dict)
    for run in sweep.runs:
        runs[(run.env, column_of(run))][run.seed] = run
    issues = {issue.run.run_id: issue.status for issue in table.issues}
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(RUN_FIELDS)
    for env in table.envs:
        for column in table.columns:
            cell = table.cell(env, column)
            if cell is None:
                continue
            used_steps = dict(zip(cell.seeds, cell.steps))
            cell_runs = runs[(env, column)]
            for seed in sorted({*cell_runs, *cell.missing_seeds}):
                run = cell_runs.get(seed)
                if run is None:
                    status, step, run_id = MISSING, "", ""
                else:
                    status = USED if seed in used_steps else issues[run.run_id]
                    step, run_id = used_steps.get(seed, ""), run.run_id
                writer.writerow([column.method, column.variant, env, seed, status, step, run_id])
    return buffer.getvalue()


def _write_npz(main: ResultTable, path: Path) -> dict[str, list[int]]:
    """rliable's score matrices of the main table's columns; returns each matrix's row seeds."""
    arrays, seeds = {}, {}
    for column in main.columns:
        cells = [main.cell(env, column) for env in main.envs]
        column_seeds = sorted({seed for cell in cells if cell is not None for seed in cell.seeds})
        matrix = np.full((len(column_seeds), len(main.envs)), np.nan)
        for task_index, cell in enumerate(cells):
            for seed, score in zip(cell.seeds if cell else (), cell.scores if cell else ()):
                matrix[column_seeds.index(seed), task_index] = score
        key = column.method if column.is_default else f"{column.method}/{column.variant}"
        arrays[key], seeds[key] = matrix, column_seeds
    np.savez(path, **arrays)
    return seeds


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def _replace_directory(staging: Path, directory: Path) -> None:
    """Rename `staging` to `directory`, the previous `directory` (if any) set aside and removed after."""
    if not directory.exists():
        os.replace(staging, directory)
        return
    previous = Path(tempfile.mkdtemp(prefix=f".{directory.name}.previous-", dir=directory.parent))
    os.replace(directory, previous / directory.name)
    os.replace(staging, directory)
    shutil.rmtree(previous, ignore_errors=True)
