"""What `hiqc sweep validate` shows of a spec before anything starts: the trials and runs it expands
into, where they would run and track, and a warning the driver repeats when it starts."""

from __future__ import annotations

import json

from orchestration.embedded_tracking import TRIALS_MEASURED
from orchestration.status import counted
from orchestration.sweep import Sweep
from orchestration.tracking import redact_uri


def embedded_tracking_warning(sweep: Sweep, tracking_uri: str | None) -> str | None:
    """A warning when more trials may run at once than the embedded tracking server was measured with
    (`tracking_uri`: the server the sweep tracks to, None for the embedded one)."""
    if tracking_uri:
        return None
    at_once = min(sweep.spec.max_concurrent_trials or len(sweep.trials), len(sweep.trials))
    if at_once <= TRIALS_MEASURED:
        return None
    return (
        f"warning: max_concurrent_trials: up to {at_once} trials at once, more than the "
        f"{TRIALS_MEASURED} the embedded tracking server (SQLite) was measured with; above it "
        f"their metrics reach MLflow late and checkpoints wait for them: set mlflow.tracking_uri to a "
        f"`hiqc tracking serve` server on PostgreSQL, or lower max_concurrent_trials"
    )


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
    elif (embedded := sweep.storage.embedded_tracking(sweep.directory)) is not None:
        tracking = f"an MLflow server started for the sweep over {embedded.database}"
    else:
        tracking = "none set (an object-store sweep needs mlflow.tracking_uri or --tracking-uri)"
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
    if (warning := embedded_tracking_warning(sweep, spec.mlflow.tracking_uri)) is not None:
        print(warning)
    width = max(len(run.name) for run in sweep.runs)
    print(f"  {'trial':>5}  {'key':<16}  {'run':<{width}}  overrides")
    for index, trial in enumerate(sweep.trials):
        for run in trial.runs:
            overrides = json.dumps(run.overrides, sort_keys=True)
            print(f"  {index:>5}  {run.key:<16}  {run.name:<{width}}  {overrides}")
