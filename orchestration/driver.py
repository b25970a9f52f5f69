"""The sweep driver: it prepares the datasets, starts (or reaches) MLflow and Ray, runs the trials with
Ray Tune, and settles their MLflow runs when Tune returns. What it keeps in the sweep directory is
listed in `orchestration.sweep_files`; what it prints of the runs' states, in `orchestration.status`.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import signal
from collections.abc import Iterator
from pathlib import Path

from hiqc.errors import fail
from orchestration import cluster, datasets
from orchestration.embedded_tracking import EmbeddedTracking, MlflowServer
from orchestration.identity import sweep_identities
from orchestration.reuse import check_identities, follow_the_spec, stores_in_reach, take_finished
from orchestration.status import counted, print_states, run_states
from orchestration.sweep import Sweep, Trial
from orchestration.sweep_files import (
    LOCK_FILE,
    RECORD_FILE,
    SPEC_FILE,
    TUNE_DIR,
    answering_tracking_uri_of,
    read_json,
    tracking_uri_of,
    write_json,
)
from orchestration.tracking import (
    client_for,
    experiment_id_for,
    experiment_page,
    git_commit,
    redact_uri,
    settle_runs,
    sweep_runs,
    without_credentials,
)
from orchestration.tracking_writes import RetryingClient
from orchestration.trainable import TRIAL_PARAM, TrialNames, TrialRuntime, preemptible, run_trial
from orchestration.validate import embedded_tracking_warning

# Tune keeps a trial's newest two checkpoints, and saves its experiment state (what a restored sweep
# resumes from) every 10 s or more and whenever a trial has checkpointed this often since the last save:
# a driver killed without warning leaves each trial at most one checkpoint behind the newest it reported
# (a trial reports one once its metrics are stored: orchestration.trainable.CheckpointReports).
CHECKPOINTS_KEPT = 2
GENERATION_WORKERS = max(1, min(os.cpu_count() or 1, 8))


def check_storage(sweep: Sweep, tracking_uri: str | None) -> None:
    """Before anything starts: the sweep's storage takes its writes, and a sweep whose storage allows no
    embedded tracking (an object store) tracks to a server every machine reaches."""
    sweep.storage.check_writable(sweep.directory)
    if not sweep.storage.embedded_tracking_allowed and not tracking_uri_of(sweep, tracking_uri):
        fail(
            f"storage: a sweep in an object store ({sweep.storage}) tracks to an MLflow server that every node "
            f"reaches; start one with `hiqc tracking serve` and set mlflow.tracking_uri (or --tracking-uri)"
        )


@contextlib.contextmanager
def tracking_server(embedded: EmbeddedTracking | None, uri: str | None) -> Iterator[tuple[str, MlflowServer | None]]:
    """The URI the trials log to: `uri`, or the sweep's embedded server, started here and stopped on leaving.
    Started before Ray connects and waited for after, so the two start together."""
    if uri:
        yield uri, None
        return
    server = embedded.start()
    try:
        yield server.url, server
    finally:
        server.stop()


def make_tuner(sweep: Sweep, runtime: TrialRuntime, mode: str, verbose: bool, trials: list[Trial]):
    """A new Tuner of `trials` (mode "run"), or the sweep's restored one, whose run config (the event log or
    Ray's tables) is the one the sweep was first run with; None when there is nothing to run."""
    from ray import tune

    from orchestration.events import RAY_SETTINGS, EventLog, NoRetryAfterRefusal, Preemptions, one_line_ray_logs

    if not verbose:
        os.environ.update(RAY_SETTINGS)
        one_line_ray_logs()

    resources = sweep.spec.resources
    # Resources on the function, so that Tune's class of it (the trials' actors) keeps its name.
    trial_function = tune.with_resources(
        tune.with_parameters(run_trial, runtime=runtime),
        {"cpu": resources.cpu, "gpu": resources.gpu, **resources.custom},
    )
    trainable = preemptible(trial_function, sweep.spec.preemption_grace_s)
    storage_path, filesystem = sweep.storage.tune_storage(sweep.directory)
    experiment = f"{storage_path}/{TUNE_DIR}"
    if mode not in ("run", "extend") and tune.Tuner.can_restore(experiment, storage_filesystem=filesystem):
        # Finished trials are kept, unfinished ones continue from their last checkpoints, and trials that
        # errored for good run again (from their last checkpoints) only when asked to.
        return tune.Tuner.restore(
            experiment,
            trainable,
            resume_unfinished=True,
            resume_errored=mode == "rerun-failed",
            storage_filesystem=filesystem,
        )
    if not trials:
        return None
    # An extension's trials get directories of their own beside those of the Tune experiment it follows.
    names = TrialNames(sweep.trials, extensions_of(sweep))
    return tune.Tuner(
        trainable,
        param_space={TRIAL_PARAM: tune.grid_search([trial.key for trial in trials])},
        tune_config=tune.TuneConfig(
            max_concurrent_trials=sweep.spec.max_concurrent_trials,
            reuse_actors=False,
            trial_name_creator=names.trial_name,
            trial_dirname_creator=names.dirname,
        ),
        run_config=tune.RunConfig(
            name=TUNE_DIR,
            storage_path=storage_path,
            storage_filesystem=filesystem,
            failure_config=tune.FailureConfig(max_failures=sweep.spec.max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=CHECKPOINTS_KEPT),
            # The event log counts preemptions itself; without it they are still not failures.
            callbacks=[NoRetryAfterRefusal(sweep.spec.max_failures)]
            + [Preemptions() if verbose else EventLog(sweep.spec.max_failures)],
            verbose=1 if verbose else 0,
        ),
    )


