"""Runs a sweep takes instead of training them: a FINISHED run of the same identity
(orchestration/identity.py) in reach, copied into the sweep's experiment (docs/tracking.md, "Reuse")."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

from hiqc.environ import environment
from hiqc.errors import fail
from hiqc.schema import ANY_CODE_IDENTITY_TAG, REUSED_FROM_TAG, RUN_IDENTITY_TAG
from orchestration import cluster
from orchestration.identity import Identity
from orchestration.status import QUICK_REQUESTS
from orchestration.storage import StoreLocation
from orchestration.sweep import Sweep
from orchestration.sweep_files import MLFLOW_DIR
from orchestration.tracking import RUNS_PAGE_SIZE, client_for, one_line, redact_uri

# Experiments one search asks for at once (MLflow's SQL stores put them in one IN clause).
EXPERIMENTS_PER_SEARCH = 100


def check_identities(sweep: Sweep, recorded: dict[str, Any], identities: dict[str, Identity]) -> None:
    """Before any trial starts: each run already recorded under its key (`recorded`, by run key) computes
    what the spec asks for now, else one line. A run recorded before identities existed has none to
    compare, and resumes under its key as it did."""
    for run in sweep.runs:
        found = recorded.get(run.key)
        tag, value = identities[run.key].under(sweep.spec.reuse)
        if found is not None and found.data.tags.get(tag, value) != value:
            fail(
                f"run {run.name}: its MLflow run {found.info.run_id} computed something else ({tag} differs: the "
                f"hiqc/ source, a registry default or the dataset changed since); give the spec another name"
                + ("" if sweep.spec.reuse == "any-code" else ", or set reuse: any-code if only the source changed")
            )


@dataclasses.dataclass(frozen=True)
class Source:
    """A FINISHED run that a sweep may take: where it is tracked and the run as searched."""

    uri: str
    run: Any

    @property
    def label(self) -> str:
        return f"experiment {self.run.info.experiment_id}, run {self.run.info.run_id}"


def stores_in_reach(sweep: Sweep, tracking_uri: str | None) -> list[str]:
    """Where a sweep looks for runs to take: its tracking server, or (with the embedded default) the SQLite
    file of every sweep under its storage root, its own included."""
    if tracking_uri:
        return [tracking_uri]
    root = sweep.directory.parent
    if isinstance(root, StoreLocation):  # such a sweep tracks to a server
        return []
    return [f"sqlite:///{path}" for path in sorted(root.glob(f"*/{MLFLOW_DIR}/{cluster.EMBEDDED_DATABASE}"))]


def finished_runs(uri: str) -> Iterator[Any]:
    """Every FINISHED run of every active experiment at `uri`, page by page."""
    client = client_for(uri)
    experiments = [experiment.experiment_id for experiment in client.search_experiments()]
    for start in range(0, len(experiments), EXPERIMENTS_PER_SEARCH):
        token = None
        while True:
            page = client.search_runs(
                experiments[start : start + EXPERIMENTS_PER_SEARCH],
                filter_string="attributes.status = 'FINISHED'",
                max_results=RUNS_PAGE_SIZE,
                page_token=token,
            )
            yield from page
            token = page.token
            if not token:
                break


def runs_in_reach(stores: list[str]) -> list[Source]:
    """The FINISHED runs of `stores`, runs trained before copies of them; one line if a store cannot be
    read (before any trial starts)."""
    found = []
    for uri in stores:
        try:
            with environment(QUICK_REQUESTS):
                found.extend(Source(uri, run) for run in finished_runs(uri))
        except Exception as err:  # whatever the store's driver raises, said in one line
            fail(
                f"reuse: the tracking store {redact_uri(uri)} cannot be read while looking for runs to reuse "
                f"({one_line(str(err).splitlines()[0] if str(err) else type(err).__name__)}); set reuse: never "
                f"to train every run"
            )
    return sorted(found, key=lambda source: REUSED_FROM_TAG in source.run.data.tags)


def sources_by_identity(sources: list[Source]) -> dict[tuple[str, str], Source]:
    """The first source of each (identity tag, value)."""
    by_identity: dict[tuple[str, str], Source] = {}
    for source in sources:
        for tag in (RUN_IDENTITY_TAG, ANY_CODE_IDENTITY_TAG):
            if tag in source.run.data.tags:
                by_identity.setdefault((tag, source.run.data.tags[tag]), source)
    return by_identity
