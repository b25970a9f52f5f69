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
