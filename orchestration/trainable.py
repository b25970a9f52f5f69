"""The Ray Tune function trainable: one trial trains its runs (seeds, the spec's `seeds_per_trial`) with
one `hiqc.train.train_seeds` call, each run tracked in its own MLflow run.

Each trial runs in a fresh worker process (the Tuner does not reuse actors), so the JAX memory fraction
set here applies before JAX initializes its backend. Every run trains in its own run directory,
`<run key>/` in the trial's scratch directory, beside the trial's one checkpoint of all its runs
(`checkpoint/`), and a Tune checkpoint is that whole scratch directory: a retried or resumed trial gets
its last one copied back, and its runs resume from that checkpoint, all at one step. A run whose loss
goes NaN ends as FAILED (diverged) while the others train on, and the trial returns normally: retrying
it would diverge again. A trial that asks for a GPU
(`resources.gpu > 0`) where JAX sees none fails its runs at once with the reason and errors without a
retry (on its node a retry would fail the same way). Any other error ends all its runs as FAILED and is
re-raised, and Tune retries the trial up to the spec's `max_failures`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

from hiqc.environ import environment
from hiqc.schema import DIVERGED_PREFIX, ERRORED_PREFIX, OVERALL_RESULT, PREEMPTIONS_TAG, train_metric
from orchestration import datasets
from orchestration.datasets import DatasetRecord
from orchestration.identity import Identity
from orchestration.run_logger import RunLogger
from orchestration.sweep import RunSpec, Trial
from orchestration.tracking import client_for
from orchestration.tracking_writes import CLIENT_REQUESTS, MetricWriter, RetryingClient

# Each process's CUDA context lives outside XLA's memory pool, so trials sharing a GPU leave room for it.
GPU_MEMORY_HEADROOM = 0.9
# In the result a trial reports to Tune once its runs are evaluated at a step (the sweep's event log).
EVALUATED_METRIC = "evaluated_step"
# In the result a trial reports just before it raises an error that a retry cannot change
# (orchestration.events.NoRetryAfterRefusal).
NOT_RETRIED_METRIC = "not_retried"
GPU_MEMORY_VARIABLE = "XLA_PYTHON_CLIENT_MEM_FRACTION"
# The one entry of a Tune trial's config (its search space): the key of the trial it trains. (Not
# "trial_key": a run's MLflow tag was once called that.)
TRIAL_PARAM = "trial"
# The trial's checkpoint of all its runs, in its scratch directory beside the runs' directories.
TRIAL_CHECKPOINT = "checkpoint"
# In the result a preempted trial reports once its checkpoint is, before it exits (orchestration.events).
PREEMPTED_METRIC = "preempted"
# The exit status of a trial process still training `preemption_grace_s` after its preemption notice.
PREEMPTED_EXIT_STATUS = 143
# Set in a trial's process by SIGTERM: its training stops after the gradient interval it is in.
PREEMPTION = threading.Event()


class TrialPreempted(RuntimeError):
    """The trial stopped on a preemption notice, checkpointed where it stopped: Tune retries it from there."""


def on_preemption_notice(grace_s: float):
    """The trial process's SIGTERM handler: training stops after its current gradient interval (the
    training loop asks `PREEMPTION` after each); a process still there `grace_s` later exits at once."""

    def handler(signum, frame) -> None:
        if not PREEMPTION.is_set():
            PREEMPTION.set()
            deadline = threading.Timer(grace_s, os._exit, (PREEMPTED_EXIT_STATUS,))
            deadline.daemon = True
            deadline.start()

    return handler


def preemptible(trial_function: Callable, grace_s: float) -> type:
    """Tune's class of the function trainable `trial_function`, with the preemption handler installed by
    its `setup`, which runs in the actor's main thread: Python runs signal handlers there only, and Tune
    runs the trial function in a thread of its own. (Ray's own handler, replaced here, exits at once.)"""
    from ray.tune.trainable import wrap_function

    trainable = wrap_function(trial_function)

    class Preemptible(trainable):
        def setup(self, config):
            signal.signal(signal.SIGTERM, on_preemption_notice(grace_s))
            super().setup(config)

    Preemptible.__name__ = Preemptible.__qualname__ = trainable.__name__
    return Preemptible


@dataclasses.dataclass(frozen=True)
class TrialRuntime:
    """What every trial of one sweep invocation needs besides its trial key. It reaches the trials through
    `tune.with_parameters` (Ray's object store), not the Tune state on disk: the tracking URI may hold
    credentials, and a resumed sweep may track to a new server address."""

    trials: dict[str, Trial]  # by trial key
    tracking_uri: str
    experiment_id: str
    spec_text: str
    commit: str
    gpu_fraction: float
    eval_workers: int
    eval_in_background: bool
    datasets: dict[str, DatasetRecord] = dataclasses.field(default_factory=dict)  # by dataset id
    identities: dict[str, Identity] = dataclasses.field(default_factory=dict)  # by run key
    # With `hiqc sweep run --verbose`: Ray's own log lines from the trial (each checkpoint it persists)
    # reach the driver; by default the driver's event log says the same in one line.
    ray_logs: bool = False


class TrialNames:
    """Tune's names for the trials (its tables, its directories), from their trial keys: the search space
    holds only the keys. Pickled into the Tune state, so it holds nothing secret."""

    def __init__(self, trials: tuple[Trial, ...], extension: int = 0):
        self.names = {trial.key: trial.name for trial in trials}
        self.extension = extension  # which extension of the sweep this Tune experiment runs (0: its first run)

    def trial_name(self, tune_trial) -> str:
        return self.names[tune_trial.config[TRIAL_PARAM]]

    def dirname(self, tune_trial) -> str:
        key = tune_trial.config[TRIAL_PARAM]
        return f"{self.names[key].replace('/', '_')}_{key[:8]}" + (f"_e{self.extension}" if self.extension else "")


@dataclasses.dataclass
class TrackedRun:
    """One run of a trial while it trains (hiqc.runs.SeedRun is its training side): its spec, the writer
    of its MLflow run and how far it got in this attempt, for the trial's reports to Tune."""

    spec: RunSpec
    logger: RunLogger
    trained_to: int = -1  # the step of its last metrics
    saved_at: int = -1  # the step of its last checkpoint
    evaluated_at: int = -1  # the step of its last evaluation
    latest: dict[str, float] = dataclasses.field(default_factory=dict)  # for Tune's tables


def limit_gpu_memory(gpu_fraction: float) -> None:
    if gpu_fraction > 0:
        os.environ[GPU_MEMORY_VARIABLE] = f"{GPU_MEMORY_HEADROOM * gpu_fraction:.3f}"


def restore_tune_checkpoint(directory: Path, runs: list[RunSpec]) -> None:
    """Copy the trial's last Tune checkpoint (if any) to its scratch `directory`, which holds the trial
    checkpoint (`TRIAL_CHECKPOINT`) that `hiqc.train.train_seeds` resumes every run from."""
    from ray import tune

    from hiqc.runs import saved_step

    checkpoint = tune.get_checkpoint()
    if checkpoint is None:
        return
    with checkpoint.as_directory() as saved:
        shutil.copytree(saved, directory)
    step = saved_step(directory / TRIAL_CHECKPOINT)
    if step is not None:
        for run in runs:
            print(f"run {run.name} ({run.key}): resuming from its checkpoint at step {step}", flush=True)


class CheckpointReports:
    """The trial's checkpoint reports to Tune. A restored checkpoint resumes logging past the steps MLflow
    holds, so a checkpoint is reported only once every metric logged before it is stored. Training does
    not wait for that: the report is made at the first callback that finds them stored. When a run saves
    its next checkpoint while a report still waits, the files of the waiting one change: it is dropped
    for the newer one. Only when `DROPPED_AT_MOST` reports in a row were dropped (the server is that many
    checkpoint intervals behind) does the trial wait for the metrics, and it reports the directory as it
    is (each run's newest checkpoint, all their metrics stored). So a trial waits on tracking only
    through an outage or a server that cannot keep up, and a trial killed meanwhile resumes from a
    checkpoint at most that many intervals old."""

    DROPPED_AT_MOST = 2

    def __init__(self, writer: MetricWriter, report: Callable[[dict], None]):
        self.writer = writer
        self.report = report  # reports the trial's directory as a checkpoint, with these metrics
        self.waiting: tuple[dict, int] | None = None  # (the report's metrics, the writer's mark at saving)
        self.dropped = 0  # reports dropped since the last one made

    def saved(self, metrics: dict) -> None:
        """The trial checkpoint of a step is saved, and every run that trained to that step told of it."""
        self.waiting = (metrics, self.writer.mark())
        self.poll()

    def files_changing(self) -> None:
        """A run saved a checkpoint: the files of a waiting report are no longer those it was saved with,
        and the new files' metrics may not be stored yet (so a waiting report is made only after a flush)."""
        if self.waiting is None:
            return
        if self.dropped < self.DROPPED_AT_MOST:
            self.waiting = None
            self.dropped += 1
            return
        self.writer.flush()
        self.poll()

    def poll(self) -> None:
        if self.waiting is not None and self.writer.stored_through(self.waiting[1]):
            metrics, _ = self.waiting
            self.waiting, self.dropped = None, 0
            self.report(metrics)

    def close(self) -> None:
        """Training ended: report the checkpoint still waiting, once its metrics are stored."""
        if self.waiting is not None:
            self.writer.flush()
            self.poll()


def report_checkpoint(directory: Path, metrics: dict) -> None:
    from ray import tune

    tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(str(directory)))


