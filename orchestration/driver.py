"""The sweep driver: it prepares the datasets, starts (or reaches) MLflow and Ray, runs the trials with
Ray Tune, and settles their MLflow runs when Tune returns.

The sweep directory (`<storage>/<name>/`, a directory or an object-store prefix) holds:

- `spec.yaml`: the spec as written; `resume` and `rerun-failed` read it back;
- `sweep.json`: the experiment and where it is tracked (a tracking URI without its credentials, or
  null for the embedded server, with the address of the embedded server last started);
- `job.json`: a submitted sweep's Ray Job id and dashboard address;
- `driver.lock`: locked by the driver running the sweep (its pid inside); for an object store, on the
  driver's machine (`~/.cache/hiqc/driver-locks/`);
- `mlflow/`: the embedded tracking server's SQLite file and artifacts (directory storage only);
- `data/`: datasets generated offline for the sweep, and staged ones, with their checksums;
- `tune/`: the Ray Tune experiment (its state and the trials' checkpoints).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from hiqc.errors import fail
from hiqc.schema import DIVERGED_PREFIX, EVAL_OVERALL_METRIC, FAILURE_TAG
from orchestration import cluster, datasets
from orchestration.progress import (
    Progress,
    clock_text,
    driver_is_running,
    duration_text,
    projected_finish,
    retries,
    run_progress,
)
from orchestration.storage import StoreLocation, check_reachable, driver_lock_path, storage_root, write_text_atomically
from orchestration.sweep import Sweep, generation_size, parse_spec
from orchestration.tracking import (
    DatasetRecord,
    client_for,
    dataset_record,
    experiment_id_for,
    git_commit,
    redact_uri,
    settle_runs,
    sweep_runs,
    without_credentials,
)
from orchestration.trainable import TRIAL_KEY, TrialNames, TrialRuntime, run_trial

TUNE_DIR = "tune"
MLFLOW_DIR = "mlflow"
SPEC_FILE = "spec.yaml"
RECORD_FILE = "sweep.json"
JOB_FILE = "job.json"
LOCK_FILE = "driver.lock"
CHECKPOINTS_KEPT = 2
GENERATION_WORKERS = max(1, min(os.cpu_count() or 1, 8))

# How a run's MLflow status and failure tag read as its state, in the order states are listed.
STATES = ("finished", "running", "pending", "failed", "diverged", "killed", "interrupted")
# Shown in the summary even at zero.
ALWAYS_COUNTED = ("finished", "running", "pending", "failed")
# A run still RUNNING in MLflow whose sweep no driver runs (it was killed, or its machine went down).
INTERRUPTED = "interrupted"


def find_sweep(name: str, storage: str) -> Sweep:
    """The sweep `name` found again under `storage` (a directory or an object-store URI), from the spec
    saved when it first ran."""
    root = storage_root(storage)
    if isinstance(root, StoreLocation):
        check_reachable(root, write=False)
    spec_file = root / name / SPEC_FILE
    if not spec_file.is_file():
        fail(
            f"no sweep named {name!r} in {root} (no {SPEC_FILE} in {root / name}); "
            f"pass --storage if the spec set another storage"
        )
    return parse_spec(spec_file.read_text(encoding="utf-8"), str(spec_file), storage=root)


def read_json(path: Path | StoreLocation) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def write_json(path: Path | StoreLocation, data: dict) -> None:
    write_text_atomically(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def tracking_uri_of(sweep: Sweep, given: str | None) -> str | None:
    """The tracking server the sweep reports to: --tracking-uri, else the one it used before, else the
    spec's; None for the embedded server."""
    recorded = read_json(sweep.directory / RECORD_FILE)
    return given or recorded.get("tracking_uri") or sweep.spec.mlflow.tracking_uri


def status_store_uri(sweep: Sweep, given: str | None) -> str | None:
    """Where to read the sweep's runs from: its tracking server; for the embedded store, its server
    while one runs (the SQLite file has one writer, which may be creating its tables), else the SQLite
    file itself. None when no run can have been recorded yet."""
    uri = tracking_uri_of(sweep, given)
    if uri:
        return uri
    embedded = read_json(sweep.directory / RECORD_FILE).get("embedded_server")
    if embedded and cluster.server_answers(embedded):
        return embedded
    database = sweep.directory / MLFLOW_DIR / cluster.EMBEDDED_DATABASE
    return f"sqlite:///{database}" if database.is_file() else None


