"""Reading a tracking store in time linear in its runs: its runs searched page by page, statistics for
SQLite's query planner, and the last point of each metric as `search_runs` returns it, for the reads
that need no whole history.

MLflow's metric-history query filters on the run and the key and sorts by timestamp, step and value.
Without statistics, SQLite answers it from the metrics table's primary key (key first), which reads
every run's points of that key, so a read of each run's history costs the square of the runs. With
statistics (`ANALYZE`) it uses the per-run index instead. Statistics are taken on a bounded sample of
each index (`PRAGMA analysis_limit`): enough to show the per-run index is selective, at a cost that does
not grow with the store (bench/store_reads.py measures both).
"""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlparse

RUNS_PAGE_SIZE = 1000
# Rows of each index sampled for the statistics.
ANALYSIS_ROWS = 1000
# How long to wait for the store's writer (an embedded server logging) before going on without statistics.
WRITER_WAIT_S = 2.0


def searched_runs(client, experiment_ids: list[str], **search) -> Iterator:
    """Every run `client.search_runs(experiment_ids, **search)` finds (a filter, an order, a view), page by
    page."""
    token = None
    while True:
        page = client.search_runs(experiment_ids, max_results=RUNS_PAGE_SIZE, page_token=token, **search)
        yield from page
        token = page.token
        if not token:
            return


def give_planner_statistics(database: Path) -> bool:
    """Take the planner's statistics of an SQLite tracking store; whether it could. A file this process
    may not write, or whose writer holds it past WRITER_WAIT_S, keeps the statistics it had: its reads
    are slower, never wrong."""
    try:
        with contextlib.closing(sqlite3.connect(database, timeout=WRITER_WAIT_S)) as connection:
            connection.execute(f"PRAGMA analysis_limit={ANALYSIS_ROWS}")
            connection.execute("ANALYZE")
            connection.commit()
    except sqlite3.Error:
        return False
    return True


def last_points(run) -> dict[str, tuple[int, float, int]]:
    """Each metric's last point in an MLflow run from `search_runs` or `get_run`: key -> (step, value,
    timestamp in ms), the point with the highest step (then timestamp), as MLflow keeps it for the run."""
    from mlflow.entities import Metric

    points = (Metric.from_proto(proto) for proto in run.data.to_proto().metrics)
    return {point.key: (int(point.step), float(point.value), int(point.timestamp)) for point in points}


def sqlite_database_path(uri: str) -> Path | None:
    """The file of a `sqlite:///relative.db` or `sqlite:////absolute.db` URI; None for other stores."""
    parsed = urlparse(uri)
    if parsed.scheme != "sqlite" or parsed.path in ("", "/", "/:memory:"):
        return None
    return Path(parsed.path[1:])