def run_callbacks(run: TrackedRun, runs: list[TrackedRun], reports: CheckpointReports):
    """The callbacks of one run: its metrics to its own MLflow run; the trial's Tune checkpoint once per
    checkpoint step, when the trial checkpoint has told the last of the runs that trained to that step (a
    diverged run trains no further)."""
    from ray import tune

    from hiqc.train import Callbacks

    def on_metrics(step: int, metrics: dict) -> None:
        run.logger.log_train(step, metrics)
        run.trained_to = step
        run.latest["total_loss"] = metrics[train_metric("total_loss")]
        reports.poll()

    def on_eval(step: int, results: dict) -> None:
        run.logger.log_eval(step, results)
        run.latest["overall_success"] = results[OVERALL_RESULT]
        run.evaluated_at = step
        at_step = [other for other in runs if other.trained_to >= step and other.evaluated_at <= step]
        if all(other.evaluated_at == step for other in at_step):
            tune.report({**tune_metrics(step, at_step), EVALUATED_METRIC: step})
        reports.poll()

    def on_checkpoint(step: int, path: Path) -> None:
        run.saved_at = step
        reports.files_changing()
        # Runs may have trained past the step: the checkpoint waits for its step's background evaluation.
        at_step = [other for other in runs if other.trained_to >= step]
        if all(other.saved_at == step for other in at_step):
            reports.saved(tune_metrics(step, at_step))

    def on_paths(step: int, directory: Path) -> None:
        run.logger.log_paths(directory)

    return Callbacks(on_metrics, on_eval, on_checkpoint, on_paths, should_stop=PREEMPTION.is_set)


