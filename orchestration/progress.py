"""How far a sweep has got, for `hiqc sweep status`: each running run's step, speed, ETA, last
evaluation and retries, read from its MLflow run, and the sweep's projected finish.

Runs publish their progress through what they log anyway: `perf/steps_per_second` at every log
interval (its steps and timestamps give the step reached and the wall-clock rate, evaluations
included), the last `eval/overall_success`, and the `hiqc.attempts` tag counted on every (re)start.
Whether a driver still runs the sweep is its lock in the sweep directory (or, for a submitted sweep,
its Ray Job's state): a run left RUNNING without one was interrupted.
"""

from __future__ import annotations

import dataclasses
import fcntl
import heapq
import time
from pathlib import Path

from hiqc.schema import ATTEMPTS_TAG, PROGRESS_METRIC

# The wall-clock rate is taken over this many of the last log intervals.
RATE_WINDOW = 10


@dataclasses.dataclass(frozen=True)
class Progress:
    """One running run: the step reached, its training speed and the wall-clock rate (both steps/s)."""

    step: int
    total: int
    steps_per_second: float | None
    wall_rate: float | None  # evaluations and checkpoints included
    last_logged: float  # seconds since the epoch

    def eta_seconds(self, now: float) -> float | None:
        if not self.wall_rate:
            return None
        return max(0.0, (self.total - self.step) / self.wall_rate - (now - self.last_logged))


def driver_is_running(lock: Path) -> bool:
    """Whether a driver holds the sweep's lock (it goes with the driver's process, however that ends)."""
    try:
        file = lock.open("r")
    except FileNotFoundError:
        return False
    with file:
        try:
            fcntl.flock(file, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(file, fcntl.LOCK_UN)
        return False


def run_progress(client, run, total: int) -> Progress | None:
    """The progress of a RUNNING run, None before its first log interval."""
    history = sorted(client.get_metric_history(run.info.run_id, PROGRESS_METRIC), key=lambda point: point.step)
    if not history:
        return None
    window = history[-RATE_WINDOW:]
    first, last = window[0], window[-1]
    seconds = (last.timestamp - first.timestamp) / 1000
    wall_rate = (last.step - first.step) / seconds if seconds > 0 and last.step > first.step else last.value
    return Progress(last.step, total, last.value, wall_rate, last.timestamp / 1000)


def retries(run) -> int:
    """Restarts of a run after its first attempt: Tune's retries and the sweep's resumes."""
    return int(run.data.tags.get(ATTEMPTS_TAG, "1")) - 1 if run else 0


def projected_finish(
    running: list[float | None], pending: list[int], concurrency: int | None, rates: list[float]
) -> float | None:
    """Seconds until the sweep is done: the running trials' ETAs, then the pending trials (`pending`:
    their steps) started in order on the first slot to free up, at the mean rate of the running ones.
    None without a running trial whose rate is known."""
    known = [eta for eta in running if eta is not None]
    if not known or not rates:
        return None
    rate = sum(rates) / len(rates)
    slots = known + [0.0] * max(0, (concurrency or len(running)) - len(running))
    heapq.heapify(slots)
    for steps in pending:
        heapq.heappush(slots, heapq.heappop(slots) + steps / rate)
    return max(slots)


def duration_text(seconds: float | None) -> str:
    if seconds is None:
        return ""
    minutes = round(seconds / 60)
    return f"{minutes // 60}h{minutes % 60:02d}m" if minutes >= 60 else f"{minutes}m" if minutes else "<1m"


def clock_text(seconds_from_now: float) -> str:
    return time.strftime("%H:%M", time.localtime(time.time() + seconds_from_now))
