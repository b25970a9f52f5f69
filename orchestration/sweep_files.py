"""The sweep directory (`<storage>/<name>/`, a directory or an object-store prefix), its files, and
where the sweep's runs are tracked. It holds:

- `spec.yaml`: the spec as written; `resume` and `rerun-failed` read it back;
- `sweep.json`: the experiment and where it is tracked (a tracking URI without its credentials, or
  null for the embedded server, with the address of the embedded server last started);
- `job.json`: a submitted sweep's Ray Job id and dashboard address;
- `driver.lock`: locked by the driver running the sweep (its pid inside); for an object store, on the
  driver's machine (`~/.cache/hiqc/driver-locks/`);
- `mlflow/`: the embedded tracking server's SQLite file and artifacts (directory storage only;
  `orchestration.embedded_tracking`);
- `data/`: datasets generated offline for the sweep, and staged ones, with their checksums;
- `tune/`: the Ray Tune experiment (its state and the trials' checkpoints);
- `results-cache/`: the metric histories the dashboards have read (`dashboards.history_cache`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from hiqc.errors import fail
from orchestration.embedded_tracking import EmbeddedTracking
from orchestration.object_store import StoreLocation
from orchestration.storage import storage_for
from orchestration.sweep import Sweep, parse_spec
from orchestration.tracking import check_tracking_server

TUNE_DIR = "tune"
SPEC_FILE = "spec.yaml"
RECORD_FILE = "sweep.json"
JOB_FILE = "job.json"
LOCK_FILE = "driver.lock"
RESULTS_CACHE_DIR = "results-cache"

T = TypeVar("T")


def find_sweep(name: str, storage: str) -> Sweep:
    """The sweep `name` found again under `storage` (a directory or an object-store URI), from the spec
    saved when it first ran."""
    found_in = storage_for(storage)
    found_in.check_readable()
    root = found_in.root
    spec_file = root / name / SPEC_FILE
    if not spec_file.is_file():
        fail(
            f"no sweep named {name!r} in {root} (no {SPEC_FILE} in {root / name}); "
            f"pass --storage if the spec set another storage"
        )
    return parse_spec(spec_file.read_text(encoding="utf-8"), str(spec_file), storage=root)


def read_json(path: Path | StoreLocation) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def write_json(sweep: Sweep, name: str, data: dict) -> None:
    """The sweep's file `name`, holding `data` as JSON."""
    sweep.storage.write_text(sweep.directory / name, json.dumps(data, indent=2, sort_keys=True) + "\n")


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


def embedded_tracking_of(sweep: Sweep) -> EmbeddedTracking | None:
    """The sweep's embedded tracking, with the server its record says was last started; None in storage
    whose sweeps track to a server."""
    return sweep.storage.embedded_tracking(
        sweep.directory, read_json(sweep.directory / RECORD_FILE).get("embedded_server")
    )


def read_runs(sweep: Sweep, given: str | None, read: Callable[[str | None], T]) -> tuple[str | None, T]:
    """`read(uri)` where the sweep's runs are, and that URI: its tracking server (once it answers), else
    its embedded tracking (`EmbeddedTracking.read`: through the server while one answers, else from the
    SQLite file); `read(None)` when no run can have been recorded yet."""
    if (uri := answering_tracking_uri_of(sweep, given)) is not None:
        return uri, read(uri)
    if (embedded := embedded_tracking_of(sweep)) is None:
        return None, read(None)
    return embedded.read(read)
