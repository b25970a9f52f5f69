"""A trial's writes to a real embedded MLflow server (orchestration/tracking_writes.py): its metrics go on
while the server is down and are all stored, once, when it is back; runs of one dataset attaching at once
all attach; a second run of a key is deleted; a write the server refuses fails at once; an unreachable
server ends in one line."""

from __future__ import annotations

import threading

import pytest
import yaml

from bench.local_cluster import wait_until
from hiqc.environ import environment
from hiqc.schema import ATTEMPTS_TAG, PROGRESS_METRIC, RUN_KEY_TAG, train_metric
from orchestration.cluster import free_port
from orchestration.datasets import dataset_record
from orchestration.embedded_tracking import MlflowServer
from orchestration.run_logger import RunLogger
from orchestration.sweep import parse_spec
from orchestration.tracking import client_for, experiment_id_for, run_tags
from orchestration.tracking_writes import (
    CLIENT_REQUESTS,
    MetricWriter,
    RetryingClient,
    TrackingUnavailable,
    is_transient,
    retrying,
)

POINTMAZE = "pointmaze-medium-navigate-v0"
COMMIT = "0123456789abcdef0123456789abcdef01234567"
LOSS = train_metric("total_loss")


def sweep_of(tmp_path, name: str, seeds: int):
    spec = {
        "name": name,
        "methods": ["gcbc"],
        "environments": [{"id": POINTMAZE, "source": "generate", "episodes": 10, "episode_steps": 100}],
        "seeds": list(range(seeds)),
        "storage": str(tmp_path / "sweeps"),
    }
    return parse_spec(yaml.safe_dump(spec), "spec.yaml")


