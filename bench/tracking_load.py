"""Trial-like writers against a tracking server: do trials wait on tracking, and does anything get lost?

Each writer is one trial as `orchestration.trainable` runs it: a `RetryingClient`, a `MetricWriter` and
a `RunLogger` attached to its own run. Every log period it logs a training step (3 points), every 10th
period an evaluation (6 points), and every 20th period it checkpoints through the trainable's
`CheckpointReports` (a checkpoint is reported once its metrics are stored). The writers start together
(`aligned`, as a wave of trials started by one sweep) or at random offsets within a period. They run as
threads of a few processes (a process each would exhaust this machine's memory long before the server),
each with its own client.

Recorded per server: points scheduled, stored, lost and stored twice (read back from the server); the
log requests and how many failed (each was sent again); the p50 / p99 latency of a request; what the
training thread waited: the p99 and longest wait in a log call, and at a checkpoint; and how long after
its saving a checkpoint was reported.

    python -m bench.tracking_load [--writers 64] [--period 0.5] [--seconds 120] [--phase aligned]
                                  [--tracking-uri URL]   (default: a new embedded server)
"""

from __future__ import annotations

import argparse
import multiprocessing
import random
import statistics
import tempfile
import threading
import time
from pathlib import Path

import yaml

from bench import common

TRAIN_POINTS = ("train/total_loss", "train/actor_loss", "perf/steps_per_second")
EVAL_EVERY = 10
CHECKPOINT_EVERY = 20
PROCESSES = 8
EXPERIMENT = "tracking-load"
POINTMAZE = "pointmaze-medium-navigate-v0"


def load_spec(name: str, writers: int) -> str:
    return yaml.safe_dump(
        {
            "name": name,
            "methods": ["gcbc"],
            "environments": [{"id": POINTMAZE, "source": "generate", "episodes": 10, "episode_steps": 100}],
            "seeds": list(range(writers)),
            "storage": str(Path(tempfile.gettempdir()) / "hiqc-tracking-load"),
        }
    )


class TimedClient:
    """An MlflowClient whose log_batch requests are timed, failures counted."""

    def __init__(self, client):
        self.client = client
        self.latencies: list[float] = []
        self.failures = 0

    def log_batch(self, *args, **kwargs):
        started = time.perf_counter()
        try:
            return self.client.log_batch(*args, **kwargs)
        except Exception:
            self.failures += 1
            raise
        finally:
            self.latencies.append(time.perf_counter() - started)

    def __getattr__(self, name):
        return getattr(self.client, name)


def one_writer(url: str, experiment_id: str, spec_text: str, index: int, start: float, args) -> dict:
    """One trial-like writer: attach, log on schedule until `args.seconds` have passed, finish."""
    from orchestration.sweep import parse_spec
    from orchestration.tracking import RunLogger, client_for
    from orchestration.tracking_writes import MetricWriter, RetryingClient
    from orchestration.trainable import CheckpointReports

    run = parse_spec(spec_text, "load.yaml").runs[index]
    timed = TimedClient(client_for(url))
    client = RetryingClient(timed)
    log_waits, checkpoint_waits, report_delays, scheduled = [], [], [], 0
    offset = 0.0 if args.phase == "aligned" else random.Random(index).uniform(0, args.period)
    with MetricWriter(client) as writer:
        logger = RunLogger.attach(client, writer, experiment_id, run, spec_text, "load")
        reports = CheckpointReports(writer, lambda metrics: report_delays.append(time.time() - metrics["saved_at"]))
        ticks = int(args.seconds / args.period)
        for step in range(1, ticks + 1):
            time.sleep(max(0.0, start + offset + step * args.period - time.time()))
            started = time.perf_counter()
            logger.log_train(step, {name: 1.0 / step for name in TRAIN_POINTS})
            scheduled += len(TRAIN_POINTS)
            if step % EVAL_EVERY == 0:
                logger.log_eval(step, {f"task{task}": 0.5 for task in range(1, 6)} | {"overall": 0.5})
                scheduled += 6
            reports.poll()
            log_waits.append(time.perf_counter() - started)
            if step % CHECKPOINT_EVERY == 0:  # as the trainable's on_checkpoint
                started = time.perf_counter()
                reports.files_changing()
                reports.saved({"step": step, "saved_at": time.time()})
                checkpoint_waits.append(time.perf_counter() - started)
        started = time.perf_counter()
        reports.close()
        logger.finish()
        drain = time.perf_counter() - started
    return {
        "run_id": logger.run_id,
        "scheduled": scheduled,
        "log_waits": log_waits,
        "checkpoint_waits": checkpoint_waits,
        "report_delays": report_delays,
        "drain": drain,
        "latencies": timed.latencies,
        "failures": timed.failures,
    }