def check_storage(sweep: Sweep, tracking_uri: str | None) -> None:
    """Before anything starts: a directory storage's sweep directory can be created and written; an
    object store answers and takes writes, and its sweep tracks to a server every machine reaches (an
    SQLite file on the driver would not be, and could not be read by `hiqc sweep status` from another
    machine)."""
    if isinstance(sweep.directory, StoreLocation):
        check_reachable(sweep.directory.parent, write=True)
        if not tracking_uri_of(sweep, tracking_uri):
            fail(
                f"storage: a sweep in an object store ({sweep.directory.parent}) tracks to an MLflow server that "
                f"every node reaches; start one with `hiqc tracking serve` and set mlflow.tracking_uri (or "
                f"--tracking-uri)"
            )
        return
    try:
        sweep.directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=sweep.directory):
            pass
    except OSError as err:
        fail(
            f"storage: cannot create or write the sweep directory {sweep.directory} ({err.strerror or err}); "
            f"set storage (or --storage) to a writable directory"
        )


@contextlib.contextmanager
def tracking_server(sweep: Sweep, uri: str | None) -> Iterator[tuple[str, cluster.MlflowServer | None]]:
    """The URI the trials log to: `uri`, or an embedded server over the sweep's SQLite file, started here and
    stopped on leaving. Started before Ray connects and waited for after, so the two start together."""
    if uri:
        yield uri, None
        return
    server = cluster.MlflowServer(sweep.directory / MLFLOW_DIR)
    server.start()
    try:
        yield server.url, server
    finally:
        server.stop()


def make_tuner(sweep: Sweep, runtime: TrialRuntime, mode: str, verbose: bool):
    """A new Tuner (mode "run"), or the sweep's restored one, whose run config (the event log or Ray's
    tables) is the one the sweep was first run with."""
    from ray import tune

    from orchestration.events import EventLog

    resources = sweep.spec.resources
    trainable = tune.with_resources(
        tune.with_parameters(run_trial, runtime=runtime),
        {"cpu": resources.cpu, "gpu": resources.gpu, **resources.custom},
    )
    storage_path, filesystem = tune_storage(sweep)
    experiment = f"{storage_path}/{TUNE_DIR}"
    if mode != "run" and tune.Tuner.can_restore(experiment, storage_filesystem=filesystem):
        # Finished trials are kept, unfinished ones continue from their last checkpoints, and trials that
        # errored for good run again (from their last checkpoints) only when asked to.
        return tune.Tuner.restore(
            experiment,
            trainable,
            resume_unfinished=True,
            resume_errored=mode == "rerun-failed",
            storage_filesystem=filesystem,
        )
    names = TrialNames(sweep.trials)
    return tune.Tuner(
        trainable,
        param_space={TRIAL_KEY: tune.grid_search([trial.key for trial in sweep.trials])},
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
            callbacks=[] if verbose else [EventLog(sweep.spec.max_failures)],
            verbose=1 if verbose else 0,
        ),
    )


@contextlib.contextmanager
def deleted_checkpoints_stood_in(experiment: Path) -> Iterator[None]:
    """While a restored Tune experiment runs: an empty directory in place of each checkpoint that is gone
    below a trial's newest one, removed again after (if Tune has not removed it itself).

    Why: Tune saves its experiment state (each trial's list of checkpoints) every few seconds, and deletes
    a trial's oldest checkpoint when a new one comes; a driver killed in between leaves a state that
    still lists a deleted checkpoint. Restored, Tune deletes it again when the next checkpoint comes, and
    `ray.train._internal.storage._delete_fs_path` checks what the path is outside its own try, so the
    missing directory is a FileNotFoundError that Tune logs as "Error handling checkpoint" (the resume
    itself is right). With a stand-in there, that deletion simply succeeds.
    """
    stand_ins = []
    for trial_dir in (path for path in experiment.iterdir() if path.is_dir()) if experiment.is_dir() else ():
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


def tune_storage(sweep: Sweep):
    """Tune's (storage_path, storage_filesystem) for the sweep: its directory, or its object-store path
    with the store's filesystem (whose endpoint every trial then uses)."""
    from orchestration.storage import object_store

    if isinstance(sweep.directory, StoreLocation):
        return sweep.directory.path, object_store()
    return str(sweep.directory), None


