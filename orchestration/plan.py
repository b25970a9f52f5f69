"""`hiqc sweep plan SPEC [SPEC ...]`: what specs will train and what that costs, starting nothing.

Each spec's runs are matched by identity (orchestration/identity.py) against the FINISHED runs in its
reach (orchestration/reuse.py) and against the runs the specs listed before it will train, as running
them one after another would. Device-hours and wall time come from measured steps/s only: the
`perf/steps_per_second` of earlier runs of the same method and network size on the device, else
`bench/results` (`bench.train_throughput`); where neither has a figure the plan says `unknown` and the
command that measures it.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
from pathlib import Path
from typing import Any

from hiqc.schema import DEVICE_TAG, REUSED_FROM_TAG, STEPS_PER_SECOND_METRIC
from orchestration import cluster
from orchestration.identity import sweep_identities
from orchestration.reuse import Source, runs_in_reach, sources_by_identity, stores_in_reach
from orchestration.sweep import RunSpec, Sweep
from orchestration.sweep_files import answering_tracking_uri_of

BENCH_RESULTS = cluster.PROJECT_ROOT / "bench" / "results"
SECONDS_PER_HOUR = 3600


def network_size(config: dict[str, Any]) -> tuple[int, str]:
    """What a method's speed depends on besides the device: the batch and the hidden layers."""
    return config["batch_size"], json.dumps(config["hidden_dims"])


def measure_command(method: str) -> str:
    return f"python -m bench.train_throughput --methods {method} --seed-methods ''"


@dataclasses.dataclass
class Cell:
    """One method and environment of a spec."""

    method: str
    env: str
    runs_asked: int = 0
    runs_reused: int = 0
    runs_to_train: int = 0
    device_hours: float | None = 0.0  # of the runs to train; None: a speed is unknown
    device_hours_reused: float | None = 0.0  # what the reused runs would have taken


def add_hours(total: float | None, hours: float | None) -> float | None:
    return None if total is None or hours is None else total + hours


class Speeds:
    """Measured steps/s on one device by (method, batch, hidden layers): earlier runs' first, else the
    benchmarks'."""

    def __init__(self, device: str, bench_results: Path = BENCH_RESULTS):
        self.device = device
        self.from_runs: dict[tuple, list[float]] = {}
        self.from_bench: dict[tuple, float] = {}
        for path in sorted(bench_results.rglob("*.json")):
            result = json.loads(path.read_text())
            if result.get("benchmark") == "train_throughput" and result["machine"]["device"] == device:
                for row in result["paths"]:
                    size = (row["batch_size"], json.dumps(row["hidden_dims"]))
                    self.from_bench[(row["method"], *size)] = row["fused_steps_per_s"]

    def add_runs(self, sources: list[Source]) -> None:
        for source in sources:
            run = source.run
            speed = run.data.metrics.get(STEPS_PER_SECOND_METRIC)
            params = run.data.params
            if run.data.tags.get(DEVICE_TAG) != self.device or speed is None or REUSED_FROM_TAG in run.data.tags:
                continue
            size = (json.loads(params["batch_size"]), json.dumps(json.loads(params["hidden_dims"])))
            self.from_runs.setdefault((params["method"], *size), []).append(speed)

    def of(self, config: dict[str, Any]) -> float | None:
        key = (config["method"], *network_size(config))
        if key in self.from_runs:
            return sum(self.from_runs[key]) / len(self.from_runs[key])
        return self.from_bench.get(key)


def wall_hours(trial_hours: list[float], at_once: int) -> float:
    """The time `trial_hours` take run `at_once` at a time, each next trial on the first slot free."""
    slots = [0.0] * max(1, min(at_once, len(trial_hours)))
    for hours in trial_hours:
        heapq.heappush(slots, heapq.heappop(slots) + hours)
    return max(slots)


