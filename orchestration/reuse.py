"""Runs a sweep takes instead of training them: a FINISHED run of the same identity
(orchestration/identity.py) in reach, copied into the sweep's experiment (docs/tracking.md, "Reuse")."""

from __future__ import annotations

from typing import Any

from hiqc.errors import fail
from orchestration.identity import Identity
from orchestration.sweep import Sweep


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