def check_mode(sweep: Sweep, mode: str) -> None:
    from ray import tune

    storage_path, filesystem = tune_storage(sweep)
    if mode == "run" and tune.Tuner.can_restore(f"{storage_path}/{TUNE_DIR}", storage_filesystem=filesystem):
        fail(
            f"sweep {sweep.name!r} already ran in {sweep.directory}; continue it with `hiqc sweep resume {sweep.name} "
            f"--storage {sweep.directory.parent}` (or `rerun-failed`), or give the spec another name"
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
    path = driver_lock_path(sweep.directory, LOCK_FILE)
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
    """Run (mode "run"), continue ("resume") or continue with the errored trials ("rerun-failed") a sweep;
    `verbose` shows Ray's tables instead of the one-line event log. Returns 0 when every run finished,
    1 otherwise."""
    check_storage(sweep, tracking_uri)
    check_mode(sweep, mode)
    datasets.check_sources(sweep)
    with driver_lock(sweep):
        return drive(sweep, mode, address, tracking_uri, commit, verbose)


def dataset_records(sweep: Sweep) -> dict[str, DatasetRecord]:
    """What each environment's runs train on (after the datasets are prepared), by dataset id."""
    records = {}
    for env in sweep.spec.environments:
        location, checksums = datasets.checksums(sweep, env)
        if env.source == "generate":
            episodes, episode_steps = generation_size(env)
            records[env.id] = dataset_record(
                env.id,
                "generated",
                location,
                checksums,
                episodes=episodes,
                episode_steps=episode_steps,
                seed=env.data_seed,
            )
        else:
            records[env.id] = dataset_record(env.id, env.source, location, checksums)
    return records


def drive(
    sweep: Sweep, mode: str, address: str | None, tracking_uri: str | None, commit: str | None, verbose: bool
) -> int:
    print(
        f"sweep {sweep.name}: {counted(len(sweep.trials), 'trial')} ({counted(len(sweep.runs), 'run')}) "
        f"in {sweep.directory}",
        flush=True,
    )
    uri = tracking_uri_of(sweep, tracking_uri)
    commit = commit or git_commit(cluster.PROJECT_ROOT)
    with (
        tracking_server(sweep, uri) as (trial_uri, server),
        cluster.ray_connection(address) as ray_where,
        sigterm_as_interrupt(),
    ):
        print(f"running on {ray_where}", flush=True)
        cluster.check_trial_fits(sweep.spec.resources.cpu, sweep.spec.resources.gpu)
        if isinstance(sweep.directory, Path):
            cluster.check_nodes_see(sweep.directory)
        datasets.prepare(sweep, GENERATION_WORKERS)
        sweep.directory.mkdir(parents=True, exist_ok=True)
        (sweep.directory / SPEC_FILE).write_text(sweep.text)
        if server:
            server.wait_until_ready()
        write_json(
            sweep.directory / RECORD_FILE,
            {
                "name": sweep.name,
                "experiment": sweep.experiment,
                "tracking_uri": without_credentials(uri) if uri else None,
                "embedded_server": server.url if server else None,
            },
        )
        print(f"MLflow: {redact_uri(trial_uri)} (experiment {sweep.experiment!r})", flush=True)
        client = client_for(trial_uri)
        experiment_id = experiment_id_for(client, sweep.experiment)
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
            datasets=dataset_records(sweep),
        )
        errors: dict[str, str] = {}
        try:
            stand_ins = (
                deleted_checkpoints_stood_in(sweep.directory / TUNE_DIR)
                if isinstance(sweep.directory, Path)
                else contextlib.nullcontext()
            )
            with stand_ins:
                results = make_tuner(sweep, runtime, mode, verbose).fit()
            # A trial that errored for good fails all its runs.
            errors = {
                run.key: error_reason(result.error)
                for result in results
                if result.error
                for run in runtime.trials[result.config[TRIAL_KEY]].runs
            }
        finally:
            settle_runs(client, experiment_id, sweep.name, errors)
        states = run_states(sweep, client, experiment_id)
    print_states(sweep, states)
    if server:
        print(
            f"browse the results: {cluster.browse_command(server.directory)}  (then open "
            f"{cluster.experiment_page(f'http://{cluster.LOOPBACK}:5000', experiment_id)})"
        )
    else:
        print(f"browse the results: {cluster.experiment_page(redact_uri(trial_uri), experiment_id)}")
    if any(state != "finished" for state, _ in states.values()):
        print(
            f"not every run finished: `hiqc sweep status {sweep.name} --storage {sweep.directory.parent}`; "
            f"continue with `hiqc sweep resume` or `hiqc sweep rerun-failed`"
        )
        return 1
    return 0


