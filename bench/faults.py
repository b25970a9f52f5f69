"""Faults injected into a real sweep on a two-node cluster without a shared disk (as tests/test_cluster.py
starts it, from bench/local_cluster.py: a Ray head and a worker node in its own mount namespace, the
sweep's storage in an S3-compatible object store, MLflow on PostgreSQL), and what each costs.

The same small sweep (2 trials x 2 seeds, tiny networks, frequent checkpoints, a Tune retry budget that
rides out every fault) runs once without a fault and once per fault, each under its own name:

    1 a trial's worker process SIGKILLed between two checkpoints
    2 the same process SIGTERMed (a preempted machine's warning)
    3 the driver (`hiqc sweep run`) SIGKILLed, then `hiqc sweep resume`
    4 the worker node's raylet SIGKILLed, and the node started again
    5 the MLflow tracking server stopped, then started again on its port and database
    6 PostgreSQL stopped under the tracking server, then started again
    7 the object store stopped while the trials checkpoint, then started again (its objects kept)
    8 the worker node's dataset cache on a full filesystem: that node's trial fails with one reason
      (no retries), and the other trial, on the head, finishes untouched

For each it reads, straight from the PostgreSQL backend store: whether every run ended FINISHED, the
runs lost and duplicated (by the run-key tag), the metric steps lost and logged twice (rows per run,
metric and step against the training schedule), the runs left RUNNING after the driver ended, and the
re-attaches (`hiqc.attempts`); from the driver's event log, Tune's retries; and the wall time beside
the baseline's.

Then, on the same cluster, trial-like writers (`bench/tracking_load.py`: 64 started together, each a
`MetricWriter` and `CheckpointReports` as in a trial) log for two minutes against an embedded server
(SQLite) and against the cluster's PostgreSQL one, at each log period: points lost and stored twice,
failed requests, and what the training thread waited on logging.

    python -m bench.faults [--faults 1,5] [--steps 5000] [--load-seconds 120] [--load-periods 0.5,5]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import yaml

from bench import common, tracking_load
from bench.local_cluster import (
    BIN,
    IsolatedCluster,
    ObjectStore,
    Postgres,
    TrackingServer,
    isolation_problem,
    postgres_bin,
    trial_workers,
    wait_until,
)
from hiqc.schema import ATTEMPTS_TAG, FAILURE_TAG, STEPS_PER_SECOND_METRIC, run_key_of
from orchestration.datasets import NODE_CACHE
from orchestration.embedded_tracking import MlflowServer
from orchestration.sweep import parse_spec
from orchestration.tracking import git_commit

POINTMAZE = "pointmaze-medium-navigate-v0"
TINY_OVERRIDES = {"hidden_dims": [32, 32], "batch_size": 64}
LOG_EVERY, EVAL_EVERY, CHECKPOINT_EVERY = 250, 1000, 1000
# Faults strike once a run has logged this step: after two checkpoints, halfway to the third.
TRIGGER_STEP = 2 * CHECKPOINT_EVERY + LOG_EVERY
ISOLATED = "isolated_node"
TRACKING_OUTAGE_S = 60
DATABASE_OUTAGE_S = 10
STORE_OUTAGE_S = 30
# Enough Tune retries to ride out every fault (the full disk's sweep has none: its failure is for good).
MAX_FAILURES = 10
# A filesystem too small for any dataset file: its lock files (empty) fit, a dataset does not.
FULL_CACHE_SIZE = "8k"
SWEEP_TIMEOUT_S = 900
COLUMN_HEADERS = {
    "failed": "FAILED",
    "runs_duplicated": "runs twice",
    "left_running": "left RUNNING",
    "reattaches": "re-attaches",
    "tune_retries": "Tune retries",
}
ACTOR_EXIT_TIMEOUT_S = 120
# The tracking load: a wave of trials started together.
LOAD_WRITERS = 64


class Bed:
    """The cluster and its services, started once for all the sweeps; the driver's files are hidden from the
    worker node."""

    def __init__(self, root: Path):
        self.root = root
        logs = root / "logs"
        logs.mkdir(parents=True)
        self.logs = logs
        self.store = ObjectStore(logs / "s3.log")
        self.postgres = Postgres()
        artifacts = f"s3://{self.store.bucket}/mlflow-artifacts"
        self.tracking = TrackingServer(self.postgres, artifacts, {**os.environ, **self.store.env}, logs / "mlflow.log")
        token = secrets.token_hex(32)
        self.cluster = IsolatedCluster(self.store.env, token, logs, hidden=[root], isolated=ISOLATED)
        self.tracking.wait_until_ready()
        # This process reads the trials' actors through the state API, with the cluster's token.
        os.environ.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token)
        driver_tmp = root / "driver-tmp"
        driver_tmp.mkdir()
        # Every trial's lines in the driver's log, not Ray's "[repeated Nx]" (its steps resumed from are counted).
        self.driver_env = {**self.cluster.env, "TMPDIR": str(driver_tmp), "RAY_DEDUP_LOGS": "0"}
        self.storage = f"s3://{self.store.bucket}/sweeps"
        self.worker_restarts = 0

    def stop(self) -> None:
        for part in (self.cluster, self.tracking, self.postgres, self.store):
            with contextlib.suppress(Exception):
                part.stop()


def spec_text(bed: Bed, name: str, steps: int, max_failures: int) -> str:
    spec = {
        "name": name,
        "methods": ["gcbc"],
        "seeds": [0, 1, 2, 3],
        "seeds_per_trial": 2,
        "overrides": TINY_OVERRIDES,
        "training": {
            "steps": steps,
            "log_every": LOG_EVERY,
            "eval_every": EVAL_EVERY,
            "eval_episodes": 1,
            "checkpoint_every": CHECKPOINT_EVERY,
        },
        "environments": [{"id": POINTMAZE, "source": "generate", "episodes": 20, "episode_steps": 200}],
        "storage": bed.storage,
        "mlflow": {"tracking_uri": bed.tracking.url},
        # One trial on each node (1 CPU each).
        "resources": {"cpu": 1},
        "max_concurrent_trials": 2,
        "max_failures": max_failures,
    }
    return yaml.safe_dump(spec, sort_keys=False)


def query(bed: Bed, sql: str, **params) -> list:
    import sqlalchemy

    with bed.postgres.connection() as connection:
        return connection.execute(sqlalchemy.text(sql), params).all()


def trained_to(bed: Bed, experiment: str) -> int:
    """The furthest step any run of `experiment` has logged, from the backend store (whatever MLflow's state)."""
    (found,) = query(
        bed,
        "SELECT max(metrics.step) FROM metrics JOIN runs ON runs.run_uuid = metrics.run_uuid "
        "JOIN experiments ON experiments.experiment_id = runs.experiment_id "
        "WHERE experiments.name = :name AND metrics.key = :key",
        name=experiment,
        key=STEPS_PER_SECOND_METRIC,
    )
    return found[0] or 0


class Sweep:
    """One sweep of the bench: its spec, its drivers (a fault may start a second one) and their logs."""

    def __init__(self, bed: Bed, name: str, steps: int, max_failures: int = MAX_FAILURES):
        self.bed, self.name = bed, name
        self.text = spec_text(bed, name, steps, max_failures)
        self.path = bed.root / f"{name}.yaml"
        self.path.write_text(self.text)
        self.runs = parse_spec(self.text, name).runs
        self.logs: list[Path] = []
        self.exit_codes: list[int] = []
        self.hung = False
        self.driver: subprocess.Popen | None = None
        self.struck_at: int | None = None  # the furthest step any run had logged when the fault struck

    def start(self, *command: str) -> None:
        log = self.bed.logs / f"{self.name}-driver-{len(self.logs)}.log"
        self.logs.append(log)
        with log.open("w") as out:
            self.driver = subprocess.Popen(
                [str(BIN / "hiqc"), "sweep", *command, "--address", self.bed.cluster.gcs],
                env=self.bed.driver_env,
                stdout=out,
                stderr=subprocess.STDOUT,
            )

    def run(self) -> None:
        self.start("run", str(self.path))

    def resume(self) -> None:
        self.start("resume", self.name, "--storage", self.bed.storage)

    def wait_for_trigger(self) -> None:
        wait_until(
            lambda: trained_to(self.bed, self.name) >= TRIGGER_STEP or not self.running(),
            SWEEP_TIMEOUT_S,
            f"sweep {self.name} to reach step {TRIGGER_STEP}",
            interval=1.0,
        )
        if self.driver.poll() is not None:
            raise RuntimeError(f"sweep {self.name} ended before its fault: {self.output()[-3000:]}")
        self.struck_at = trained_to(self.bed, self.name)

    def running(self) -> bool:
        """Whether the driver still runs; an AssertionError if a Ray node died by itself meanwhile."""
        self.bed.cluster.check_alive()
        return self.driver.poll() is None

    def wait(self, deadline: float) -> None:
        """Until the driver exits; past `deadline` it is hung, and stopped (Ctrl-C, then SIGKILL)."""
        while self.running() and time.monotonic() < deadline:
            time.sleep(1.0)
        if self.driver.poll() is None:
            self.hung = True
            self.driver.send_signal(signal.SIGINT)
            try:
                self.driver.wait(120)
            except subprocess.TimeoutExpired:
                self.driver.kill()
        self.exit_codes.append(self.driver.wait())

    def output(self) -> str:
        return "".join(log.read_text() for log in self.logs)


def wait_for_no_trials(bed: Bed) -> None:
    """Until no trial actor is alive (a killed driver's go with it, a moment later)."""
    wait_until(lambda: not trial_workers(bed.cluster.dashboard), ACTOR_EXIT_TIMEOUT_S, "the trials' actors to exit")


def kill_trial_worker(sweep: Sweep, signum: int) -> str:
    sweep.wait_for_trigger()
    (actor, *_) = wait_until(lambda: trial_workers(sweep.bed.cluster.dashboard), 60, "a trial's actor")
    os.kill(actor.pid, signum)
    node = "worker" if actor.node_id != head_node_id(sweep.bed) else "head"
    return f"{signal.Signals(signum).name} to trial worker pid {actor.pid} on the {node} node"


def head_node_id(bed: Bed) -> str:
    from ray.util.state import list_nodes

    (head,) = [node for node in list_nodes(address=bed.cluster.dashboard) if node.is_head_node]
    return head.node_id


def kill_driver(sweep: Sweep) -> str:
    sweep.wait_for_trigger()
    sweep.driver.kill()
    sweep.exit_codes.append(sweep.driver.wait())
    wait_for_no_trials(sweep.bed)
    sweep.resume()
    return "SIGKILL to the driver, then `hiqc sweep resume`"


def kill_worker_raylet(sweep: Sweep) -> str:
    sweep.wait_for_trigger()
    bed = sweep.bed
    os.kill(bed.cluster.worker.raylet_pid(), signal.SIGKILL)
    bed.worker_restarts += 1
    bed.cluster.restart_worker(bed.worker_restarts)
    return "SIGKILL to the worker node's raylet, then the node started again"


def outage(stop, start, seconds: float, what: str):
    """A fault: `stop(bed)` once the sweep reaches the trigger step, `start(bed)` `seconds` later."""

    def inject(sweep: Sweep) -> str:
        sweep.wait_for_trigger()
        stop(sweep.bed)
        time.sleep(seconds)
        start(sweep.bed)
        return f"{what} for {seconds} s"

    return inject


def start_tracking(bed: Bed) -> None:
    bed.tracking.start()
    bed.tracking.wait_until_ready()


FULL_DISK = 8


def fill_worker_cache(bed: Bed) -> None:
    bed.cluster.in_worker_mounts("mkdir", "-p", str(NODE_CACHE))
    bed.cluster.in_worker_mounts("mount", "-t", "tmpfs", "-o", f"size={FULL_CACHE_SIZE}", "tmpfs", str(NODE_CACHE))


def empty_worker_cache(bed: Bed) -> None:
    bed.cluster.in_worker_mounts("umount", str(NODE_CACHE))


# number: (name, what injects it once the sweep's driver runs).
FAULTS = {
    1: ("SIGKILL trial worker", lambda sweep: kill_trial_worker(sweep, signal.SIGKILL)),
    2: ("SIGTERM trial worker", lambda sweep: kill_trial_worker(sweep, signal.SIGTERM)),
    3: ("SIGKILL driver + resume", kill_driver),
    4: ("SIGKILL worker raylet", kill_worker_raylet),
    5: (
        "MLflow server down",
        outage(lambda bed: bed.tracking.stop(), start_tracking, TRACKING_OUTAGE_S, "MLflow server stopped"),
    ),
    6: (
        "PostgreSQL restart",
        outage(
            lambda bed: bed.postgres.shut_down(),
            lambda bed: bed.postgres.start(),
            DATABASE_OUTAGE_S,
            "PostgreSQL stopped (fast) under the tracking server",
        ),
    ),
    7: (
        "object store down",
        outage(
            lambda bed: bed.store.stop(),
            lambda bed: bed.store.start(),
            STORE_OUTAGE_S,
            "object store stopped while the trials checkpoint (its objects kept)",
        ),
    ),
    FULL_DISK: ("full dataset cache", lambda sweep: f"a {FULL_CACHE_SIZE} tmpfs over the worker's {NODE_CACHE}"),
}


def expected_steps(config: dict) -> tuple[list[int], list[int]]:
    """(train/log steps, evaluation steps) of a run's schedule."""
    return (
        list(range(config["log_every"], config["steps"] + 1, config["log_every"])),
        list(range(config["eval_every"], config["steps"] + 1, config["eval_every"])),
    )


def measure(sweep: Sweep, wall_s: float) -> dict:
    """What the sweep left in the backend store and its drivers' logs."""
    bed = sweep.bed
    rows = query(
        bed,
        "SELECT runs.run_uuid, runs.status, tags.key, tags.value FROM runs "
        "JOIN experiments ON experiments.experiment_id = runs.experiment_id "
        "LEFT JOIN tags ON tags.run_uuid = runs.run_uuid WHERE experiments.name = :name",
        name=sweep.name,
    )
    status, tags = {}, {}
    for run_id, run_status, key, value in rows:
        status[run_id] = run_status
        tags.setdefault(run_id, {})[key] = value
    by_key: dict[str, list[str]] = {}
    for run_id, run_tags in tags.items():
        by_key.setdefault(run_key_of(run_tags), []).append(run_id)
    counts = query(
        bed,
        "SELECT metrics.run_uuid, metrics.key, metrics.step, count(*) FROM metrics "
        "JOIN runs ON runs.run_uuid = metrics.run_uuid "
        "JOIN experiments ON experiments.experiment_id = runs.experiment_id "
        "WHERE experiments.name = :name GROUP BY metrics.run_uuid, metrics.key, metrics.step",
        name=sweep.name,
    )
    logged: dict[str, Counter] = {run_id: Counter() for run_id in status}
    for run_id, key, step, count in counts:
        logged[run_id][(key, step)] = count
    metric_keys = {key for per_run in logged.values() for key, _ in per_run}
    steps_lost = steps_twice = 0
    for spec in sweep.runs:
        for run_id in by_key.get(spec.key, []):
            steps_twice += sum(count - 1 for count in logged[run_id].values() if count > 1)
            if status[run_id] != "FINISHED":
                continue
            train_steps, eval_steps = expected_steps(spec.config)
            for key in metric_keys:
                for step in eval_steps if key.startswith("eval/") else train_steps:
                    steps_lost += logged[run_id][(key, step)] == 0
    expected_keys = {spec.key for spec in sweep.runs}
    output = sweep.output()
    failures = sorted({run_tags[FAILURE_TAG] for run_tags in tags.values() if FAILURE_TAG in run_tags})
    return {
        "runs": len(expected_keys),
        "statuses": dict(Counter(status.values())),
        "all_finished": all(status[ids[0]] == "FINISHED" for ids in by_key.values() if ids)
        and expected_keys <= set(by_key),
        "runs_lost": len(expected_keys - set(by_key)),
        "runs_duplicated": sum(len(ids) - 1 for key, ids in by_key.items() if key in expected_keys),
        "metric_keys": len(metric_keys),
        "steps_lost": steps_lost,
        "steps_twice": steps_twice,
        "left_running": sum(value == "RUNNING" for value in status.values()),
        "failed": sum(value == "FAILED" for value in status.values()),
        "reattaches": sum(int(run_tags.get(ATTEMPTS_TAG, "1")) - 1 for run_tags in tags.values()),
        "tune_retries": len(re.findall(r"^\S+ retried ", output, re.MULTILINE)),
        "resumed_from_steps": sorted(map(int, re.findall(r"resuming from its checkpoint at step (\d+)", output))),
        "failures": failures,
        "driver_exit_codes": sweep.exit_codes,
        "hung": sweep.hung,
        "wall_s": wall_s,
        "driver_logs": [str(log) for log in sweep.logs],
    }


def run_one(bed: Bed, number: int | None, steps: int, name: str) -> dict:
    """The sweep `name`: a baseline (number None) or one fault's, measured."""
    # A node that died by itself (its runtime-env agent once exited as it started) would leave a sweep waiting.
    bed.cluster.check_alive()
    if number == FULL_DISK:
        fill_worker_cache(bed)
    sweep = Sweep(bed, name, steps, max_failures=0 if number == FULL_DISK else MAX_FAILURES)
    started = time.monotonic()
    deadline = started + SWEEP_TIMEOUT_S
    sweep.run()
    injected = error = None
    try:
        if number is not None:
            injected = FAULTS[number][1](sweep)
        sweep.wait(deadline)
    except Exception as err:  # reported in the fault's row; the other faults still run
        error = f"{type(err).__name__}: {err}"
    finally:
        if sweep.driver.poll() is None:
            sweep.driver.kill()
            sweep.driver.wait()
        if number == FULL_DISK:
            empty_worker_cache(bed)
    wall_s = time.monotonic() - started
    wait_for_no_trials(bed)
    measured = measure(sweep, wall_s)
    result = {
        "fault": number,
        "name": name if number is None else FAULTS[number][0],
        "injected": injected,
        "struck_at_step": sweep.struck_at,
        "error": error,
        **measured,
    }
    expected = error is None and as_expected(number, measured, trial_runs=len(sweep.runs) // 2)
    return {**result, "as_expected": expected}


def as_expected(number: int | None, measured: dict, trial_runs: int) -> bool:
    """Nothing lost, nothing logged twice, no run left RUNNING; every run FINISHED, except under the full
    disk: there the runs of the one trial on the worker node FAILED, all with one same one-line reason,
    without a retry, and the other trial's runs FINISHED with every step."""
    intact = not (measured["runs_lost"] or measured["runs_duplicated"] or measured["steps_lost"])
    intact = intact and not (measured["steps_twice"] or measured["left_running"] or measured["hung"])
    if number != FULL_DISK:
        return intact and measured["all_finished"]
    failures = measured["failures"]
    return (
        intact
        and measured["statuses"] == {"FAILED": trial_runs, "FINISHED": measured["runs"] - trial_runs}
        and len(failures) == 1
        and "\n" not in failures[0]
        and measured["reattaches"] == 0
    )


def tracking_load_rows(bed: Bed, seconds: float, periods: list[float]) -> list[dict]:
    """`LOAD_WRITERS` aligned trial-like writers for `seconds` against an embedded server and the cluster's
    PostgreSQL server, at each log period."""
    embedded = MlflowServer(bed.root / "embedded-mlflow")
    embedded.start()
    rows = []
    try:
        embedded.wait_until_ready()
        for period in periods:
            for server, url in (("embedded (SQLite)", embedded.url), ("PostgreSQL", bed.tracking.url)):
                rows.append({"server": server, **tracking_load.measure(url, LOAD_WRITERS, period, seconds, "aligned")})
                print(f"tracking load: {json.dumps(rows[-1])}", flush=True)
    finally:
        embedded.stop()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--faults", type=common.csv_list(int), default=list(FAULTS), help="which faults, e.g. 1,5 (default all)"
    )
    parser.add_argument("--steps", type=int, default=5000, help="gradient steps of each run")
    parser.add_argument(
        "--load-seconds", type=float, default=120.0, help="how long the tracking load runs (0: not measured)"
    )
    parser.add_argument(
        "--load-periods", type=common.csv_list(float), default=[0.5, 5.0], help="the writers' log periods, in s"
    )
    parser.add_argument("--out", default=None, help="JSON path (default bench/results/faults.json)")
    args = parser.parse_args()
    unknown = sorted(set(args.faults) - set(FAULTS))
    if unknown:
        parser.error(f"--faults: no fault {unknown[0]}; the faults are {', '.join(map(str, FAULTS))}")
    if postgres_bin() is None or (problem := isolation_problem()) is not None:
        parser.error(problem or "PostgreSQL's binaries are not installed; scripts/setup.sh installs them")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

    # Stopped (SIGTERM), the bench still stops every part it started.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    root = Path(tempfile.mkdtemp(prefix="hiqc-faults-"))
    print(f"cluster and logs in {root}", flush=True)
    bed = Bed(root)
    # A baseline before the faults and one after: the machine's load drifts, and the extra wall time of a
    # fault is against their mean.
    plan = [("baseline", None), *((f"fault{number}", number) for number in args.faults), ("baseline-after", None)]
    results, load = [], []
    try:
        for name, number in plan:
            results.append(run_one(bed, number, args.steps, name))
            print(f"{name}: {json.dumps(results[-1])}", flush=True)
        if args.load_seconds > 0:
            load = tracking_load_rows(bed, args.load_seconds, args.load_periods)
    finally:
        bed.stop()
    baseline_s = statistics.mean(result["wall_s"] for result in results if result["fault"] is None)
    for result in results:
        result["extra_wall_s"] = result["wall_s"] - baseline_s

    counts = ("failed", "runs_lost", "runs_duplicated", "steps_lost", "steps_twice", "left_running")
    counts += ("reattaches", "tune_retries")
    common.print_table(
        results,
        [("fault", "#", ""), ("name", "fault", ""), ("all_finished", "all FINISHED", "")]
        + [(key, COLUMN_HEADERS.get(key, key.replace("_", " ")), "d") for key in counts]
        + [("wall_s", "wall s", ".0f"), ("extra_wall_s", "extra s", "+.0f"), ("as_expected", "as expected", "")],
    )
    for result in results:
        for failure in result["failures"]:
            print(f"{result['name']}: hiqc.failure = {failure}")
    if load:
        common.print_table(load, tracking_load.COLUMNS)
    payload = {
        "faults": {
            "sweep": {
                "runs": "2 trials x 2 seeds (gcbc, tiny networks), one trial per node",
                "steps": args.steps,
                "log_every": LOG_EVERY,
                "eval_every": EVAL_EVERY,
                "checkpoint_every": CHECKPOINT_EVERY,
                "fault_at_step": TRIGGER_STEP,
                "max_failures": MAX_FAILURES,
                "max_failures_full_disk": 0,
                "outages_s": {"tracking": TRACKING_OUTAGE_S, "database": DATABASE_OUTAGE_S, "store": STORE_OUTAGE_S},
                "full_cache_size": FULL_CACHE_SIZE,
            },
            "object_store": "moto, run by bench/s3_server.py: its objects saved to disk at a stop, loaded at a start",
            "commit": git_commit(common.RESULTS.parent.parent),
            "results": [{k: v for k, v in result.items() if k != "driver_logs"} for result in results],
        }
    }
    if load:
        payload["tracking_load"] = {
            "writers": LOAD_WRITERS,
            "phase": "aligned",
            "postgres_server_workers": 1,
            "rows": load,
        }
    path = Path(args.out) if args.out else common.RESULTS / "faults.json"
    # Other sections of the file (other benchmarks of the sweep system) are kept.
    kept = json.loads(path.read_text()) if path.is_file() else {}
    header = {"benchmark", "command", "time", "machine"}
    path = common.write_results("faults", {**{k: v for k, v in kept.items() if k not in header}, **payload}, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