def started_server(directory):
    started = MlflowServer(directory)
    started.start()
    started.wait_until_ready()
    return started


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A server the tests share (each with its own sweep)."""
    started = started_server(tmp_path_factory.mktemp("mlflow"))
    yield started
    started.stop()


def steps_of(client, run_id: str, metric: str) -> list[int]:
    return sorted(point.step for point in client.get_metric_history(run_id, metric))


def log_step(logger: RunLogger, step: int) -> None:
    logger.log_train(step, {LOSS: 1.0 / step, PROGRESS_METRIC: 100.0})


def test_through_a_server_outage_training_goes_on_and_a_checkpoint_waits_for_its_metrics(tmp_path, monkeypatch):
    from orchestration import tracking_writes

    monkeypatch.setattr(tracking_writes, "LONGEST_PAUSE_S", 1.0)  # back soon after the server is
    server = started_server(tmp_path / "mlflow")
    back = MlflowServer(server.directory)
    back.port, back.url = server.port, server.url  # started again: the same address and database
    try:
        outage(tmp_path, server, back)
    finally:
        server.stop()
        back.stop()


def outage(tmp_path, server: MlflowServer, back: MlflowServer) -> None:
    from orchestration.trainable import CheckpointReports

    sweep = sweep_of(tmp_path, "outage", seeds=2)
    reader = client_for(server.url)
    reported = []  # (the report's step, each run's steps stored when it was made)

    def report(metrics: dict) -> None:
        reported.append((metrics["step"], [steps_of(reader, logger.run_id, LOSS) for logger in loggers]))

    with environment(CLIENT_REQUESTS):
        client = RetryingClient(client_for(server.url))
        experiment_id = experiment_id_for(client, sweep.experiment)
        with MetricWriter(client) as writer:
            loggers = [RunLogger.attach(client, writer, experiment_id, run, sweep.text, COMMIT) for run in sweep.runs]
            reports = CheckpointReports(writer, report)
            for step in range(1, 6):
                for logger in loggers:
                    log_step(logger, step)
            writer.flush()
            assert writer.stored_through(writer.mark()) and writer.mark() == 2 * 5

            server.stop()
            for step in range(6, 11):
                for logger in loggers:
                    log_step(logger, step)
            reports.saved({"step": 10})
            for step in range(11, 21):
                for logger in loggers:
                    log_step(logger, step)
                reports.poll()
            # Every call returned with the server down, nothing of them was stored, nothing reported.
            assert writer.stored_to == 2 * 5 and writer.mark() == 2 * 20 and reported == []

            back.start()
            back.wait_until_ready()
            wait_until(lambda: reports.poll() or reported, 120, "the checkpoint's report")
            ((step, stored),) = reported
            assert step == 10 and all(set(range(1, 11)) <= set(steps) for steps in stored), stored
            for logger in loggers:
                logger.finish()
    for logger in loggers:
        for metric in (LOSS, PROGRESS_METRIC):
            assert steps_of(reader, logger.run_id, metric) == list(range(1, 21)), metric
        assert reader.get_run(logger.run_id).info.status == "FINISHED"


def test_runs_of_one_dataset_attaching_at_once_each_get_it(tmp_path, server):
    sweep = sweep_of(tmp_path, "attaching-at-once", seeds=12)
    client = RetryingClient(client_for(server.url))
    experiment_id = experiment_id_for(client, sweep.experiment)
    dataset = dataset_record(POINTMAZE, "generated", str(tmp_path), {"train.npz": "ab", "val.npz": "cd"}, seed=0)
    start, errors, loggers = threading.Barrier(len(sweep.runs)), [], []

    def attach(run, writer):
        start.wait()
        try:
            loggers.append(RunLogger.attach(client, writer, experiment_id, run, sweep.text, COMMIT, dataset))
        except Exception as err:
            errors.append(err)

    with MetricWriter(client) as writer:
        threads = [threading.Thread(target=attach, args=(run, writer)) for run in sweep.runs]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert errors == [] and len(loggers) == len(sweep.runs)
    for logger in loggers:
        (attached,) = client.get_run(logger.run_id).inputs.dataset_inputs
        assert attached.dataset.digest == dataset.digest


def test_a_second_run_of_a_key_is_deleted_and_the_oldest_attached(tmp_path, server):
    sweep = sweep_of(tmp_path, "second-run", seeds=1)
    (run,) = sweep.runs
    client = client_for(server.url)
    experiment_id = experiment_id_for(client, sweep.experiment)
    # As a create request sent again after its answer was lost would leave them.
    first, second = (client.create_run(experiment_id, run_name=run.name, tags=run_tags(run, COMMIT)) for _ in "12")
    with MetricWriter(client) as writer:
        logger = RunLogger.attach(client, writer, experiment_id, run, "spec", COMMIT)
    assert logger.run_id == first.info.run_id
    found = client.search_runs([experiment_id], filter_string=f"tags.`{RUN_KEY_TAG}` = '{run.key}'")
    assert [found_run.info.run_id for found_run in found] == [first.info.run_id]
    assert client.get_run(second.info.run_id).info.lifecycle_stage == "deleted"
    assert client.get_run(first.info.run_id).data.tags[ATTEMPTS_TAG] == "2"


def test_a_write_the_server_refuses_fails_at_once(tmp_path, server):
    from mlflow.entities import Metric

    client = RetryingClient(client_for(server.url))
    experiment_id = experiment_id_for(client, "refused")
    run_id = client.create_run(experiment_id).info.run_id
    client.delete_run(run_id)
    writer = MetricWriter(client)
    writer.put(run_id, [Metric(LOSS, 1.0, 0, 1)])
    with pytest.raises(Exception) as refused:
        writer.flush()
    assert not is_transient(refused.value) and "deleted" in str(refused.value).lower(), refused.value
    with pytest.raises(type(refused.value)):
        writer.put(run_id, [Metric(LOSS, 1.0, 0, 2)])
    writer.thread.join()


def test_an_unreachable_server_ends_in_one_line_after_the_tolerance():
    client = client_for(f"http://127.0.0.1:{free_port()}")
    with environment(CLIENT_REQUESTS):
        with pytest.raises(TrackingUnavailable) as gave_up:
            retrying(lambda: client.get_experiment_by_name("writes"), "a read", tolerance_s=2)
    message = str(gave_up.value)
    assert message.startswith("the tracking server did not take a read for 2 s: MlflowException: API request to")
    assert "\n" not in message
