"""The compact log `hiqc sweep run` prints by default: one line per trial event (started, evaluated,
checkpointed, retried, finished, failed), from a Ray Tune callback in the driver. Ray's own progress
tables are shown instead with `--verbose`."""

from __future__ import annotations

import logging
import time

from ray.tune import Callback

from orchestration.trainable import EVALUATED_METRIC, NOT_RETRIED_METRIC, PREEMPTED_METRIC, TrialPreempted

# Ray Tune's settings with the event log, set in the driver before Tune starts.
RAY_SETTINGS = {
    # Ray's newer console output prints its experiment header and result paths whatever the verbosity;
    # its older reporter prints nothing at verbosity 0, and the event log says what happens.
    "RAY_AIR_NEW_OUTPUT": "0",
    # Tune saves its experiment state whenever a trial has checkpointed `num_to_keep` times since the last
    # save, and warns in three lines when such saves come within seconds of each other. That save is what
    # keeps a killed driver at most one reported checkpoint behind (orchestration.driver.CHECKPOINTS_KEPT),
    # so it is wanted however often trials checkpoint; 0 turns the warning off.
    "TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S": "0",
}


class OneLineRecords(logging.Filter):
    """Folds a log record of several lines into one: in the event log, a line is an event. Tune's record
    of a preempted trial's error (its traceback) is left out: the event log's `retried` line says it."""

    def filter(self, record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        if error is not None and TrialPreempted.__name__ in str(error):
            return False
        message = record.getMessage()
        if "\n" in message:
            record.msg, record.args = " ".join(message.split()), None
        return True


def one_line_ray_logs() -> None:
    """Ray's log records, one line each (Ray's loggers print through the handlers of its `ray` logger)."""
    for handler in logging.getLogger("ray").handlers:
        if not any(isinstance(existing, OneLineRecords) for existing in handler.filters):
            handler.addFilter(OneLineRecords())


def event_line(name: str, event: str, detail: str = "") -> str:
    return f"{time.strftime('%H:%M:%S')} {event:<12} {name}" + (f"  {detail}" if detail else "")


class Preemptions(Callback):
    """A trial's preemption is not one of its failures. A preempted trial reports `PREEMPTED_METRIC` once
    its checkpoint is reported, then raises for Tune to retry it; Tune counts the error before any
    callback hears of it and retries only within `max_failures`, so the count is taken back here, on
    the report that comes first."""

    def preempted(self) -> set[str]:
        # Kept in the instance's dict: a sweep first run before this existed restores a callback pickled
        # without it.
        return self.__dict__.setdefault("preempted_trials", set())

    def on_trial_result(self, iteration, trials, trial, result, **info):
        if result.get(PREEMPTED_METRIC):
            trial.run_metadata.num_failures -= 1
            self.preempted().add(trial.trial_id)


class EventLog(Preemptions):
    """Prints each trial event as one line (Tune calls these in the driver, one at a time)."""

    def __init__(self, max_failures: int):
        self.max_failures = max_failures

    def log(self, trial, event: str, detail: str = "") -> None:
        print(event_line(str(trial), event, detail), flush=True)

    def on_trial_start(self, iteration, trials, trial, **info):
        self.log(trial, "started")

    def on_trial_result(self, iteration, trials, trial, result, **info):
        super().on_trial_result(iteration, trials, trial, result, **info)
        if EVALUATED_METRIC in result:
            success = result.get("mean_overall_success")
            self.log(
                trial,
                "evaluated",
                f"step {result[EVALUATED_METRIC]}" + ("" if success is None else f", success {success:.3f}"),
            )

    def on_checkpoint(self, iteration, trials, trial, checkpoint, **info):
        step = trial.last_result.get("step")
        self.log(trial, "checkpointed", "" if step is None else f"step {step}")

    def on_trial_recover(self, iteration, trials, trial, **info):
        if trial.trial_id in self.preempted():
            self.preempted().discard(trial.trial_id)
            self.log(trial, "retried", "after a preemption (not counted as a failure), from where it stopped")
            return
        self.log(
            trial,
            "retried",
            f"after failure {trial.num_failures} (at most {self.max_failures} retries), from its last checkpoint",
        )

    def on_trial_complete(self, iteration, trials, trial, **info):
        self.log(trial, "finished")

    def on_trial_error(self, iteration, trials, trial, **info):
        self.log(trial, "failed", f"after {trial.num_failures} failure{'s' * (trial.num_failures != 1)}")


class NoRetryAfterRefusal(Callback):
    """A trial that reports `NOT_RETRIED_METRIC` and then raises (it refused to train for a reason that a
    retry on its node cannot change) errors for good. Tune decides on a retry when the error arrives, from
    the trial's `max_failures`, and the report comes before the error. A trial started again (`hiqc sweep
    rerun-failed`, after the node was fixed) gets the spec's `max_failures` back."""

    def __init__(self, max_failures: int):
        self.max_failures = max_failures

    def on_trial_start(self, iteration, trials, trial, **info):
        trial.max_failures = self.max_failures

    def on_trial_result(self, iteration, trials, trial, result, **info):
        if result.get(NOT_RETRIED_METRIC):
            trial.max_failures = 0
