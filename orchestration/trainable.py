"""The Ray Tune function trainable: one trial trains a group of seeds (the spec's `seeds_per_trial`) with
one `hiqc.train.train_seeds` call, each seed tracked in its own MLflow run.

Each trial runs in a fresh worker process (the Tuner does not reuse actors), so the JAX memory fraction
set here applies before JAX initializes its backend. Every seed trains in its own run directory,
`<trial key>/` in the trial's scratch directory, and a Tune checkpoint is that whole scratch directory:
a retried or resumed trial gets its last one copied back, and every seed resumes from its own
checkpoint. A seed whose loss goes NaN ends its run as FAILED (diverged) while the others train on, and
the trial returns normally: retrying it would diverge again. Any other error ends the runs of all its
seeds as FAILED and is re-raised, and Tune retries the trial up to the spec's `max_failures`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path

from hiqc.schema import DIVERGED_PREFIX, ERRORED_PREFIX, OVERALL_RESULT, train_metric
from orchestration import datasets
from orchestration.spec import Trial, TrialGroup
from orchestration.tracking import DatasetRecord, TrialRun, client_for

# Each process's CUDA context lives outside XLA's memory pool, so trials sharing a GPU leave room for it.
GPU_MEMORY_HEADROOM = 0.9
# In the result a trial reports to Tune once its seeds are evaluated at a step (the sweep's event log).
EVALUATED_METRIC = "evaluated_step"
GPU_MEMORY_VARIABLE = "XLA_PYTHON_CLIENT_MEM_FRACTION"


@dataclasses.dataclass(frozen=True)
class TrialRuntime:
    """What every trial of one sweep invocation needs besides its group key. It reaches the trials through
    `tune.with_parameters` (Ray's object store), not the Tune state on disk: the tracking URI may hold
    credentials, and a resumed sweep may track to a new server address."""

    groups: dict[str, TrialGroup]  # by group key
    tracking_uri: str
    experiment_id: str
    spec_text: str
    commit: str
    gpu_fraction: float
    eval_workers: int
    eval_in_background: bool
    datasets: dict[str, DatasetRecord] = dataclasses.field(default_factory=dict)  # by dataset id


class TrialNames:
    """Tune's names for the trials (its tables, its directories), from their group keys: the search space
    holds only the keys. Pickled into the Tune state, so it holds nothing secret."""

    def __init__(self, groups: tuple[TrialGroup, ...]):
        self.names = {group.key: group.name for group in groups}

    def trial_name(self, tune_trial) -> str:
        return self.names[tune_trial.config["group_key"]]

    def dirname(self, tune_trial) -> str:
        key = tune_trial.config["group_key"]
        return f"{self.names[key].replace('/', '_')}_{key[:8]}"


@dataclasses.dataclass
class SeedProgress:
    """One seed of a trial while it trains: its MLflow run and how far it got in this attempt."""

    trial: Trial
    run: TrialRun
    trained_to: int = -1  # the step of its last metrics
    saved_at: int = -1  # the step of its last checkpoint
    evaluated_at: int = -1  # the step of its last evaluation
    latest: dict[str, float] = dataclasses.field(default_factory=dict)  # for Tune's tables


def limit_gpu_memory(gpu_fraction: float) -> None:
    if gpu_fraction > 0:
        os.environ[GPU_MEMORY_VARIABLE] = f"{GPU_MEMORY_HEADROOM * gpu_fraction:.3f}"


def restore_tune_checkpoint(directory: Path, trials: list[Trial]) -> None:
    """Copy the trial's last Tune checkpoint (if any) to its scratch `directory`, where each seed's run
    directory holds the checkpoint `hiqc.train.train_seeds` resumes it from."""
    from ray import tune

    checkpoint = tune.get_checkpoint()
    if checkpoint is None:
        return
    with checkpoint.as_directory() as saved:
        shutil.copytree(saved, directory)
    for trial in trials:
        # checkpoint.json is the meta that hiqc.train saves beside the state; a seed that diverged
        # before its first checkpoint has none.
        meta = directory / trial.key / "checkpoint" / "checkpoint.json"
        if meta.is_file():
            step = json.loads(meta.read_text())["step"]
            print(f"trial {trial.run_name} ({trial.key}): resuming from its checkpoint at step {step}", flush=True)


def seed_callbacks(seed: SeedProgress, seeds: list[SeedProgress], directory: Path):
    """The callbacks of one seed: its metrics to its own run; the trial's Tune checkpoint (`directory`,
    every seed's) once per checkpoint step, when the last of the seeds that trained to that step has
    saved its own (a diverged seed trains no further; a seed restored behind the others catches up
    alone first)."""
    from ray import tune

    from hiqc.train import Callbacks

    def on_metrics(step: int, metrics: dict) -> None:
        seed.run.log_train(step, metrics)
        seed.trained_to = step
        seed.latest["total_loss"] = metrics[train_metric("total_loss")]

    def on_eval(step: int, results: dict) -> None:
        seed.run.log_eval(step, results)
        seed.latest["overall_success"] = results[OVERALL_RESULT]
        seed.evaluated_at = step
        at_step = [other for other in seeds if other.trained_to >= step and other.evaluated_at <= step]
        if all(other.evaluated_at == step for other in at_step):
            tune.report({**tune_metrics(step, at_step), EVALUATED_METRIC: step})

    def on_checkpoint(step: int, path: Path) -> None:
        seed.saved_at = step
        at_step = [other for other in seeds if other.trained_to == step]
        if all(other.saved_at == step for other in at_step):
            tune.report(tune_metrics(step, at_step), checkpoint=tune.Checkpoint.from_directory(str(directory)))

    return Callbacks(on_metrics, on_eval, on_checkpoint)


def tune_metrics(step: int, seeds: list[SeedProgress]) -> dict[str, float]:
    """What Tune's tables show of a trial at `step`: its seeds' mean loss and (once evaluated) success."""
    metrics = {"step": step}
    for name in ("total_loss", "overall_success"):
        values = [seed.latest[name] for seed in seeds if name in seed.latest]
        if values:
            metrics[f"mean_{name}"] = sum(values) / len(values)
    return metrics


def run_trial(config: dict, runtime: TrialRuntime) -> None:
    group = runtime.groups[config["group_key"]]
    limit_gpu_memory(runtime.gpu_fraction)
    if GPU_MEMORY_VARIABLE in os.environ:
        print(f"trial {group.name}: {GPU_MEMORY_VARIABLE}={os.environ[GPU_MEMORY_VARIABLE]}", flush=True)
    from hiqc.train import TrainingDiverged, train_seeds

    client = client_for(runtime.tracking_uri)
    seeds = []
    for trial in group.trials:
        run = TrialRun.attach(
            client, runtime.experiment_id, trial, runtime.spec_text, runtime.commit, runtime.datasets.get(trial.env)
        )
        if run.finished:
            print(f"trial {trial.run_name} ({trial.key}): its MLflow run {run.run_id} is already FINISHED", flush=True)
        else:
            seeds.append(SeedProgress(trial, run))
    if not seeds:
        return

    # The scratch directory (Tune keeps the checkpoints, MLflow the metrics). One per group key: an
    # attempt killed before it could clean up leaves it to the trial's next attempt to clear.
    directory = Path(tempfile.gettempdir()) / "hiqc-trials" / group.key
    shutil.rmtree(directory, ignore_errors=True)
    diverged: dict[int, TrainingDiverged] = {}
    try:
        config = seeds[0].trial.config
        # The run's params keep the dataset's storage location; this node reads its own copy.
        config = {**config, "dataset_dir": datasets.on_this_node(config["dataset_dir"])}
        restore_tune_checkpoint(directory, [seed.trial for seed in seeds])
        # The seeds' configs differ in their seed only, which train_seeds sets for each.
        train_seeds(
            config,
            [seed.trial.seed for seed in seeds],
            [directory / seed.trial.key for seed in seeds],
            [seed_callbacks(seed, seeds, directory) for seed in seeds],
            progress=False,
            eval_workers=runtime.eval_workers,
            eval_in_background=runtime.eval_in_background,
        )
    except TrainingDiverged as err:
        diverged = err.by_seed
    except Exception as err:
        for seed in seeds:
            seed.run.fail(ERRORED_PREFIX + f"{type(err).__name__}: {err}")
        raise
    finally:
        shutil.rmtree(directory, ignore_errors=True)
    for seed in seeds:
        if seed.trial.seed in diverged:
            seed.run.fail(DIVERGED_PREFIX + str(diverged[seed.trial.seed]))
            print(f"trial {seed.trial.run_name} ({seed.trial.key}) diverged: {diverged[seed.trial.seed]}", flush=True)
        else:
            seed.run.finish()
