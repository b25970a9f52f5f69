"""The default event log: one line per event, Ray's own multi-line log records folded into one."""

from __future__ import annotations

import logging

import ray  # noqa: F401  (sets up the `ray` logger's handler, as in the driver)

from orchestration.events import OneLineRecords, one_line_ray_logs


def record(message: str, *args) -> logging.LogRecord:
    logger = logging.getLogger("ray.tune.execution.experiment_state")
    return logger.makeRecord(logger.name, logging.WARNING, __file__, 1, message, args, None)


def test_a_multi_line_ray_warning_is_one_line_of_the_event_log():
    one_line_ray_logs()
    one_line_ray_logs()  # installed once however often the driver asks
    handlers = logging.getLogger("ray").handlers
    assert handlers and all(sum(isinstance(f, OneLineRecords) for f in handler.filters) == 1 for handler in handlers)
    handler = handlers[0]
    warning = record(
        "Saving the experiment state took %.1f seconds.\n\nIt may become a bottleneck:\n  - set %s", 31.5, "X"
    )
    single = record("one line stays %s", "as it was")
    assert handler.filter(warning) and handler.filter(single)
    assert handler.format(warning).endswith(
        "Saving the experiment state took 31.5 seconds. It may become a bottleneck: - set X"
    )
    assert "\n" not in handler.format(warning) and handler.format(single).endswith("one line stays as it was")


def test_tunes_traceback_of_a_preempted_trial_is_left_out_and_other_errors_are_kept():
    from ray.exceptions import RayTaskError

    from orchestration.trainable import TrialPreempted

    one_line_ray_logs()
    handler = logging.getLogger("ray").handlers[0]
    logger = logging.getLogger("ray.tune.execution.tune_controller")

    def failed(cause: Exception) -> logging.LogRecord:
        error = RayTaskError("run_trial", f"Traceback (most recent call last):\n{type(cause).__name__}: {cause}", cause)
        return logger.makeRecord(logger.name, logging.ERROR, __file__, 1, "Trial task failed", (), (None, error, None))

    assert not handler.filter(failed(TrialPreempted("preempted at step 2500")))
    assert handler.filter(failed(RuntimeError("the worker was lost")))
