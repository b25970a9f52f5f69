"""Runs a sweep takes instead of training them: a FINISHED run of the same identity
(orchestration/identity.py) in reach, copied into the sweep's experiment; and the runs an extended
sweep leaves (docs/tracking.md, "Reuse, and a sweep that grows")."""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hiqc.environ import environment
from hiqc.errors import fail
from hiqc.schema import (
    ANY_CODE_IDENTITY_TAG,
    ATTEMPTS_TAG,
    CONFIG_ARTIFACT,
    DEVICE_TAG,
    GIT_COMMIT_TAG,
    LEFT_SWEEP_TAG,
    PATHS_ARTIFACT,
    REUSED_FROM_TAG,
    RUN_IDENTITY_TAG,
    SOURCE_GIT_COMMIT_TAG,
    SPEC_ARTIFACT,
    SWEEP_TAG,
    VERSIONS_TAG,
    run_key_of,
)
from orchestration.embedded_tracking import QUICK_REQUESTS, run_artifact
from orchestration.identity import Identity
from orchestration.store_reads import searched_runs
from orchestration.sweep import RunSpec, Sweep
from orchestration.tracking import (
    PARAMS_PER_BATCH,
    client_for,
    is_unfinished_copy,
    one_line,
    redact_uri,
    run_tags,
    sweep_runs,
)

