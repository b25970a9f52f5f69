"""What a sweep's runs are at: `hiqc sweep status` (every run's state, with a running sweep's progress),
and the summary the driver prints when Tune returns."""

from __future__ import annotations

import json
import time

from hiqc.errors import HiqcError
from hiqc.schema import DIVERGED_PREFIX, EVAL_OVERALL_METRIC, FAILURE_TAG, PREEMPTIONS_TAG, REUSED_FROM_TAG
from orchestration import cluster
from orchestration.progress import (
    Progress,
    clock_text,
    driver_is_running,
    duration_text,
    projected_finish,
    retries,
    run_progress,
)
from orchestration.sweep import Sweep
from orchestration.sweep_files import JOB_FILE, LOCK_FILE, read_json, read_runs
from orchestration.tracking import client_for, redact_uri, sweep_runs

# How a run's MLflow status and failure tag read as its state, in the order states are listed.
STATES = ("finished", "running", "pending", "failed", "diverged", "killed", "interrupted")
# Shown in the summary even at zero.
ALWAYS_COUNTED = ("finished", "running", "pending", "failed")
# A run still RUNNING in MLflow whose sweep no driver runs (it was killed, or its machine went down).
INTERRUPTED = "interrupted"


def run_states(sweep: Sweep, client, experiment_id: str | None) -> dict[str, tuple[str, object]]:
    """Each run's state and MLflow run (None before it started), by run key."""
    found = sweep_runs(client, experiment_id, sweep.name) if experiment_id else {}
    return {run.key: (run_state(found.get(run.key)), found.get(run.key)) for run in sweep.runs}


def run_state(run) -> str:
    if run is None or run.info.status == "SCHEDULED":
        return "pending"
    if run.info.status == "FAILED":
        return "diverged" if run.data.tags.get(FAILURE_TAG, "").startswith(DIVERGED_PREFIX) else "failed"
    return run.info.status.lower()


def running_progress(sweep: Sweep, states: dict[str, tuple[str, object]], client) -> dict[str, Progress | None]:
    """The progress of each running run, by run key."""
    return {
        run.key: run_progress(client, states[run.key][1], run.config["steps"])
        for run in sweep.runs
        if states[run.key][0] == "running"
    }


def print_states(
    sweep: Sweep, states: dict[str, tuple[str, object]], progress: dict[str, Progress | None] | None = None
) -> None:
    """The sweep's one-line summary, then a line per run; with `progress` (a driver runs the sweep), the
    running runs' progress and the sweep's projected finish."""
    now = time.time()
    progress = progress or {}
    counts = {state: sum(1 for s, _ in states.values() if s == state) for state in STATES}
    reused = sum(1 for s, run in states.values() if s == "finished" and REUSED_FROM_TAG in run.data.tags)
    summary = ", ".join(
        f"{count} {state}" + (f" ({reused} reused)" if state == "finished" and reused else "")
        for state, count in counts.items()
        if count or state in ALWAYS_COUNTED
    )
    if progress:
        finish = projected_finish(
            [
                max(
                    (eta for run in trial.runs if (eta := eta_of(progress.get(run.key), now)) is not None),
                    default=None,
                )
                for trial in sweep.trials
                if any(run.key in progress for run in trial.runs)
            ],
            [
                trial.runs[0].config["steps"]
                for trial in sweep.trials
                if all(states[run.key][0] == "pending" for run in trial.runs)
            ],
            sweep.spec.max_concurrent_trials,
            [p.wall_rate for p in progress.values() if p and p.wall_rate],
        )
        summary += (
            "; projected finish: unknown until a running trial logs twice"
            if finish is None
            else f"; projected finish {clock_text(finish)} (in {duration_text(finish)})"
        )
    print(f"sweep {sweep.name}: {summary}")
    width = max(len(run.name) for run in sweep.runs)
    state_width = max(len("state"), *(len(state_label(state)) for state, _ in states.values()))
    print(
        f"  {'state':<{state_width}} {'run':<{width}} {'key':<16} {'step':>15} {'steps/s':>7} {'ETA':>6} "
        f"{'success':>7} {'retries':>7}  failure or source"
    )
    for spec in sweep.runs:
        state, run = states[spec.key]
        success = run.data.metrics.get(EVAL_OVERALL_METRIC) if run else None
        failure = run.data.tags.get(FAILURE_TAG, "") if run else ""
        if run and state == "finished" and REUSED_FROM_TAG in run.data.tags:
            failure = f"reused from {reused_from_text(run.data.tags[REUSED_FROM_TAG])}"
        if run and PREEMPTIONS_TAG in run.data.tags:
            failure = "; ".join(filter(None, [f"preempted {run.data.tags[PREEMPTIONS_TAG]}x", failure]))
        now_at = progress.get(spec.key)
        step = f"{now_at.step}/{now_at.total}" if now_at else ""
        speed = f"{now_at.steps_per_second:.0f}" if now_at and now_at.steps_per_second else ""
        print(
            f"  {state_label(state):<{state_width}} {spec.name:<{width}} {spec.key:<16} {step:>15} {speed:>7} "
            f"{duration_text(eta_of(now_at, now)):>6} {'' if success is None else f'{success:.3f}':>7} "
            f"{retries(run):>7}  {failure}"
        )


