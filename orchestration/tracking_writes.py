"""How a sweep's writes reach the tracking server: through its outages, and a trial's metrics off its
training thread.

A `RetryingClient` sends an MLflow call again after each transient failure (no connection, a 5xx, a
429), after a growing pause, for up to `OUTAGE_TOLERANCE_S`: long enough for a tracking server or its
database to be restarted. A call that the server refused (a bad value, a missing run) fails at once.

The training thread hands each step's metrics to a `MetricWriter` and goes on: one background thread
per trial sends them, everything pending for a run in one `log_batch` request, so a slow or saturated
server means fewer, larger requests rather than a waiting trial. A request sent again carries the
same points with the same timestamps, and MLflow stores a point once per (key, timestamp, step,
value): a request that reached the server before its answer was lost stores nothing twice. Each
run's points leave in the order they came, a step's points in one request, so what the server holds
of a run is always a prefix of what the trial logged, in whole steps. `stored_through(mark)` tells
when everything handed over before a `mark()` is stored, and `flush` waits for it: a trial reports a
checkpoint only then, so a checkpoint never runs ahead of its metrics. The queue is bounded: a trial
that outruns an unreachable server for long enough waits in `put`; it never drops a point.
"""

from __future__ import annotations

import collections
import itertools
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from hiqc.errors import HiqcError

# MLflow accepts at most this many metrics in one log_batch call.
METRICS_PER_BATCH = 1000
# Points held for the server at most, far more than a trial logs between two checkpoints; past it, `put`
# waits.
QUEUE_CAPACITY = 200_000
# How long one write keeps retrying an unreachable server before the trial fails (Tune then retries it
# from its last checkpoint): long enough for a tracking server or its database to be restarted.
OUTAGE_TOLERANCE_S = 600.0
FIRST_PAUSE_S = 0.5
LONGEST_PAUSE_S = 15.0
# HTTP statuses MLflow's own client treats as transient, as this module does.
TRANSIENT_STATUSES = frozenset({408, 429, 500, 502, 503, 504})
# In the trial's process, this module's retry loop is the only one: MLflow's own defaults would sleep for
# minutes inside one call, unseen.
CLIENT_REQUESTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "60"}

T = TypeVar("T")


class TrackingUnavailable(HiqcError):
    """The tracking server did not take a write within `OUTAGE_TOLERANCE_S`."""


def is_transient(err: BaseException) -> bool:
    """Whether a failed MLflow call may succeed when sent again: the server was unreachable, overloaded
    or failed inside; not a request it refused (a bad value, a missing run)."""
    from mlflow.exceptions import MlflowException

    if isinstance(err, (ConnectionError, TimeoutError)):
        return True
    if isinstance(err, MlflowException):
        return err.get_http_status_code() in TRANSIENT_STATUSES
    return type(err).__module__.split(".")[0] in ("requests", "urllib3")


def pauses(tolerance_s: float):
    """The pauses between attempts (doubling up to `LONGEST_PAUSE_S`) until `tolerance_s` has passed."""
    deadline = time.monotonic() + tolerance_s
    pause = FIRST_PAUSE_S
    while time.monotonic() + pause < deadline:
        yield pause
        pause = min(2 * pause, LONGEST_PAUSE_S)


def retrying(call: Callable[[], T], what: str, tolerance_s: float = OUTAGE_TOLERANCE_S) -> T:
    """`call()`, sent again after each transient failure until `tolerance_s` has passed; then a one-line
    `TrackingUnavailable` naming `what`. A failure that is not transient is raised at once."""
    for pause in itertools.chain(pauses(tolerance_s), [None]):  # None: the last attempt
        try:
            return call()
        except Exception as err:
            if not is_transient(err):
                raise
            last = err
        if pause is not None:
            time.sleep(pause)
    reason = " ".join(str(last).split())[:300]
    raise TrackingUnavailable(
        f"the tracking server did not take {what} for {tolerance_s:.0f} s: {type(last).__name__}: {reason}"
    )