# Experiments one search asks for at once (MLflow's SQL stores put them in one IN clause).
EXPERIMENTS_PER_SEARCH = 100
# MLflow takes at most this many metric points in one log_batch request.
METRICS_PER_BATCH = 1000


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
    file of every sweep under its storage, its own included."""
    if tracking_uri:
        return [tracking_uri]
    return [tracking.file_uri for tracking in sweep.storage.embedded_stores()]


def finished_runs(uri: str) -> Iterator[Any]:
    """Every FINISHED run of every active experiment at `uri`, page by page."""
    client = client_for(uri)
    experiments = [experiment.experiment_id for experiment in client.search_experiments()]
    for start in range(0, len(experiments), EXPERIMENTS_PER_SEARCH):
        yield from searched_runs(
            client, experiments[start : start + EXPERIMENTS_PER_SEARCH], filter_string="attributes.status = 'FINISHED'"
        )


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


# Tags a copy keeps from its source: what computed it, not the sweep that takes it.
PROVENANCE_TAGS = (
    RUN_IDENTITY_TAG,
    ANY_CODE_IDENTITY_TAG,
    GIT_COMMIT_TAG,
    SOURCE_GIT_COMMIT_TAG,
    VERSIONS_TAG,
    DEVICE_TAG,
    ATTEMPTS_TAG,
)


def copy_run(source: Source, client, experiment_id: str, run: RunSpec, spec_text: str, commit: str) -> str:
    """Copy `source` into the sweep's experiment as `run`'s MLflow run: its params, every metric's history,
    its dataset input and its episodes' pictures, with the tag naming it; returns the copy's run id. The
    source is only read. The copy is marked FINISHED last, so one cut short never reads as finished (its
    trial deletes it and trains the run instead: orchestration.tracking.the_run)."""
    from mlflow.entities import DatasetInput, Metric, Param

    reader = client_for(source.uri)
    original = reader.get_run(source.run.info.run_id)
    tags = {
        **run_tags(run, commit),
        **{tag: original.data.tags[tag] for tag in PROVENANCE_TAGS if tag in original.data.tags},
        REUSED_FROM_TAG: json.dumps(
            {
                "store": redact_uri(source.uri),
                "experiment_id": original.info.experiment_id,
                "run_id": original.info.run_id,
            },
            sort_keys=True,
        ),
    }
    copy = client.create_run(experiment_id, start_time=original.info.start_time, tags=tags, run_name=run.name)
    run_id = copy.info.run_id
    params = [Param(key, value) for key, value in sorted(original.data.params.items())]
    for start in range(0, len(params), PARAMS_PER_BATCH):
        client.log_batch(run_id, params=params[start : start + PARAMS_PER_BATCH])
    for key in sorted(original.data.metrics):
        history = [
            Metric(key, m.value, m.timestamp, m.step) for m in reader.get_metric_history(original.info.run_id, key)
        ]
        for start in range(0, len(history), METRICS_PER_BATCH):
            client.log_batch(run_id, metrics=history[start : start + METRICS_PER_BATCH])
    inputs = original.inputs.dataset_inputs if original.inputs else []
    if inputs:
        client.log_inputs(run_id, datasets=[DatasetInput(item.dataset, item.tags) for item in inputs])
    client.log_text(run_id, json.dumps(run.config, indent=2, sort_keys=True), CONFIG_ARTIFACT)
    client.log_text(run_id, spec_text, SPEC_ARTIFACT)
    with tempfile.TemporaryDirectory(prefix="hiqc-reuse-") as tmp:
        pictures = run_artifact(reader, source.uri, original.info.run_id, PATHS_ARTIFACT, Path(tmp))
        if pictures is not None:
            client.log_artifacts(run_id, str(pictures), PATHS_ARTIFACT)
    client.set_terminated(run_id, "FINISHED", end_time=original.info.end_time)
    return run_id


def runs_by_key(client, experiment_id: str) -> dict[str, list]:
    """The active MLflow runs of the experiment by run key, each key's oldest first (ties by run id), as
    `runs_of_key` gives them, in one paged search instead of one search per run."""
    runs = {}
    for run in searched_runs(client, [experiment_id]):
        runs.setdefault(run_key_of(run.data.tags), []).append(run)
    return {key: sorted(found, key=lambda run: (run.info.start_time, run.info.run_id)) for key, found in runs.items()}


def take_finished(
    sweep: Sweep,
    client,
    experiment_id: str,
    identities: dict[str, Identity],
    stores: list[str],
    spec_text: str,
    commit: str,
) -> int:
    """Copy into the sweep's experiment, instead of training it, each run that has no MLflow run of its
    own yet (or only a copy cut short) and whose identity has a FINISHED run in `stores`. Prints a
    `reused` event per copy; a copy that cannot be completed is said in one line and its run trains.
    Returns how many were copied."""
    from orchestration.events import event_line

    if sweep.spec.reuse == "never":
        return 0
    by_key = runs_by_key(client, experiment_id)
    recorded = {run.key: by_key.get(run.key, []) for run in sweep.runs}
    wanted = [run for run in sweep.runs if all(is_unfinished_copy(found) for found in recorded[run.key])]
    if not wanted:
        return 0
    sources = sources_by_identity(runs_in_reach(stores))
    copied = 0
    for run in wanted:
        source = sources.get(identities[run.key].under(sweep.spec.reuse))
        if source is None:
            continue
        try:
            for cut_short in recorded[run.key]:
                client.delete_run(cut_short.info.run_id)
            copy_run(source, client, experiment_id, run, spec_text, commit)
        except Exception as err:  # the store or server went away: the run trains instead
            print(event_line(run.name, "not reused", f"{one_line(str(err))}; it trains instead"), flush=True)
            continue
        copied += 1
        print(event_line(run.name, "reused", f"{source.label} ({redact_uri(source.uri)})"), flush=True)
    return copied


def follow_the_spec(sweep: Sweep, client, experiment_id: str) -> None:
    """An extended sweep's runs are those of its spec now: a run it no longer asks for leaves the sweep
    (its `hiqc.sweep` tag becomes `hiqc.left_sweep`), and one that left comes back when asked for again."""
    keys = {run.key for run in sweep.runs}
    for key, found in sweep_runs(client, experiment_id, sweep.name).items():
        if key not in keys:
            client.set_tag(found.info.run_id, LEFT_SWEEP_TAG, sweep.name)
            client.delete_tag(found.info.run_id, SWEEP_TAG)
    by_key = runs_by_key(client, experiment_id)
    for key in keys:
        for found in by_key.get(key, []):
            if found.data.tags.get(LEFT_SWEEP_TAG) == sweep.name:
                client.set_tag(found.info.run_id, SWEEP_TAG, sweep.name)
                client.delete_tag(found.info.run_id, LEFT_SWEEP_TAG)