def tune_metrics(step: int, runs: list[TrackedRun]) -> dict[str, float]:
    """What Tune's tables show of a trial at `step`: its runs' mean loss and (once evaluated) success."""
    metrics = {"step": step}
    for name in ("total_loss", "overall_success"):
        values = [run.latest[name] for run in runs if name in run.latest]
        if values:
            metrics[f"mean_{name}"] = sum(values) / len(values)
    return metrics


def run_trial(config: dict, runtime: TrialRuntime) -> None:
    trial = runtime.trials[config[TRIAL_PARAM]]
    if not runtime.ray_logs:
        logging.getLogger("ray.train").setLevel(logging.WARNING)
    limit_gpu_memory(runtime.gpu_fraction)
    if GPU_MEMORY_VARIABLE in os.environ:
        print(f"trial {trial.name}: {GPU_MEMORY_VARIABLE}={os.environ[GPU_MEMORY_VARIABLE]}", flush=True)
    client = RetryingClient(client_for(runtime.tracking_uri))
    with environment(CLIENT_REQUESTS), MetricWriter(client) as writer:
        train_trial(trial, runtime, client, writer)


def refuse_without_gpu(gpu_fraction: float, runs: list[TrackedRun]) -> None:
    """Fail the runs and raise NoGpuError, not to be retried, unless JAX in this trial trains on a GPU."""
    import ray
    from ray import tune

    from hiqc.devices import NoGpuError, node_name, require_gpu

    # The node as the driver's own checks name one: its address in the cluster and its id.
    node_id = ray.get_runtime_context().get_node_id()
    address = next((node["NodeManagerAddress"] for node in ray.nodes() if node["NodeID"] == node_id), "?")
    try:
        require_gpu(f"resources.gpu {gpu_fraction:g}", node=f"{address} ({node_id[:8]}, host {node_name()})")
    except NoGpuError as err:
        for run in runs:
            run.logger.fail(ERRORED_PREFIX + f"{type(err).__name__}: {err}")
        tune.report({NOT_RETRIED_METRIC: 1})
        raise


