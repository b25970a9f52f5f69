"""hiqc/schema.py is the one definition of what a run is recorded under: runs written by the sweep layer's
writer (orchestration/tracking.py) read back through the dashboards' loader (dashboards/fetch.py) with
everything the dashboards use, in a real MLflow SQLite store."""

from __future__ import annotations

import yaml

from dashboards.fetch import load_runs
from hiqc.schema import (
    DIVERGED_PREFIX,
    EVAL_OVERALL_METRIC,
    EVAL_TASK_METRICS,
    OVERALL_RESULT,
    PROGRESS_METRIC,
    STEPS_PER_SECOND_METRIC,
    TASK_IDS,
    task_result,
    train_metric,
    val_metric,
)
from orchestration.datasets import dataset_record
from orchestration.run_logger import RunLogger
from orchestration.sweep import parse_spec
from orchestration.tracking import client_for, experiment_id_for
from orchestration.tracking_writes import MetricWriter

POINTMAZE = "pointmaze-medium-navigate-v0"
COMMIT = "0123456789abcdef0123456789abcdef01234567"


def test_runs_written_by_the_tracking_writer_read_back_through_the_dashboards_loader(tmp_path):
    spec = {
        "name": "schema-sweep",
        "methods": ["gcbc"],
        "environments": [{"id": POINTMAZE, "source": "generate", "episodes": 10, "episode_steps": 100}],
        "seeds": [0, 1],
        "grid": {"lr": [0.001]},
        "storage": str(tmp_path / "sweeps"),
    }
    sweep = parse_spec(yaml.safe_dump(spec), "spec.yaml")
    finished, diverged = sweep.runs
    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = client_for(store)
    client.create_experiment(sweep.experiment, artifact_location=(tmp_path / "artifacts").as_uri())
    experiment_id = experiment_id_for(client, sweep.experiment)
    dataset = dataset_record(POINTMAZE, "generated", str(tmp_path), {"train.npz": "ab", "val.npz": "cd"}, seed=0)
    rates = {task_result(task): task / 10 for task in TASK_IDS}
    with MetricWriter(client) as writer:
        for run in sweep.runs:
            logger = RunLogger.attach(client, writer, experiment_id, run, sweep.text, COMMIT, dataset)
            logger.log_train(
                500, {train_metric("total_loss"): 0.5, val_metric("total_loss"): 0.6, STEPS_PER_SECOND_METRIC: 9.0}
            )
            logger.log_eval(500, {**rates, OVERALL_RESULT: sum(rates.values()) / len(rates)})
            if run is finished:
                logger.finish()
            else:
                logger.fail(DIVERGED_PREFIX + "loss became non-finite at step 600 (train/total_loss)")

    loaded = load_runs(sweep.experiment, store, sweep=sweep.name)
    assert loaded.untagged_run_ids == () and loaded.specs == {sweep.name: sweep.text}
    records = {record.seed: record for record in loaded.runs}
    assert sorted(records) == [0, 1]
    for run in sweep.runs:
        record = records[run.seed]
        assert (record.name, record.sweep, record.method, record.env, record.variant) == (
            run.name,
            sweep.name,
            "gcbc",
            POINTMAZE,
            "lr=0.001",
        )
        assert record.axes == {"lr": "0.001"} and record.git_commit == COMMIT and "mlflow" in record.versions
        assert {train_metric("total_loss"), EVAL_OVERALL_METRIC, *EVAL_TASK_METRICS} <= record.logged_metrics
    ok, failed = records[finished.seed], records[diverged.seed]
    assert (ok.status, ok.failure) == ("FINISHED", None)
    assert (
        failed.status == "FAILED"
        and failed.failure == "diverged: loss became non-finite at step 600 (train/total_loss)"
    )
    assert ok.histories == {
        metric: ((500, rates[task_result(task)]),) for metric, task in zip(EVAL_TASK_METRICS, TASK_IDS)
    }
    assert ok.last_steps[PROGRESS_METRIC] == 500

    # The persisted names, written out as docs/tracking.md gives them: stores written earlier must still read.
    raw = client.get_run(ok.run_id)
    assert {
        "hiqc.sweep",
        "hiqc.method",
        "hiqc.env",
        "hiqc.seed",
        "hiqc.run_key",
        "hiqc.variant",
        "hiqc.overrides",
        "hiqc.axis.lr",
        "hiqc.git_commit",
        "hiqc.versions",
        "hiqc.attempts",
        "mlflow.source.type",
        "mlflow.source.name",
        "mlflow.source.git.commit",
    } <= set(raw.data.tags)
    assert raw.data.tags["hiqc.run_key"] == finished.key and "hiqc.failure" in client.get_run(failed.run_id).data.tags
    assert {
        "train/total_loss",
        "val/total_loss",
        "perf/steps_per_second",
        *(f"eval/task{task}_success" for task in range(1, 6)),
        "eval/overall_success",
    } == set(raw.data.metrics)
    (logged,) = raw.inputs.dataset_inputs
    assert [(tag.key, tag.value) for tag in logged.tags] == [("mlflow.data.context", "train")]
    assert (logged.dataset.name, logged.dataset.source_type) == (POINTMAZE, "generated")
    assert client.get_experiment(experiment_id).tags["mlflow.experimentKind"] == "custom_model_development"


def test_a_run_written_under_the_old_run_key_tag_is_found_by_its_key(tmp_path):
    """Runs written before the run key's tag was renamed (`hiqc.trial_key`) are found again by their key:
    a resumed or extended sweep attaches to them instead of training a second run."""
    from orchestration.tracking import runs_of_key, sweep_runs

    client = client_for(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment_id = experiment_id_for(client, "before")
    old = client.create_run(experiment_id, tags={"hiqc.sweep": "before", "hiqc.trial_key": "k-old"})
    new = client.create_run(experiment_id, tags={"hiqc.sweep": "before", "hiqc.run_key": "k-new"})
    assert [run.info.run_id for run in runs_of_key(client, experiment_id, "k-old")] == [old.info.run_id]
    assert [run.info.run_id for run in runs_of_key(client, experiment_id, "k-new")] == [new.info.run_id]
    found = sweep_runs(client, experiment_id, "before")
    assert {key: run.info.run_id for key, run in found.items()} == {"k-old": old.info.run_id, "k-new": new.info.run_id}
