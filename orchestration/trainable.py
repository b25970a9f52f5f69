"""The Ray Tune function trainable: one trial is one `hiqc.train.train` call, tracked in its MLflow run.

Each trial runs in a fresh worker process (the Tuner does not reuse actors), so the JAX memory fraction
set here applies before JAX initializes its backend. A retried or resumed trial gets its last Tune
checkpoint copied into the run directory, where `train` resumes from it. A diverged trial (a loss went
NaN) ends its run as FAILED and returns normally: retrying it would diverge again. Any other error is
re-raised, and Tune retries the trial up to the spec's `max_failures`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path

from orchestration.spec import Trial
from orchestration.tracking import DIVERGED_PREFIX, ERRORED_PREFIX, TrialRun, client_for

# Each process's CUDA context lives outside XLA's memory pool, so trials sharing a GPU leave room for it.
GPU_MEMORY_HEADROOM = 0.9


@dataclasses.dataclass(frozen=True)
class TrialRuntime:
    """What every trial of one sweep invocation needs besides its key. It reaches the trials through
    `tune.with_parameters` (Ray's object store), not the Tune state on disk: the tracking URI may hold
    credentials, and a resumed sweep may track to a new server address."""

    trials: dict[str, Trial]  # by trial key
    tracking_uri: str
    experiment_id: str
    spec_text: str
    commit: str
    gpu_fraction: float


class TrialNames:
    """Tune's names for the trials (its tables, its directories), from their keys: the search space
    holds only the keys. Pickled into the Tune state, so it holds nothing secret."""

    def __init__(self, trials: list[Trial]):
        self.run_names = {trial.key: trial.run_name for trial in trials}

    def trial_name(self, tune_trial) -> str:
        return self.run_names[tune_trial.config["trial_key"]]

    def dirname(self, tune_trial) -> str:
        key = tune_trial.config["trial_key"]
        return f"{self.run_names[key].replace('/', '_')}_{key[:8]}"


def limit_gpu_memory(gpu_fraction: float) -> None:
    if gpu_fraction > 0:
        os.environ["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{GPU_MEMORY_HEADROOM * gpu_fraction:.3f}"


def restore_tune_checkpoint(trial: Trial, checkpoint_dir: Path) -> None:
    """Copy the trial's last Tune checkpoint (if any) to where `hiqc.train.train` resumes from."""
    from ray import tune

    checkpoint = tune.get_checkpoint()
    if checkpoint is None:
        return
    with checkpoint.as_directory() as directory:
        shutil.copytree(directory, checkpoint_dir)
    # checkpoint.json is the meta that hiqc.train saves beside the state.
    step = json.loads((checkpoint_dir / "checkpoint.json").read_text())["step"]
    print(f"trial {trial.run_name} ({trial.key}): resuming from its checkpoint at step {step}", flush=True)


def run_trial(config: dict, runtime: TrialRuntime) -> None:
    trial = runtime.trials[config["trial_key"]]
    limit_gpu_memory(runtime.gpu_fraction)
    from ray import tune

    from hiqc.train import Callbacks, TrainingDiverged, train

    run = TrialRun.attach(client_for(runtime.tracking_uri), runtime.experiment_id, trial, runtime.spec_text, runtime.commit)
    if run.finished:
        print(f"trial {trial.run_name} ({trial.key}): its MLflow run {run.run_id} is already FINISHED", flush=True)
        return
    latest: dict[str, float] = {}

    def on_metrics(step: int, metrics: dict) -> None:
        run.log_train(step, metrics)
        latest.update(step=step, total_loss=metrics["train/total_loss"])

    def on_eval(step: int, results: dict) -> None:
        run.log_eval(step, results)
        latest["overall_success"] = results["overall"]

    def on_checkpoint(step: int, path: Path) -> None:
        tune.report(dict(latest), checkpoint=tune.Checkpoint.from_directory(str(path.parent)))

    # The run directory is scratch (Tune keeps the checkpoints, MLflow the metrics). One per trial key:
    # an attempt killed before it could clean up leaves it to the trial's next attempt to clear.
    out_dir = Path(tempfile.gettempdir()) / "hiqc-trials" / trial.key
    shutil.rmtree(out_dir, ignore_errors=True)
    try:
        restore_tune_checkpoint(trial, out_dir / "checkpoint")
        train(trial.config, out_dir, Callbacks(on_metrics, on_eval, on_checkpoint), progress=False)
    except TrainingDiverged as err:
        run.fail(DIVERGED_PREFIX + str(err))
        print(f"trial {trial.run_name} ({trial.key}) diverged: {err}", flush=True)
        return
    except Exception as err:
        run.fail(ERRORED_PREFIX + f"{type(err).__name__}: {err}")
        raise
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)
    run.finish()