def writer_process(url: str, experiment_id: str, spec_text: str, indices: list[int], start: float, args) -> list:
    """The writers `indices`, as threads of this process; a writer that fails is returned as its error."""
    results: list = [None] * len(indices)

    def write(slot: int, index: int) -> None:
        try:
            results[slot] = one_writer(url, experiment_id, spec_text, index, start, args)
        except Exception as err:
            results[slot] = {"error": f"{type(err).__name__}: {err}"[:300]}

    threads = [threading.Thread(target=write, args=(slot, index)) for slot, index in enumerate(indices)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return results


def stored_points(url: str, run_id: str) -> tuple[int, int]:
    """(distinct points, rows) of a run's metrics on the server."""
    from orchestration.tracking import client_for

    client = client_for(url)
    distinct = rows = 0
    for key in client.get_run(run_id).data.metrics:
        history = client.get_metric_history(run_id, key)
        rows += len(history)
        distinct += len({point.step for point in history})
    return distinct, rows


def percentile(values: list[float], fraction: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


def measure(url: str, writers: int, period: float, seconds: float, phase: str) -> dict:
    """`writers` trial-like writers against the server at `url` for `seconds`."""
    from orchestration.tracking import client_for, experiment_id_for

    args = argparse.Namespace(period=period, seconds=seconds, phase=phase)
    name = f"{EXPERIMENT}-{writers}x{period:g}s-{phase}-{int(time.time())}"
    spec_text = load_spec(name, writers)
    experiment_id = experiment_id_for(client_for(url), f"hiqc-{name}")
    processes = min(PROCESSES, writers)
    groups = [list(range(writers))[slot::processes] for slot in range(processes)]
    start = time.time() + 10.0  # every process imported and attached before the first tick
    context = multiprocessing.get_context("spawn")
    with context.Pool(processes) as pool:
        outcomes = pool.starmap(
            writer_process, [(url, experiment_id, spec_text, group, start, args) for group in groups]
        )
    results = [result for outcome in outcomes for result in outcome]
    done = [result for result in results if "error" not in result]
    stored = [stored_points(url, result["run_id"]) for result in done]
    scheduled = sum(result["scheduled"] for result in done)
    latencies = [value for result in done for value in result["latencies"]]
    log_waits = [value for result in done for value in result["log_waits"]]
    checkpoint_waits = [value for result in done for value in result["checkpoint_waits"]]
    report_delays = [value for result in done for value in result["report_delays"]]
    return {
        "writers": writers,
        "period_s": period,
        "phase": phase,
        "seconds": seconds,
        "writers_failed": len(results) - len(done),
        "writer_errors": sorted({result["error"] for result in results if "error" in result}),
        "points_scheduled": scheduled,
        "points_stored": sum(distinct for distinct, _ in stored),
        "points_lost": scheduled - sum(distinct for distinct, _ in stored),
        "points_stored_twice": sum(rows - distinct for distinct, rows in stored),
        "requests": len(latencies),
        "requests_failed": sum(result["failures"] for result in done),
        "request_p50_s": percentile(latencies, 0.5),
        "request_p99_s": percentile(latencies, 0.99),
        "log_wait_p99_s": percentile(log_waits, 0.99),
        "log_wait_max_s": max(log_waits, default=None),
        "checkpoint_wait_p99_s": percentile(checkpoint_waits, 0.99),
        "checkpoint_wait_max_s": max(checkpoint_waits, default=None),
        "checkpoints_reported": len(report_delays),
        "report_delay_p50_s": percentile(report_delays, 0.5),
        "report_delay_max_s": max(report_delays, default=None),
        "drain_max_s": max((result["drain"] for result in done), default=None),
        "drain_median_s": statistics.median([result["drain"] for result in done]) if done else None,
    }


COLUMNS = [
    ("server", "server", ""),
    ("writers", "writers", "d"),
    ("period_s", "period s", "g"),
    ("phase", "phase", ""),
    ("points_stored", "stored", "d"),
    ("points_scheduled", "scheduled", "d"),
    ("points_lost", "lost", "d"),
    ("points_stored_twice", "twice", "d"),
    ("writers_failed", "writers failed", "d"),
    ("requests", "requests", "d"),
    ("requests_failed", "failed (resent)", "d"),
    ("request_p50_s", "request p50 s", ".3f"),
    ("request_p99_s", "request p99 s", ".3f"),
    ("log_wait_max_s", "log wait max s", ".4f"),
    ("checkpoint_wait_p99_s", "checkpoint wait p99 s", ".4f"),
    ("checkpoint_wait_max_s", "checkpoint wait max s", ".4f"),
    ("report_delay_p50_s", "report delay p50 s", ".2f"),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--writers", type=int, default=64)
    parser.add_argument("--period", type=float, default=0.5, help="seconds between two log calls of a writer")
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--phase", choices=("aligned", "random"), default="aligned")
    parser.add_argument("--tracking-uri", help="an existing server (default: a new embedded server over SQLite)")
    parser.add_argument("--out", help="the JSON file (default bench/results/tracking_load.json)")
    args = parser.parse_args()
    if args.tracking_uri:
        row = {
            "server": args.tracking_uri,
            **measure(args.tracking_uri, args.writers, args.period, args.seconds, args.phase),
        }
    else:
        from orchestration.embedded_tracking import MlflowServer

        with tempfile.TemporaryDirectory() as directory:
            server = MlflowServer(Path(directory))
            server.start()
            try:
                server.wait_until_ready()
                row = {"server": "embedded", **measure(server.url, args.writers, args.period, args.seconds, args.phase)}
            finally:
                server.stop()
    common.print_table([row], COLUMNS)
    print(common.write_results("tracking_load", {"rows": [row]}, args.out))


if __name__ == "__main__":
    main()
