"""The sweep directory (`<storage>/<name>/`, a directory or an object-store prefix), its files, and
where the sweep's runs are tracked. It holds:

- `spec.yaml`: the spec as written; `resume` and `rerun-failed` read it back;
- `sweep.json`: the experiment and where it is tracked (a tracking URI without its credentials, or
  null for the embedded server, with the address of the embedded server last started);
- `job.json`: a submitted sweep's Ray Job id and dashboard address;
- `driver.lock`: locked by the driver running the sweep (its pid inside); for an object store, on the
  driver's machine (`~/.cache/hiqc/driver-locks/`);
- `mlflow/`: the embedded tracking server's SQLite file and artifacts (directory storage only);
- `data/`: datasets generated offline for the sweep, and staged ones, with their checksums;
- `tune/`: the Ray Tune experiment (its state and the trials' checkpoints);
- `results-cache/`: the metric histories the dashboards have read (`dashboards.history_cache`).
"""

from __future__ import annotations

import json
from pathlib import Path

from hiqc.errors import fail
from orchestration import cluster
from orchestration.storage import StoreLocation, check_reachable, storage_root, write_text_atomically
from orchestration.store_reads import give_planner_statistics
from orchestration.sweep import Sweep, parse_spec
from orchestration.tracking import check_tracking_server

TUNE_DIR = "tune"
MLFLOW_DIR = "mlflow"
SPEC_FILE = "spec.yaml"
RECORD_FILE = "sweep.json"
JOB_FILE = "job.json"
LOCK_FILE = "driver.lock"
RESULTS_CACHE_DIR = "results-cache"


def find_sweep(name: str, storage: str) -> Sweep:
    """The sweep `name` found again under `storage` (a directory or an object-store URI), from the spec
    saved when it first ran."""
    root = storage_root(storage)
    if isinstance(root, StoreLocation):
        check_reachable(root, write=False)
    spec_file = root / name / SPEC_FILE
    if not spec_file.is_file():
        fail(
            f"no sweep named {name!r} in {root} (no {SPEC_FILE} in {root / name}); "
            f"pass --storage if the spec set another storage"
        )
    return parse_spec(spec_file.read_text(encoding="utf-8"), str(spec_file), storage=root)


def read_json(path: Path | StoreLocation) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def write_json(path: Path | StoreLocation, data: dict) -> None:
    write_text_atomically(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def tracking_uri_and_source(sweep: Sweep, given: str | None) -> tuple[str | None, str]:
    """The tracking server the sweep reports to, and where that is said: --tracking-uri, else the one it
    used before (its record), else the spec's; (None, "") for the embedded server."""
    record = sweep.directory / RECORD_FILE
    candidates = (
        (given, "--tracking-uri"),
        (read_json(record).get("tracking_uri"), f"tracking_uri in {record}"),
        (sweep.spec.mlflow.tracking_uri, "mlflow.tracking_uri"),
    )
    return next(((uri, source) for uri, source in candidates if uri), (None, ""))


def tracking_uri_of(sweep: Sweep, given: str | None) -> str | None:
    """The tracking server the sweep reports to (see `tracking_uri_and_source`); None for the embedded server."""
    return tracking_uri_and_source(sweep, given)[0]


def answering_tracking_uri_of(sweep: Sweep, given: str | None) -> str | None:
    """`tracking_uri_of`, once its server has answered: the check of a command that is about to use it,
    one line naming where the URI came from if it does not answer."""
    uri, source = tracking_uri_and_source(sweep, given)
    if uri:
        check_tracking_server(uri, source)
    return uri


def status_store_uri(sweep: Sweep, given: str | None) -> str | None:
    """Where to read the sweep's runs from: its tracking server (once it answers), else its embedded store
    (see `embedded_read_uri`). None when no run can have been recorded yet."""
    return answering_tracking_uri_of(sweep, given) or embedded_read_uri(sweep)


def embedded_read_uri(sweep: Sweep) -> str | None:
    """Where to read an embedded store: its server while one runs (the SQLite file has one writer, which
    may be creating its tables), else the SQLite file itself. Either way the file gets its planner's
    statistics first, so that reading each run's history costs the same however many runs it holds."""
    database = sweep.directory / MLFLOW_DIR / cluster.EMBEDDED_DATABASE
    if isinstance(database, Path) and database.is_file():
        give_planner_statistics(database)
    embedded = read_json(sweep.directory / RECORD_FILE).get("embedded_server")
    if embedded and cluster.server_answers(embedded):
        return embedded
    return embedded_store_uri(sweep)


def embedded_store_uri(sweep: Sweep) -> str | None:
    """The embedded store's SQLite file, None before a driver created it."""
    database = sweep.directory / MLFLOW_DIR / cluster.EMBEDDED_DATABASE
    return f"sqlite:///{database}" if database.is_file() else None