@contextlib.contextmanager
def deleted_checkpoints_stood_in(experiment: Path | None) -> Iterator[None]:
    """While a restored Tune experiment runs: an empty directory in place of each checkpoint that is gone
    below a trial's newest one, removed again after (if Tune has not removed it itself). `experiment` is
    its directory on this machine; in an object store (None), which has no directories, none stand in.

    Why: Tune saves its experiment state (each trial's list of checkpoints) every few seconds, and deletes
    a trial's oldest checkpoint when a new one comes; a driver killed in between leaves a state that
    still lists a deleted checkpoint. Restored, Tune deletes it again when the next checkpoint comes, and
    `ray.train._internal.storage._delete_fs_path` checks what the path is outside its own try, so the
    missing directory is a FileNotFoundError that Tune logs as "Error handling checkpoint" (the resume
    itself is right). With a stand-in there, that deletion simply succeeds.
    """
    stand_ins = []
    trial_dirs = [path for path in experiment.iterdir() if path.is_dir()] if experiment and experiment.is_dir() else []
    for trial_dir in trial_dirs:
        indices = {int(path.name.rsplit("_", 1)[1]) for path in trial_dir.glob("checkpoint_[0-9]*")}
        for index in sorted(set(range(max(indices, default=0))) - indices):
            stand_in = trial_dir / f"checkpoint_{index:06d}"
            stand_in.mkdir()
            stand_ins.append(stand_in)
    try:
        yield
    finally:
        for stand_in in stand_ins:
            with contextlib.suppress(OSError):
                stand_in.rmdir()


def check_mode(sweep: Sweep, mode: str) -> None:
    from ray import tune

    storage_path, filesystem = sweep.storage.tune_storage(sweep.directory)
    ran = (sweep.directory / RECORD_FILE).is_file() or tune.Tuner.can_restore(
        f"{storage_path}/{TUNE_DIR}", storage_filesystem=filesystem
    )
    if mode == "extend" and not ran:
        fail(f"--extend: sweep {sweep.name!r} never ran in {sweep.directory}; run it without --extend")
    if mode == "run" and ran:
        fail(
            f"sweep {sweep.name!r} already ran in {sweep.directory}; continue it with `hiqc sweep resume {sweep.name} "
            f"--storage {sweep.directory.parent}` (or `rerun-failed`), grow it with `hiqc sweep run SPEC --extend`, "
            f"or give the spec another name"
        )


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """A SIGTERM (`ray job stop`, a scheduler preempting the driver) stops the sweep as Ctrl-C does: Tune
    stops the trials and saves its state, and the stopped trials' runs are marked KILLED. Entered after
    `ray.init`, whose own SIGTERM handler would abort the driver on the spot."""
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: os.kill(os.getpid(), signal.SIGINT))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def driver_lock(sweep: Sweep) -> Iterator[None]:
    """Held by the one driver of a sweep: two drivers would run the same trials at once and log the
    same steps twice. The lock goes with its process, however that ends."""
    path = sweep.storage.driver_lock_path(sweep.directory, LOCK_FILE)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            fail(
                f"sweep {sweep.name!r} is being run by another driver (pid {lock.read().strip() or '?'}) "
                f"in {sweep.directory}"
            )
        lock.seek(0)
        lock.truncate()
        lock.write(str(os.getpid()))
        lock.flush()
        yield


def run_sweep(
    sweep: Sweep,
    mode: str,
    address: str | None,
    tracking_uri: str | None,
    commit: str | None = None,
    verbose: bool = False,
) -> int:
    """Run (mode "run"), grow ("extend": a finished sweep's edited spec, only runs of new identities train),
    continue ("resume") or continue with the errored trials ("rerun-failed") a sweep;
    `verbose` shows Ray's tables instead of the one-line event log. Returns 0 when every run finished,
    1 otherwise."""
    check_storage(sweep, tracking_uri)
    uri = answering_tracking_uri_of(sweep, tracking_uri)
    check_mode(sweep, mode)
    datasets.check_sources(sweep)
    with driver_lock(sweep):
        return drive(sweep, mode, address, uri, commit, verbose)