def plan(sweeps: list[Sweep], tracking_uri: str | None, device: str, bench_results: Path = BENCH_RESULTS) -> dict:
    """The plan of `sweeps` run one after another, as `--json` prints it."""
    speeds = Speeds(device, bench_results)
    reach_cache: dict[tuple[str, ...], dict] = {}
    planned: set[tuple[str, str]] = set()  # the identities (tag, value) the specs before will train
    unmeasured: dict[tuple, dict] = {}
    sweep_plans = []
    for sweep in sweeps:
        stores = tuple(stores_in_reach(sweep, answering_tracking_uri_of(sweep, tracking_uri)))
        if stores not in reach_cache:
            sources = runs_in_reach(list(stores))
            speeds.add_runs(sources)
            reach_cache[stores] = sources_by_identity(sources)
        finished = reach_cache[stores]
        identities = sweep_identities(sweep)
        cells: dict[tuple[str, str], Cell] = {}
        trial_hours: list[float | None] = []
        for trial in sweep.trials:
            hours_of_trial: list[float | None] = []
            for run in trial.runs:
                identity = identities[run.key]
                under = identity.under(sweep.spec.reuse)
                cell = cells.setdefault((run.method, run.env), Cell(run.method, run.env))
                cell.runs_asked += 1
                hours = run_hours(run, speeds, unmeasured)
                if sweep.spec.reuse != "never" and (under in finished or under in planned):
                    cell.runs_reused += 1
                    cell.device_hours_reused = add_hours(cell.device_hours_reused, hours)
                    continue
                cell.runs_to_train += 1
                cell.device_hours = add_hours(cell.device_hours, hours)
                planned.update(identity.tags().items())
                hours_of_trial.append(hours)
            if hours_of_trial:
                # A trial's seeds train together: it lasts as long as its slowest run.
                trial_hours.append(None if None in hours_of_trial else max(hours_of_trial))
        at_once = sweep.spec.max_concurrent_trials or len(trial_hours)
        cell_figures = [dataclasses.asdict(cell) for cell in cells.values()]
        sweep_plans.append(
            {
                "name": sweep.name,
                **totals(cell_figures),
                "trials_at_once": at_once,
                "wall_hours": None if None in trial_hours else wall_hours(trial_hours, at_once),
                "cells": cell_figures,
            }
        )
    walls = [sweep_plan["wall_hours"] for sweep_plan in sweep_plans]
    return {
        "device": device,
        **totals(sweep_plans),
        "wall_hours": None if None in walls else sum(walls),
        "sweeps": sweep_plans,
        "unmeasured": list(unmeasured.values()),
    }


COUNTS = ("runs_asked", "runs_reused", "runs_to_train")
HOURS = ("device_hours", "device_hours_reused")


def totals(figures: list[dict]) -> dict[str, Any]:
    """The sums of the counts and hours of `figures` (cells, or sweeps); hours unknown if any is."""
    summed: dict[str, Any] = {key: sum(item[key] for item in figures) for key in COUNTS}
    for key in HOURS:
        summed[key] = 0.0
        for item in figures:
            summed[key] = add_hours(summed[key], item[key])
    return summed


def run_hours(run: RunSpec, speeds: Speeds, unmeasured: dict[tuple, dict]) -> float | None:
    speed = speeds.of(run.config)
    if speed is None:
        batch, hidden = network_size(run.config)
        unmeasured.setdefault(
            (run.method, batch, hidden),
            {
                "method": run.method,
                "batch_size": batch,
                "hidden_dims": json.loads(hidden),
                "command": measure_command(run.method),
            },
        )
        return None
    return run.config["steps"] / speed / SECONDS_PER_HOUR


def hours_text(hours: float | None) -> str:
    return "unknown" if hours is None else f"{hours:,.1f}"


def print_plan(figures: dict) -> None:
    """The plan as `hiqc sweep plan` prints it: a line per method and environment of each spec, each
    spec's totals, the whole plan's, and how to measure any speed it lacks."""
    print(f"plan on device {figures['device']!r} (device-hours of one trial alone on the device):")
    header = (
        f"  {'sweep':<20} {'method':<8} {'environment':<34} {'asked':>5} {'reused':>6} {'train':>5} {'device-h':>9}"
    )
    print(header)
    for sweep_plan in figures["sweeps"]:
        for cell in sweep_plan["cells"]:
            print(
                f"  {sweep_plan['name']:<20} {cell['method']:<8} {cell['env']:<34} {cell['runs_asked']:>5} "
                f"{cell['runs_reused']:>6} {cell['runs_to_train']:>5} {hours_text(cell['device_hours']):>9}"
            )
    for sweep_plan in figures["sweeps"]:
        print(
            f"sweep {sweep_plan['name']}: {summary(sweep_plan)}; wall time {hours_text(sweep_plan['wall_hours'])} h "
            f"at {sweep_plan['trials_at_once']} trials at once"
        )
    print(f"total: {summary(figures)}; wall time {hours_text(figures['wall_hours'])} h, the specs one after another")
    for missing in figures["unmeasured"]:
        print(
            f"unknown steps/s of {missing['method']} at batch {missing['batch_size']}, hidden_dims "
            f"{missing['hidden_dims']} on {figures['device']!r}: measure it there with `{missing['command']}` "
            f"(or run one trial)"
        )


def summary(figures: dict) -> str:
    return (
        f"{figures['runs_asked']} runs asked, {figures['runs_reused']} reused, {figures['runs_to_train']} to train "
        f"({hours_text(figures['device_hours'])} device-hours; {hours_text(figures['device_hours_reused'])} saved)"
    )