class RetryingClient:
    """An `MlflowClient` whose every call is `retrying`."""

    def __init__(self, client, tolerance_s: float = OUTAGE_TOLERANCE_S):
        self.client = client
        self.tolerance_s = tolerance_s

    def __getattr__(self, name: str):
        method = getattr(self.client, name)

        def call(*args, **kwargs):
            return retrying(lambda: method(*args, **kwargs), f"a {name} call", self.tolerance_s)

        return call


class MetricWriter:
    """The background writer of one trial's metric points (all of its runs), through `client` (a
    `RetryingClient`, so that a write rides out an outage; when it gives up, the trial fails)."""

    def __init__(self, client, capacity: int = QUEUE_CAPACITY):
        self.client = client
        self.capacity = capacity
        self.pending: collections.deque[tuple[str, list[Any]]] = collections.deque()  # (run id, metrics)
        self.queued = 0  # points in `pending` and in the requests being sent
        self.handed = 0  # steps handed over, ever: the mark of the latest
        self.stored_to = 0  # the mark through which every step is stored
        self.error: BaseException | None = None
        self.closing = False
        self.changed = threading.Condition()
        self.thread = threading.Thread(target=self.send_forever, name="hiqc-metric-writer", daemon=True)
        self.thread.start()

    def __enter__(self) -> "MetricWriter":
        return self

    def __exit__(self, error_type, error, traceback) -> None:
        try:
            self.close()
        except Exception:
            if error is None:
                raise
            # else the trial's own error is the one to report, and its runs were failed with it

    def put(self, run_id: str, metrics: list[Any]) -> None:
        """Hand over one step's points of a run; returns at once unless the queue is full."""
        with self.changed:
            self.raise_error()
            while self.queued + len(metrics) > self.capacity and self.queued:
                self.changed.wait()
                self.raise_error()
            self.pending.append((run_id, metrics))
            self.queued += len(metrics)
            self.handed += 1
            self.changed.notify_all()

    def mark(self) -> int:
        """The mark of the steps handed over so far, for `stored_through`."""
        with self.changed:
            return self.handed

    def stored_through(self, mark: int) -> bool:
        """Whether every step handed over up to `mark` is stored (raises the writer's error, if any)."""
        with self.changed:
            self.raise_error()
            return self.stored_to >= mark

    def flush(self) -> None:
        """Wait until every step handed over before this call is stored (or the writer gave up)."""
        with self.changed:
            target = self.handed
            while self.stored_to < target:
                self.raise_error()
                self.changed.wait()
            self.raise_error()

    def close(self) -> None:
        """Flush, then stop the background thread."""
        try:
            self.flush()
        finally:
            with self.changed:
                self.closing = True
                self.changed.notify_all()
            self.thread.join()

    def raise_error(self) -> None:
        if self.error is not None:
            raise self.error

    def take_requests(self) -> list[tuple[str, list[Any]]]:
        """Everything pending (under the lock), as `log_batch` requests: each run's points in the order
        they came, in as few requests as MLflow's limit allows, a step never split across two. Once they
        are all sent, every step up to the current mark is stored."""
        by_run: dict[str, list[list[Any]]] = {}
        while self.pending:
            run_id, metrics = self.pending.popleft()
            requests = by_run.setdefault(run_id, [[]])
            if requests[-1] and len(requests[-1]) + len(metrics) > METRICS_PER_BATCH:
                requests.append([])
            requests[-1].extend(metrics)
        return [(run_id, metrics) for run_id, requests in by_run.items() for metrics in requests]

    def send_forever(self) -> None:
        while True:
            with self.changed:
                while not self.pending and not self.closing:
                    self.changed.wait()
                if not self.pending:
                    return
                requests, through = self.take_requests(), self.handed
            for run_id, metrics in requests:
                try:
                    self.client.log_batch(run_id, metrics=metrics)
                except BaseException as err:
                    with self.changed:
                        self.error = err
                        self.changed.notify_all()
                    return
                with self.changed:
                    self.queued -= len(metrics)
                    self.changed.notify_all()
            with self.changed:
                self.stored_to = through
                self.changed.notify_all()