def drive(sweep: Sweep, mode: str, address: str | None, uri: str | None, commit: str | None, verbose: bool) -> int:
    """Run the sweep's trials, tracked at `uri` (None: an embedded server started here)."""
    print(
        f"sweep {sweep.name}: {counted(len(sweep.trials), 'trial')} ({counted(len(sweep.runs), 'run')}) "
        f"in {sweep.directory}",
        flush=True,
    )
    if (warning := embedded_tracking_warning(sweep, uri)) is not None:
        print(warning, flush=True)
    commit = commit or git_commit(cluster.PROJECT_ROOT)
    embedded = sweep.storage.embedded_tracking(sweep.directory)
    with (
        tracking_server(embedded, uri) as (trial_uri, server),
        cluster.ray_connection(address) as ray_where,
        sigterm_as_interrupt(),
    ):
        print(f"running on {ray_where}", flush=True)
        cluster.check_trial_fits(sweep.spec.resources.cpu, sweep.spec.resources.gpu)
        if sweep.storage.nodes_must_see:
            cluster.check_nodes_see(sweep.directory)
        datasets.prepare(sweep, GENERATION_WORKERS)
        sweep.directory.mkdir(parents=True, exist_ok=True)
        (sweep.directory / SPEC_FILE).write_text(sweep.text)
        if server:
            server.wait_until_ready()
        extensions = extensions_of(sweep) + (mode == "extend")
        write_json(
            sweep,
            RECORD_FILE,
            {
                "extensions": extensions,
                "name": sweep.name,
                "experiment": sweep.experiment,
                "tracking_uri": without_credentials(uri) if uri else None,
                "embedded_server": server.url if server else None,
            },
        )
        print(f"MLflow: {redact_uri(trial_uri)} (experiment {sweep.experiment!r})", flush=True)
        # Its writes ride out an outage of the tracking server, as the trials' do: the runs' end states are
        # recorded once the sweep's trials have returned.
        client = RetryingClient(client_for(trial_uri))
        experiment_id = experiment_id_for(client, sweep.experiment)
        identities = sweep_identities(sweep)
        if mode == "extend":
            follow_the_spec(sweep, client, experiment_id)
        check_identities(sweep, sweep_runs(client, experiment_id, sweep.name), identities)
        take_finished(sweep, client, experiment_id, identities, stores_in_reach(sweep, uri), sweep.text, commit)
        eval_workers, eval_in_background = sweep.spec.resources.evaluation()
        runtime = TrialRuntime(
            trials={trial.key: trial for trial in sweep.trials},
            tracking_uri=trial_uri,
            experiment_id=experiment_id,
            spec_text=sweep.text,
            commit=commit,
            gpu_fraction=sweep.spec.resources.gpu,
            eval_workers=eval_workers,
            eval_in_background=eval_in_background,
            datasets=datasets.records(sweep),
            identities=identities,
            ray_logs=verbose,
        )
        errors: dict[str, str] = {}
        try:
            with deleted_checkpoints_stood_in(sweep.storage.local_directory(sweep.directory / TUNE_DIR)):
                tuner = make_tuner(sweep, runtime, mode, verbose, trials_to_train(sweep, client, experiment_id))
                results = tuner.fit() if tuner else []
            # A trial that errored for good fails all its runs.
            errors = {
                run.key: error_reason(result.error)
                for result in results
                if result.error
                for run in runtime.trials[result.config[TRIAL_PARAM]].runs
            }
        finally:
            settle_runs(client, experiment_id, sweep.name, errors)
        states = run_states(sweep, client, experiment_id)
    print_states(sweep, states)
    if server:
        print(
            f"browse the results: {embedded.browse_command()}  (then open "
            f"{experiment_page(f'http://{cluster.LOOPBACK}:5000', experiment_id)})"
        )
    else:
        print(f"browse the results: {experiment_page(redact_uri(trial_uri), experiment_id)}")
    if any(state != "finished" for state, _ in states.values()):
        print(
            f"not every run finished: `hiqc sweep status {sweep.name} --storage {sweep.directory.parent}`; "
            f"continue with `hiqc sweep resume` or `hiqc sweep rerun-failed`"
        )
        return 1
    return 0


def extensions_of(sweep: Sweep) -> int:
    """How many times the sweep was extended (its record)."""
    return read_json(sweep.directory / RECORD_FILE).get("extensions", 0)


def trials_to_train(sweep: Sweep, client, experiment_id: str) -> list[Trial]:
    """The trials with a run not FINISHED in MLflow (not trained yet, nor copied from another sweep)."""
    recorded = sweep_runs(client, experiment_id, sweep.name)
    finished = {key for key, run in recorded.items() if run.info.status == "FINISHED"}
    return [trial for trial in sweep.trials if any(run.key not in finished for run in trial.runs)]


def error_reason(error: BaseException) -> str:
    """One line for a trial's final Tune error: the exception line of a remote traceback; for a worker
    process that died (killed, out of memory), Ray's first line and the worker's exit type, without
    Ray's paragraph of possible causes; otherwise the last line."""
    text = str(error)
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    exception_lines = [line for line in lines if line.split(":", 1)[0].split(".")[-1].endswith(("Error", "Exception"))]
    if exception_lines:
        return exception_lines[-1]
    if died := re.search(r"Worker exit type: (\w+)", text):
        return f"{lines[0]} (worker exit type {died.group(1)})"
    return (lines or [type(error).__name__])[-1]
