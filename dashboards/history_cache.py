"""The metric histories the dashboards have read, kept on disk so that a report of an unchanged sweep
reads none again (MLflow has no batch history API: one request per run and metric).

One JSON file per sweep: under the sweep's directory for a sweep found by name, else under
$HIQC_RESULTS_CACHE (default ~/.cache/hiqc/results) in a folder named after the tracking URI and the
experiment; `HIQC_RESULTS_CACHE=off` turns the cache off for those. An entry is keyed by the run id and
the last step of each metric it holds, as `search_runs` returns them: a run that logged more since is
read again. The file is written whole and renamed into place; a file that does not parse as this format
is ignored and rewritten, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

from orchestration.storage import write_text_atomically
from orchestration.tracking import without_credentials

CACHE_FILE = "histories.json"
CACHE_FORMAT = 1
DEFAULT_RESULTS_CACHE = "~/.cache/hiqc/results"
CACHE_OFF = ("", "off", "0", "false", "none")

History = tuple[tuple[int, float], ...]


def default_cache_dir(tracking_uri: str, experiment: str) -> Path | None:
    """The cache folder of runs read straight from a tracking store; None when the cache is off."""
    root = os.environ.get("HIQC_RESULTS_CACHE", DEFAULT_RESULTS_CACHE)
    if root.strip().lower() in CACHE_OFF:
        return None
    digest = hashlib.sha256(f"{without_credentials(tracking_uri)}\n{experiment}".encode()).hexdigest()[:16]
    return Path(root).expanduser() / digest


class HistoryCache:
    """The cached histories of one sweep: `get` what is still valid, `put` what was read, then `save`."""

    def __init__(self, directory: Path | None):
        self.path = None if directory is None else Path(directory) / CACHE_FILE
        self.entries = self._read()
        self.changed = False

    def get(self, run_id: str, last_steps: dict[str, int]) -> dict[str, History] | None:
        """The run's histories of exactly the metrics of `last_steps` (key -> its last step), if cached
        at those last steps."""
        entry = self.entries.get(run_id)
        if entry is None or entry["last_steps"] != last_steps:
            return None
        return entry["histories"]

    def put(self, run_id: str, histories: dict[str, History]) -> None:
        """Keep a run's histories (each sorted by step, none empty), keyed by their own last steps: a
        point logged after `search_runs` answered is in the history, and the next search will say so."""
        last_steps = {key: points[-1][0] for key, points in histories.items()}
        self.entries[run_id] = {"last_steps": last_steps, "histories": histories}
        self.changed = True

    def save(self) -> None:
        """Write the cache if anything was put; a folder that cannot be written leaves no cache."""
        if self.path is None or not self.changed:
            return
        document = {
            "format": CACHE_FORMAT,
            "runs": {
                run_id: {
                    "last_steps": entry["last_steps"],
                    "histories": {key: [list(point) for point in points] for key, points in entry["histories"].items()},
                }
                for run_id, entry in sorted(self.entries.items())
            },
        }
        try:
            write_text_atomically(self.path, json.dumps(document, separators=(",", ":")))
        except OSError:
            return
        self.changed = False

    def _read(self) -> dict[str, dict]:
        if self.path is None:
            return {}
        try:
            document = json.loads(self.path.read_text(encoding="utf-8"))
            return _parsed_entries(document)
        except (OSError, ValueError, TypeError, KeyError, AttributeError):
            return {}  # missing or damaged: read everything again, and the next save rewrites it


def _parsed_entries(document: dict) -> dict[str, dict]:
    """The entries of a cache document, checked point by point; raises on anything else."""
    if document["format"] != CACHE_FORMAT:
        raise ValueError("another cache format")
    entries = {}
    for run_id, entry in document["runs"].items():
        last_steps = {str(key): _integer(step) for key, step in entry["last_steps"].items()}
        histories = {
            str(key): tuple((_integer(step), _number(value)) for step, value in points)
            for key, points in entry["histories"].items()
        }
        if set(histories) != set(last_steps) or any(
            not points or points[-1][0] != last_steps[key] for key, points in histories.items()
        ):
            raise ValueError(f"entry of run {run_id} does not match its last steps")
        entries[str(run_id)] = {"last_steps": last_steps, "histories": histories}
    return entries


def _integer(value) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"not a step: {value!r}")
    return value


def _number(value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isinf(value):
        raise TypeError(f"not a metric value: {value!r}")
    return float(value)
