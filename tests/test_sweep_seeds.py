"""Sweeps with `seeds_per_trial` > 1: a Tune trial trains a group of seeds with `train_seeds`, every
seed keeps its own MLflow run and metrics, and one checkpoint holds them all.

The trial's bookkeeping in one process (scripted training standing in for `train_seeds`): a crash and
its retry from the Tune checkpoint, and a seed that diverges alone. Real two-seed trials whose
worker and driver are killed on a Ray cluster are in test_sweep_run.py; Tune's retry of a killed trial
on a cluster is in test_cluster.py.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from test_sweep_run import (
    POINTMAZE,
    resumed_steps,
    runs_of,
    scratch_dir,
    steps,
    write_spec,
)

from hiqc.schema import (
    EVAL_OVERALL_METRIC,
    FAILURE_TAG,
    OVERALL_RESULT,
    RUN_KEY_TAG,
    SEED_TAG,
    STEPS_PER_SECOND_METRIC,
    TASK_IDS,
    task_result,
    train_metric,
)
from orchestration.sweep import load_spec

TASKS = tuple(map(task_result, TASK_IDS))


class ScriptedTraining:
    """Stands in for `hiqc.train.train_seeds`, calling back as it does: at each of `steps` past the trial
    checkpoint's, the metrics of every seed still training, then each one's evaluation, then the trial
    checkpoint (every seed's record) and each training seed's `on_checkpoint`. A seed in `diverges` goes
    non-finite at that step (no metrics, recorded as diverged, trains no further); `crash_after` raises
    after that step's checkpoint, as a lost worker would end the attempt."""

    def __init__(self, steps: tuple[int, ...], diverges: dict[int, int], crash_after: int | None = None):
        self.steps = steps
        self.diverges = diverges
        self.crash_after = crash_after
        self.resumed_from: list[int] = []
        self.evaluation: tuple[int, bool] | None = None

    def __call__(
        self, config, seeds, out_dirs, callbacks, progress, *, checkpoint_dir, eval_workers, eval_in_background
    ):
        from hiqc import checkpoint
        from hiqc.runs import saved_step
        from hiqc.train import TrainingDiverged

        self.evaluation = (eval_workers, eval_in_background)
        self.resumed_from = [saved_step(checkpoint_dir) or 0 for _ in seeds]
        diverged = {}
        for step in self.steps:
            if step <= min(self.resumed_from):
                continue
            training = [index for index, seed in enumerate(seeds) if seed not in diverged]
            for index in training:
                if self.diverges.get(seeds[index]) == step:
                    diverged[seeds[index]] = TrainingDiverged(
                        f"loss became non-finite at step {step} (train/total_loss)"
                    )
                else:
                    callbacks[index].on_metrics(
                        step, {train_metric("total_loss"): 1.0 / step, STEPS_PER_SECOND_METRIC: 100.0}
                    )
            still = [index for index in training if seeds[index] not in diverged]
            for index in still:
                callbacks[index].on_eval(step, {**{task: 0.5 for task in TASKS}, OVERALL_RESULT: 0.5})
            records = [{"seed": seed, "diverged": str(diverged[seed]) if seed in diverged else None} for seed in seeds]
            path = checkpoint.save(checkpoint_dir, {"step": step}, {"step": step, "seeds": records})
            for index in still:
                callbacks[index].on_checkpoint(step, path)
            if step == self.crash_after:
                raise RuntimeError("the worker was lost")
        if diverged:
            raise TrainingDiverged("; ".join(f"seed {seed}: {err}" for seed, err in diverged.items()), by_seed=diverged)
        return [{OVERALL_RESULT: 0.5} for _ in seeds]


def test_a_group_trial_keeps_each_seed_apart_through_a_retry_and_a_divergence(tmp_path, monkeypatch, capsys):
    import ray.tune

    import hiqc.train
    from orchestration.tracking import client_for, experiment_id_for
    from orchestration.trainable import TRIAL_CHECKPOINT, TRIAL_PARAM, TrialRuntime, run_trial

    spec_path = write_spec(tmp_path, "grouped", environments=[POINTMAZE], seeds=[0, 1], seeds_per_trial=2)
    sweep = load_spec(spec_path)
    (trial,) = sweep.trials
    key_of_seed = {run_spec.seed: run_spec.key for run_spec in trial.runs}
    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    runtime = TrialRuntime(
        trials={trial.key: trial},
        tracking_uri=store,
        experiment_id=experiment_id_for(client_for(store), sweep.experiment),
        spec_text=sweep.text,
        commit="test",
        gpu_fraction=0.0,
        eval_workers=3,
        eval_in_background=True,
    )
    # Tune's side: every reported checkpoint is kept (a copy, as Tune persists it), the last one restored.
    reports: list[tuple[dict, Path]] = []
    ahead = []  # a run's checkpoint in a report whose step MLflow did not hold yet

    def report(metrics, checkpoint=None):
        if checkpoint is None:  # an evaluation's report, for the sweep's event log
            return
        kept = tmp_path / "tune" / f"report-{len(reports)}"
        shutil.copytree(checkpoint.path, kept)
        reports.append((metrics, kept))
        by_key = {run.data.tags[RUN_KEY_TAG]: run.info.run_id for run in runs_of(store, sweep.experiment)}
        meta = json.loads((kept / TRIAL_CHECKPOINT / "checkpoint.json").read_text())
        for record in meta["seeds"]:
            key = key_of_seed[record["seed"]]
            if record["diverged"] is None and meta["step"] not in steps(store, by_key[key], train_metric("total_loss")):
                ahead.append((metrics["step"], key, meta["step"]))

    def last_checkpoint():
        return ray.tune.Checkpoint.from_directory(str(reports[-1][1])) if reports else None

    monkeypatch.setattr(ray.tune, "report", report)
    monkeypatch.setattr(ray.tune, "get_checkpoint", last_checkpoint)

    crashing = ScriptedTraining(steps=(500, 1000, 1500), diverges={}, crash_after=1000)
    monkeypatch.setattr(hiqc.train, "train_seeds", crashing)
    with pytest.raises(RuntimeError, match="the worker was lost"):
        run_trial({TRIAL_PARAM: trial.key}, runtime)
    # Checkpoints are reported once their metrics are stored, a newer one in place of one still waiting (the
    # scripted steps come faster than the store writes), the last one when the trial errors: each report
    # holds both seeds' checkpoint.
    reported = [metrics["step"] for metrics, _ in reports]
    assert reported[-1] == 1000 and reported == sorted(set(reported)) and set(reported) <= {500, 1000}
    for _, kept in reports:
        saved = json.loads((kept / TRIAL_CHECKPOINT / "checkpoint.json").read_text())["seeds"]
        assert sorted(key_of_seed[record["seed"]] for record in saved) == sorted(key_of_seed.values())
    runs = {run.data.tags[RUN_KEY_TAG]: run for run in runs_of(store, sweep.experiment)}
    assert len(runs) == 2 and {run.info.status for run in runs.values()} == {"FAILED"}
    assert all(run.data.tags[FAILURE_TAG] == "errored: RuntimeError: the worker was lost" for run in runs.values())

    # The retry resumes both seeds from the step-1000 checkpoint; seed 1 then diverges alone at 1500.
    retry = ScriptedTraining(steps=(500, 1000, 1500, 2000), diverges={1: 1500})
    monkeypatch.setattr(hiqc.train, "train_seeds", retry)
    run_trial({TRIAL_PARAM: trial.key}, runtime)
    assert retry.resumed_from == [1000, 1000]
    assert crashing.evaluation == retry.evaluation == (3, True)  # the runtime's evaluation settings reach train_seeds
    out = capsys.readouterr().out
    for run_spec in trial.runs:
        assert resumed_steps(out, run_spec.key) == [1000]
    assert f"run {trial.runs[1].name} ({trial.runs[1].key}) diverged: loss became non-finite at step 1500" in out
    # Once seed 1 diverged, a checkpoint step is reported once seed 0 saved its own.
    retried = [metrics["step"] for metrics, _ in reports][len(reported) :]
    assert retried[-1] == 2000 and retried == sorted(set(retried)) and set(retried) <= {1500, 2000}
    assert reports[-1][0] == {"step": 2000, "mean_total_loss": 1.0 / 2000, "mean_overall_success": 0.5}
    assert ahead == []  # no checkpoint was reported before its metrics were stored

    runs = {run.data.tags[RUN_KEY_TAG]: run for run in runs_of(store, sweep.experiment)}
    good, diverged = (runs[run_spec.key] for run_spec in trial.runs)
    assert good.info.status == "FINISHED" and FAILURE_TAG not in good.data.tags
    assert diverged.info.status == "FAILED"
    assert diverged.data.tags[FAILURE_TAG] == "diverged: loss became non-finite at step 1500 (train/total_loss)"
    assert steps(store, good.info.run_id, train_metric("total_loss")) == [500, 1000, 1500, 2000]
    assert steps(store, diverged.info.run_id, train_metric("total_loss")) == [500, 1000]
    assert steps(store, good.info.run_id, EVAL_OVERALL_METRIC) == [500, 1000, 1500, 2000]
    for run_spec, run in zip(trial.runs, (good, diverged)):
        assert (run.info.run_name, run.data.tags[SEED_TAG]) == (run_spec.name, str(run_spec.seed))
    assert not scratch_dir(trial.key).exists()
