"""Reading a sweep's runs as the sweep grows: the report's load and `hiqc sweep status`'s reads at about
400 and 1,600 runs, without and with SQLite's planner statistics, and a whole report cold and warm (the
results cache).

The stores hold dashboards.demo's synthetic study (every method on every task, the policy ablation and
the sensitivity grids) with 4 and 16 seeds, 200 progress points per run and about one run in twelve left
running, written through the sweep's embedded MLflow server (`orchestration.embedded_tracking.MlflowServer`).

- load: `dashboards.fetch.load_runs` from the SQLite file, as `hiqc report` reads a sweep that has
  ended (results cache off);
- status: `hiqc sweep status`'s reads through the embedded server, as while the sweep runs: the sweep's
  runs, then each running run's progress (`orchestration.progress.run_progress`);
- report cold / warm: `hiqc report` of the smaller store with an empty results cache, then again, with
  the history requests each made.

"without" drops the statistics before each round and reads as the code did before; "with" drops them
too and reads as the code does now, taking them first (their cost included). Rounds interleave the
paths; the median is reported, and each path's ratio between the two sizes (4x the runs).

    python -m bench.store_reads [--seeds 4,16] [--rounds 3] [--stores DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sqlite3
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path

from bench import common

EXPERIMENT = "store-reads"
RUNNING_EVERY = 12
PROGRESS_EVERY = 5_000  # 200 progress points in the demo's 1M steps


def demo_of(seeds: int):
    from dashboards.demo import DemoSweep

    base = DemoSweep(experiment=EXPERIMENT, seeds=tuple(range(seeds)), log_every=PROGRESS_EVERY)
    identities = [(method, env, seed) for method in base.methods for env in base.envs for seed in base.seeds]
    return dataclasses.replace(base, running=tuple(identities[::RUNNING_EVERY]))


def build_store(directory: Path, seeds: int) -> tuple[Path, float | None]:
    """The store of `seeds` seeds in `directory` (kept between invocations), and the seconds writing it took."""
    from dashboards.demo import write_demo_sweep
    from orchestration.embedded_tracking import DATABASE_FILE, MlflowServer

    database, written = directory / DATABASE_FILE, directory / "written"
    if written.is_file():
        return database, None
    shutil.rmtree(directory, ignore_errors=True)
    server = MlflowServer(directory)
    started = time.perf_counter()
    server.start()
    try:
        server.wait_until_ready()
        write_demo_sweep(server.url, demo_of(seeds))
    finally:
        server.stop()
    seconds = time.perf_counter() - started
    written.write_text(f"{seconds:.1f}\n")
    return database, seconds


def drop_statistics(database: Path) -> None:
    with sqlite3.connect(database) as connection:
        for table in ("sqlite_stat1", "sqlite_stat4"):
            connection.execute(f"DROP TABLE IF EXISTS {table}")


def load(database: Path, with_statistics: bool) -> int:
    from dashboards import fetch

    drop_statistics(database)
    taken = fetch.give_planner_statistics
    if not with_statistics:
        fetch.give_planner_statistics = lambda database: False
    try:
        return len(fetch.load_runs(EXPERIMENT, f"sqlite:///{database}").runs)
    finally:
        fetch.give_planner_statistics = taken


def status_reads(database: Path, url: str, with_statistics: bool) -> int:
    from orchestration.progress import run_progress
    from orchestration.store_reads import give_planner_statistics
    from orchestration.tracking import client_for, sweep_runs

    drop_statistics(database)
    if with_statistics:
        give_planner_statistics(database)  # as orchestration.embedded_tracking.EmbeddedTracking.read_uri does
    client = client_for(url)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    runs = sweep_runs(client, experiment.experiment_id, EXPERIMENT)
    running = [run for run in runs.values() if run.info.status == "RUNNING"]
    for run in running:
        run_progress(client, run, 1_000_000)
    return len(running)


def timed(function, *args) -> tuple[float, object]:
    started = time.perf_counter()
    result = function(*args)
    return time.perf_counter() - started, result


def measure_size(database: Path, rounds: int) -> dict:
    from orchestration.embedded_tracking import MlflowServer

    paths = ("load without", "load with", "status without", "status with")
    times: dict[str, list[float]] = {name: [] for name in paths}
    server = MlflowServer(database.parent)
    server.start()
    try:
        server.wait_until_ready()
        load(database, True)  # imports MLflow and opens the file once, outside the timings
        for _ in range(rounds):
            for with_statistics in (False, True):
                label = "with" if with_statistics else "without"
                seconds, runs = timed(load, database, with_statistics)
                times[f"load {label}"].append(seconds)
                seconds, running = timed(status_reads, database, server.url, with_statistics)
                times[f"status {label}"].append(seconds)
    finally:
        server.stop()
    return {"runs": runs, "running": running, **{name: statistics.median(values) for name, values in times.items()}}


def report_cold_and_warm(database: Path, rounds: int, work: Path) -> dict:
    from mlflow import MlflowClient

    reads: Counter = Counter()
    original = MlflowClient.get_metric_history

    def counted(self, run_id, key):
        reads["calls"] += 1
        return original(self, run_id, key)

    MlflowClient.get_metric_history = counted
    times: dict[str, list[float]] = {"cold": [], "warm": []}
    calls: dict[str, int] = {}
    try:
        for index in range(rounds):
            cache = work / f"cache-{index}"
            for kind in ("cold", "warm"):
                reads.clear()
                seconds, _ = timed(report, database, work / "report", cache)
                times[kind].append(seconds)
                calls[kind] = reads["calls"]
    finally:
        MlflowClient.get_metric_history = original
    return {
        "report cold": statistics.median(times["cold"]),
        "report warm": statistics.median(times["warm"]),
        "history calls cold": calls["cold"],
        "history calls warm": calls["warm"],
    }


def report(database: Path, out: Path, cache: Path):
    from dashboards.report import generate_report

    return generate_report(EXPERIMENT, out, tracking_uri=f"sqlite:///{database}", cache_dir=cache)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.store_reads", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=common.csv_list(int), default=[4, 16], help="seeds of each store")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument(
        "--stores",
        type=Path,
        default=Path(tempfile.gettempdir()) / "hiqc-store-reads",
        help="where the stores are written, and found again by a later invocation",
    )
    parser.add_argument("--out", default=None, help="results file (default bench/results/store_reads.json)")
    args = parser.parse_args(argv)
    os.environ["HIQC_RESULTS_CACHE"] = "off"
    os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"  # a line per run written through the server

    sizes = []
    for seeds in args.seeds:
        database, write_seconds = build_store(args.stores / f"seeds-{seeds}", seeds)
        written = f" (written in {write_seconds:.0f} s)" if write_seconds else ""
        print(f"store of {seeds} seeds at {database}{written}", flush=True)
        sizes.append({"seeds": seeds, "write_seconds": write_seconds, **measure_size(database, args.rounds)})
    with tempfile.TemporaryDirectory(prefix="store-reads-report-") as work:
        smallest = args.stores / f"seeds-{min(args.seeds)}" / "mlflow.db"
        reports = report_cold_and_warm(smallest, args.rounds, Path(work))

    columns = [
        ("runs", "runs", "d"),
        ("running", "running", "d"),
        ("load without", "load, no stats (s)", ".1f"),
        ("load with", "load (s)", ".1f"),
        ("status without", "status, no stats (s)", ".1f"),
        ("status with", "status (s)", ".1f"),
    ]
    common.print_table(sizes, columns)
    ratios = {}
    if len(sizes) >= 2:
        small, large = sizes[0], sizes[-1]
        ratios = {name: large[name] / small[name] for name, _, _ in columns[2:]}
        ratios["runs"] = large["runs"] / small["runs"]
        print("ratio (largest / smallest): " + ", ".join(f"{name} {value:.1f}" for name, value in ratios.items()))
    print(
        f"report of the {sizes[0]['runs']}-run store: cold {reports['report cold']:.1f} s "
        f"({reports['history calls cold']} history calls), warm {reports['report warm']:.1f} s "
        f"({reports['history calls warm']} history calls)"
    )
    payload = {"rounds": args.rounds, "sizes": sizes, "ratios": ratios, **reports}
    path = common.write_results("store_reads", payload, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