def reused_from_text(tag: str) -> str:
    source = json.loads(tag)
    return f"experiment {source['experiment_id']}, run {source['run_id']} ({source['store']})"


def eta_of(progress: Progress | None, now: float) -> float | None:
    return progress.eta_seconds(now) if progress else None


def state_label(state: str) -> str:
    return "interrupted (no driver)" if state == INTERRUPTED else state


def counted(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def describe_job(job: dict) -> tuple[str, bool]:
    """One line on a submitted sweep's job and its state on the cluster (or why that cannot be read), and
    whether the job (the sweep's driver) may still be running."""
    from ray.job_submission import JobStatus

    try:
        state = cluster.job_client(job["address"]).get_job_status(job["job_id"])
    except HiqcError as err:
        return f"job {job['job_id']} at {job['address']}: unknown ({err})", True
    return f"job {job['job_id']} at {job['address']}: {state.value}", state in (JobStatus.PENDING, JobStatus.RUNNING)


def show_status(sweep: Sweep, tracking_uri: str | None) -> int:
    """What `hiqc sweep status` shows: a submitted sweep's job, then every run's state."""
    job = read_json(sweep.directory / JOB_FILE)
    job_running = None
    if job:
        line, job_running = describe_job(job)
        print(line)
    lock = sweep.storage.driver_lock_path(sweep.directory, LOCK_FILE)

    def driver() -> bool | None:
        """Whether a driver runs the sweep, asked at each read. An object-store sweep's lock is on its
        driver's machine: seen from another one, whether a driver runs is unknown (None), and running
        runs keep their state."""
        running = driver_is_running(lock) if lock.exists() or sweep.storage.lock_with_sweep else None
        return running if job_running is None else running or job_running

    uri, (states, progress) = read_runs(sweep, tracking_uri, lambda uri: read_status(sweep, uri, driver()))
    print(f"MLflow: {redact_uri(uri)} (experiment {sweep.experiment!r})" if uri else "MLflow: nothing recorded yet")
    print_states(sweep, states, progress)
    return 0


def read_status(sweep: Sweep, uri: str | None, driver: bool | None):
    """Each run's state and, while a driver may run the sweep, the running runs' progress."""
    if uri is None:
        return run_states(sweep, None, None), {}
    client = client_for(uri)
    experiment = client.get_experiment_by_name(sweep.experiment)
    states = run_states(sweep, client, experiment.experiment_id if experiment else None)
    if driver is False:
        return {key: (INTERRUPTED if s == "running" else s, run) for key, (s, run) in states.items()}, {}
    return states, running_progress(sweep, states, client)
