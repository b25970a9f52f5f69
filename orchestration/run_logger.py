"""The writer of one run's MLflow run, in the process training it (docs/tracking.md says what it writes).

A retried or resumed run re-attaches to its MLflow run (found by its run key: `tracking.the_run`), and
metric steps at or below the last step already logged are skipped, so a run that repeats steps after
restoring an older checkpoint never logs a step twice. Metrics go through the trial's `MetricWriter` (in
the background); the other writes are few and wait for the server.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from hiqc.errors import fail
from hiqc.schema import (
    ATTEMPTS_TAG,
    CONFIG_ARTIFACT,
    DEVICE_TAG,
    EVAL_OVERALL_METRIC,
    FAILURE_TAG,
    PATHS_ARTIFACT,
    PROGRESS_METRIC,
    SPEC_ARTIFACT,
    eval_metric,
)
from orchestration.datasets import DatasetRecord
from orchestration.identity import Identity
from orchestration.sweep import RunSpec
from orchestration.tracking import PARAMS_PER_BATCH, one_line, param_value, the_run
from orchestration.tracking_writes import MetricWriter


def last_logged_step(client, run_id: str, metric: str) -> int:
    history = client.get_metric_history(run_id, metric)
    return max((point.step for point in history), default=-1)


def now_ms() -> int:
    return int(time.time() * 1000)


class RunLogger:
    """The writer of one run's MLflow run, in the process training it: its metrics through the trial's
    `writer`, its other writes through `client` directly."""

    def __init__(
        self, client, writer: MetricWriter, run_id: str, status: str, last_train_step: int, last_eval_step: int
    ):
        self.client = client
        self.writer = writer
        self.run_id = run_id
        self.status = status  # as found on attaching
        self.last_train_step = last_train_step
        self.last_eval_step = last_eval_step

    @classmethod
    def attach(
        cls,
        client,
        writer: MetricWriter,
        experiment_id: str,
        run_spec: RunSpec,
        spec_text: str,
        commit: str,
        dataset: DatasetRecord | None = None,
        identity: Identity | None = None,
        device: str | None = None,
    ) -> "RunLogger":
        """Find the run's MLflow run by its key, or create it; make sure it holds the run's params, dataset and
        artifacts (a first attempt may have died in between) and, unless it is FINISHED, count the attempt
        and mark it RUNNING. `device` (JAX's name of the accelerator, or `cpu`) is recorded for each
        attempt; `identity` on a run created here."""
        run, created = the_run(client, experiment_id, run_spec, commit, identity)
        found = cls(
            client,
            writer,
            run.info.run_id,
            run.info.status,
            -1 if created else last_logged_step(client, run.info.run_id, PROGRESS_METRIC),
            -1 if created else last_logged_step(client, run.info.run_id, EVAL_OVERALL_METRIC),
        )
        if run.info.status == "FINISHED":
            return found
        found.log_inputs(
            run_spec,
            spec_text,
            logged_params=run.data.params,
            dataset=dataset,
            logged_dataset=bool(run.inputs and run.inputs.dataset_inputs),
        )
        if device is not None:
            client.set_tag(run.info.run_id, DEVICE_TAG, device)
        if created:
            return found
        if FAILURE_TAG in run.data.tags:
            client.delete_tag(run.info.run_id, FAILURE_TAG)
        client.set_tag(run.info.run_id, ATTEMPTS_TAG, str(int(run.data.tags.get(ATTEMPTS_TAG, "1")) + 1))
        client.update_run(run.info.run_id, status="RUNNING")
        return found

    @property
    def finished(self) -> bool:
        return self.status == "FINISHED"

    def log_inputs(
        self,
        run_spec: RunSpec,
        spec_text: str,
        logged_params: dict[str, str],
        dataset: DatasetRecord | None,
        logged_dataset: bool,
    ) -> None:
        from mlflow.entities import Param

        params = {key: param_value(value) for key, value in sorted(run_spec.config.items())}
        changed = sorted(key for key, value in logged_params.items() if params.get(key) != value)
        if changed:
            fail(
                f"run {run_spec.name}: its resolved config differs from the one its MLflow run {self.run_id} "
                f"was started with ({', '.join(changed)}); the code's defaults changed, so run it as a new sweep"
            )
        missing = [Param(key, value) for key, value in params.items() if key not in logged_params]
        for start in range(0, len(missing), PARAMS_PER_BATCH):
            self.client.log_batch(self.run_id, params=missing[start : start + PARAMS_PER_BATCH])
        if dataset is not None and not logged_dataset:
            self.log_dataset(dataset)
        present = {artifact.path for artifact in self.client.list_artifacts(self.run_id)}
        if CONFIG_ARTIFACT not in present:
            self.client.log_text(self.run_id, json.dumps(run_spec.config, indent=2, sort_keys=True), CONFIG_ARTIFACT)
        if SPEC_ARTIFACT not in present:
            self.client.log_text(self.run_id, spec_text, SPEC_ARTIFACT)

    def log_dataset(self, dataset: DatasetRecord) -> None:
        """Log the run's dataset input. Runs of one dataset attaching at once may each find the dataset
        missing and create it: the later creation fails on the store's unique constraint, and is sent
        again once, when the dataset exists and is linked instead."""
        from mlflow.exceptions import MlflowException

        try:
            self.client.log_inputs(self.run_id, datasets=[dataset.as_input()])
        except MlflowException:
            if not self.client.get_run(self.run_id).inputs.dataset_inputs:
                self.client.log_inputs(self.run_id, datasets=[dataset.as_input()])

    def log_paths(self, directory: Path) -> None:
        """The final evaluation's pictures and numbers (`hiqc.episode_paths`) as the run's artifacts; a
        repeated evaluation of the same step writes the same files over them."""
        self.client.log_artifacts(self.run_id, str(directory), PATHS_ARTIFACT)

    def log_train(self, step: int, metrics: dict[str, float]) -> None:
        if step <= self.last_train_step:
            return
        self.log_metrics(step, metrics)
        self.last_train_step = step

    def log_eval(self, step: int, results: dict[str, float]) -> None:
        if step <= self.last_eval_step:
            return
        self.log_metrics(step, {eval_metric(result): value for result, value in results.items()})
        self.last_eval_step = step

    def log_metrics(self, step: int, metrics: dict[str, float]) -> None:
        from mlflow.entities import Metric

        timestamp = now_ms()
        # A step's points travel together (one request, one transaction on the server): a killed trial
        # leaves all of a step or none.
        self.writer.put(self.run_id, [Metric(key, float(value), timestamp, step) for key, value in metrics.items()])

    def finish(self) -> None:
        self.writer.flush()
        self.client.set_terminated(self.run_id, "FINISHED")

    def fail(self, reason: str) -> None:
        """End the run as FAILED with `reason`, after storing what it logged (when the writer can)."""
        try:
            self.writer.flush()
        except Exception:  # the reason the run fails, which the tag records
            pass
        self.client.set_tag(self.run_id, FAILURE_TAG, one_line(reason))
        self.client.set_terminated(self.run_id, "FAILED")