def error_reason(error: BaseException) -> str:
    """One line for a trial's final Tune error: the exception line of a remote traceback, or the first."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    exception_lines = [line for line in lines if line.split(":", 1)[0].split(".")[-1].endswith(("Error", "Exception"))]
    return (exception_lines or lines or [type(error).__name__])[-1]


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


def print_states(sweep: Sweep, states: dict[str, tuple[str, object]], client=None) -> None:
    """The sweep's one-line summary, then a line per run; with `client` (a driver runs the sweep), the
    running runs' progress and the sweep's projected finish."""
    now = time.time()
    progress = {
        run.key: run_progress(client, states[run.key][1], run.config["steps"])
        for run in sweep.runs
        if client and states[run.key][0] == "running"
    }
    counts = {state: sum(1 for s, _ in states.values() if s == state) for state in STATES}
    summary = ", ".join(f"{count} {state}" for state, count in counts.items() if count or state in ALWAYS_COUNTED)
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
        f"{'success':>7} {'retries':>7}  failure"
    )
    for spec in sweep.runs:
        state, run = states[spec.key]
        success = run.data.metrics.get(EVAL_OVERALL_METRIC) if run else None
        failure = run.data.tags.get(FAILURE_TAG, "") if run else ""
        now_at = progress.get(spec.key)
        step = f"{now_at.step}/{now_at.total}" if now_at else ""
        speed = f"{now_at.steps_per_second:.0f}" if now_at and now_at.steps_per_second else ""
        print(
            f"  {state_label(state):<{state_width}} {spec.name:<{width}} {spec.key:<16} {step:>15} {speed:>7} "
            f"{duration_text(eta_of(now_at, now)):>6} {'' if success is None else f'{success:.3f}':>7} "
            f"{retries(run):>7}  {failure}"
        )


def eta_of(progress: Progress | None, now: float) -> float | None:
    return progress.eta_seconds(now) if progress else None


def state_label(state: str) -> str:
    return "interrupted (no driver)" if state == INTERRUPTED else state


def counted(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def print_trial_table(sweep: Sweep) -> None:
    """What `hiqc sweep validate` shows: the sweep's shape, where it would run and track, its trials and
    the runs (seeds) each trains."""
    spec = sweep.spec
    points = len(sweep.runs) // (len(spec.methods) * len(spec.environments) * len(spec.seeds))
    sizes = {len(trial.runs) for trial in sweep.trials}
    per_trial = counted(max(sizes), "seed") if len(sizes) == 1 else f"up to {counted(max(sizes), 'seed')}"
    print(
        f"sweep {sweep.name}: {counted(len(sweep.runs), 'run')} = {counted(len(spec.methods), 'method')} x "
        f"{counted(len(spec.environments), 'environment')} x {counted(points, 'grid point')} x "
        f"{counted(len(spec.seeds), 'seed')}, in {counted(len(sweep.trials), 'trial')} of {per_trial}"
    )
    print(f"directory: {sweep.directory}")
    if spec.mlflow.tracking_uri:
        tracking = redact_uri(spec.mlflow.tracking_uri)
    elif isinstance(sweep.directory, StoreLocation):
        tracking = "none set (an object-store sweep needs mlflow.tracking_uri or --tracking-uri)"
    else:
        tracking = (
            f"an MLflow server started for the sweep over {sweep.directory / MLFLOW_DIR / cluster.EMBEDDED_DATABASE}"
        )
    print(f"tracking: {tracking}, experiment {sweep.experiment!r}")
    eval_workers, eval_in_background = spec.resources.evaluation()
    evaluation = (
        f"{'in the background' if eval_in_background else 'between updates'} with "
        f"{counted(eval_workers, 'env worker') if eval_workers else 'its envs in-process'}"
    )
    print(
        f"each trial (its seeds in one process): {spec.resources.cpu:g} CPU, {spec.resources.gpu:g} GPU, evaluated "
        f"{evaluation}; at most {spec.max_concurrent_trials or 'as many as fit'} at once; "
        f"retried up to {spec.max_failures} times"
    )
    width = max(len(run.name) for run in sweep.runs)
    print(f"  {'trial':>5}  {'key':<16}  {'run':<{width}}  overrides")
    for index, trial in enumerate(sweep.trials):
        for run in trial.runs:
            overrides = json.dumps(run.overrides, sort_keys=True)
            print(f"  {index:>5}  {run.key:<16}  {run.name:<{width}}  {overrides}")


def show_status(sweep: Sweep, tracking_uri: str | None) -> int:
    """What `hiqc sweep status` shows: a submitted sweep's job, then every run's state."""
    from orchestration.job import describe_job

    job = read_json(sweep.directory / JOB_FILE)
    lock = driver_lock_path(sweep.directory, LOCK_FILE)
    # An object-store sweep's lock is on its driver's machine: seen from another one, whether a driver
    # runs is unknown (None), and running runs keep their state.
    driver = driver_is_running(lock) if lock.exists() or isinstance(sweep.directory, Path) else None
    if job:
        line, job_running = describe_job(job)
        print(line)
        driver = driver or job_running
    uri = status_store_uri(sweep, tracking_uri)
    experiment_id = None
    if uri:
        client = client_for(uri)
        experiment = client.get_experiment_by_name(sweep.experiment)
        experiment_id = experiment.experiment_id if experiment else None
        print(f"MLflow: {redact_uri(uri)} (experiment {sweep.experiment!r})")
    else:
        client = None
        print("MLflow: nothing recorded yet")
    states = run_states(sweep, client, experiment_id)
    if driver is False:
        states = {key: (INTERRUPTED if state == "running" else state, run) for key, (state, run) in states.items()}
    print_states(sweep, states, client if driver is not False else None)
    return 0