def train_trial(trial: Trial, runtime: TrialRuntime, client, writer: MetricWriter) -> None:
    import jax

    from hiqc.train import TrainingDiverged, train_seeds

    device = jax.devices()[0].device_kind
    runs = []
    for spec in trial.runs:
        logger = RunLogger.attach(
            client,
            writer,
            runtime.experiment_id,
            spec,
            runtime.spec_text,
            runtime.commit,
            runtime.datasets.get(spec.env),
            runtime.identities.get(spec.key),
            device,
        )
        if logger.finished:
            print(f"run {spec.name} ({spec.key}): its MLflow run {logger.run_id} is already FINISHED", flush=True)
        else:
            runs.append(TrackedRun(spec, logger))
    if not runs:
        return
    if runtime.gpu_fraction > 0:
        refuse_without_gpu(runtime.gpu_fraction, runs)

    # The scratch directory (Tune keeps the checkpoints, MLflow the metrics). One per trial key: an
    # attempt killed before it could clean up leaves it to the trial's next attempt to clear.
    directory = Path(tempfile.gettempdir()) / "hiqc-trials" / trial.key
    shutil.rmtree(directory, ignore_errors=True)
    diverged: dict[int, TrainingDiverged] = {}
    reports = CheckpointReports(writer, lambda metrics: report_checkpoint(directory, metrics))
    try:
        config = runs[0].spec.config
        # The run's params keep the dataset's storage location; this node reads its own copy.
        config = {**config, "dataset_dir": datasets.on_this_node(config["dataset_dir"])}
        restore_tune_checkpoint(directory, [run.spec for run in runs])
        # The runs' configs differ in their seed only, which train_seeds sets for each.
        train_seeds(
            config,
            [run.spec.seed for run in runs],
            [directory / run.spec.key for run in runs],
            [run_callbacks(run, runs, reports) for run in runs],
            progress=False,
            checkpoint_dir=directory / TRIAL_CHECKPOINT,
            eval_workers=runtime.eval_workers,
            eval_in_background=runtime.eval_in_background,
        )
        reports.close()
    except TrainingDiverged as err:
        diverged = err.by_seed
        reports.close()
    except Exception as err:
        # The retry resumes from the checkpoint still waiting, unless tracking is what failed.
        with contextlib.suppress(Exception):
            reports.close()
        for run in runs:
            run.logger.fail(ERRORED_PREFIX + f"{type(err).__name__}: {err}")
        raise
    finally:
        shutil.rmtree(directory, ignore_errors=True)
    for run in runs:
        if run.spec.seed in diverged:
            run.logger.fail(DIVERGED_PREFIX + str(diverged[run.spec.seed]))
            print(f"run {run.spec.name} ({run.spec.key}) diverged: {diverged[run.spec.seed]}", flush=True)
    training = [run for run in runs if run.spec.seed not in diverged]
    if PREEMPTION.is_set() and any(run.trained_to < run.spec.config["steps"] for run in training):
        preempted(training)
    for run in training:
        run.logger.finish()


def preempted(runs: list[TrackedRun]) -> None:
    """After the checkpoint of where the runs stopped is reported: count the preemption on each run, tell
    the driver (so that Tune does not count it as a failure) and exit for Tune to retry the trial."""
    from ray import tune

    for run in runs:
        tags = run.logger.client.get_run(run.logger.run_id).data.tags
        run.logger.client.set_tag(run.logger.run_id, PREEMPTIONS_TAG, str(int(tags.get(PREEMPTIONS_TAG, "0")) + 1))
    steps = sorted({run.trained_to for run in runs})
    print(f"trial preempted: checkpointed at step {', '.join(map(str, steps))}; Tune retries it from there", flush=True)
    tune.report({PREEMPTED_METRIC: 1})
    raise TrialPreempted(f"preempted at step {', '.join(map(str, steps))}")
