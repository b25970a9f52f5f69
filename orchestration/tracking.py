"""MLflow bookkeeping of a sweep, written exactly as docs/tracking.md says (the dashboards read that).

Each run (one seed of a trial) has exactly one MLflow run, found again by its run key (the `hiqc.run_key`
tag, or the name it had before): a retried or resumed run re-attaches to it (`orchestration.run_logger`
writes it while it trains). This module holds the client, the run's tags and params, how a run is found
or created, and how a sweep's runs are settled once Tune returns. The names it writes are those of
`hiqc.schema`.
"""

from __future__ import annotations

import json
import os
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from hiqc.environ import environment
from hiqc.errors import fail
from hiqc.schema import (
    ATTEMPTS_TAG,
    ERRORED_PREFIX,
    EXPERIMENT_KIND_TAG,
    FAILURE_TAG,
    MODEL_TRAINING_KIND,
    OLD_RUN_KEY_TAG,
    REUSED_FROM_TAG,
    RUN_KEY_TAG,
    SOURCE_GIT_COMMIT_TAG,
    SOURCE_TAGS,
    SWEEP_TAG,
    axis_value_label,
    hiqc_tags,
    run_key_of,
)
from orchestration.identity import Identity
from orchestration.spec import has_credentials
from orchestration.store_reads import searched_runs
from orchestration.sweep import RunSpec

VERSIONED_PACKAGES = ("jax", "flax", "optax", "ogbench", "mujoco", "ray", "mlflow", "hiqc")
# MLflow accepts at most this many params in one log_batch call.
PARAMS_PER_BATCH = 100
MAX_FAILURE_LENGTH = 500
# A tracking server a command is given is asked once before anything starts, without retries and for at
# most this long: MLflow's own settings retry a request for minutes, which suits trials logging through a
# server's hiccup, not a wrong or stopped server.
ANSWER_TIMEOUT_S = 10


def redact_uri(uri: str) -> str:
    """`uri` with any `user:password@` replaced, for printing and logging."""
    if not has_credentials(uri):
        return uri
    parts = urlsplit(uri)
    return urlunsplit(parts._replace(netloc="***@" + parts.netloc.rsplit("@", 1)[1]))


def without_credentials(uri: str) -> str:
    """`uri` with any `user:password@` removed, for recording where a sweep is tracked."""
    parts = urlsplit(uri)
    return urlunsplit(parts._replace(netloc=parts.netloc.rsplit("@", 1)[-1]))


def client_for(tracking_uri: str):
    from mlflow import MlflowClient

    # MLflow prints a "View run at <tracking URI>" line when a run ends; the URI may hold credentials.
    os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"
    return MlflowClient(tracking_uri=tracking_uri)


def check_tracking_server(uri: str, source: str) -> None:
    """Before anything starts: an http(s) tracking server at `uri` answers an MLflow request, else one line
    naming `source` (the field, option or file the URI came from) and why."""
    from mlflow.exceptions import MlflowException

    if urlsplit(uri).scheme not in ("http", "https"):
        return
    quick = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": str(ANSWER_TIMEOUT_S)}
    try:
        with environment(quick):
            client_for(uri).search_experiments(max_results=1)
    except MlflowException as err:
        fail(
            f"{source}: no MLflow tracking server answers at {redact_uri(uri)} ({unanswered_reason(err)}); start "
            f"one (`hiqc tracking serve`) or give the address of one that runs"
        )


def unanswered_reason(err: Exception) -> str:
    """Why a request got no MLflow answer: for a request that failed, the error at the root of the exception
    chain (MLflow's own message names the URL, with any credentials in it); for an answer that is not
    MLflow's, the first sentence of MLflow's message (which names the endpoint, not the server)."""
    cause = err
    while cause.__cause__ or cause.__context__:
        cause = cause.__cause__ or cause.__context__
    if cause is err:
        return str(err).strip().split(". ")[0].splitlines()[0]
    if isinstance(cause, TimeoutError):
        return f"no answer within {ANSWER_TIMEOUT_S} s"
    return getattr(cause, "strerror", None) or str(cause)


def experiment_page(server: str, experiment_id: str) -> str:
    """The MLflow UI's page of an experiment's training runs. The UI opens in its GenAI mode unless the
    address asks for the machine-learning one (its choice is then kept in the browser)."""
    return f"{server}/#/experiments/{experiment_id}?workflowType=machine_learning"


def experiment_id_for(client, name: str) -> str:
    """The id of the active experiment `name`, created when missing."""
    from mlflow.exceptions import MlflowException

    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        try:
            client.create_experiment(name, tags={EXPERIMENT_KIND_TAG: MODEL_TRAINING_KIND})
        except MlflowException:  # another driver created it in between
            pass
        experiment = client.get_experiment_by_name(name)
    if experiment.lifecycle_stage != "active":
        fail(f"MLflow experiment {name!r} is deleted; restore it in MLflow or set mlflow.experiment to another name")
    if EXPERIMENT_KIND_TAG not in experiment.tags:
        client.set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING_KIND)
    return experiment.experiment_id


def git_commit(directory: Path) -> str:
    """The commit of the code in `directory`, with `-dirty` when tracked files have changed."""

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(directory), *args], capture_output=True, text=True)

    try:
        head = git("rev-parse", "HEAD")
    except OSError:
        return "unknown"
    if head.returncode:
        return "unknown"
    dirty = git("diff-index", "--quiet", "HEAD", "--").returncode != 0
    return head.stdout.strip() + ("-dirty" if dirty else "")


def package_versions() -> dict[str, str]:
    versions = {}
    for package in VERSIONED_PACKAGES:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions


def run_tags(run: RunSpec, commit: str, identity: Identity | None = None) -> dict[str, str]:
    return {
        **(identity.tags() if identity else {}),
        **SOURCE_TAGS,
        SOURCE_GIT_COMMIT_TAG: commit.removesuffix("-dirty"),
        ATTEMPTS_TAG: "1",
        **hiqc_tags(
            sweep=run.sweep,
            method=run.method,
            env=run.env,
            seed=run.seed,
            key=run.key,
            variant=run.variant,
            overrides=run.overrides,
            axes={key: axis_value_label(value) for key, value in run.axes.items()},
            git_commit=commit,
            versions=package_versions(),
        ),
    }


def param_value(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def one_line(text: str) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= MAX_FAILURE_LENGTH else line[: MAX_FAILURE_LENGTH - 3] + "..."


def runs_of_key(client, experiment_id: str, key: str) -> list:
    """The active MLflow runs of run key `key`, oldest first (ties by run id); a run written before the
    key's tag was renamed is found under the old name."""
    runs = client.search_runs([experiment_id], filter_string=f"tags.`{RUN_KEY_TAG}` = '{key}'") or (
        client.search_runs([experiment_id], filter_string=f"tags.`{OLD_RUN_KEY_TAG}` = '{key}'")
    )
    return sorted(runs, key=lambda run: (run.info.start_time, run.info.run_id))


def the_run(client, experiment_id: str, run_spec: RunSpec, commit: str, identity: Identity | None = None):
    """The MLflow run of `run_spec`, and whether this call created it. There is only one: a create request
    sent again after its answer was lost, or two attempts of a run attaching at once, can leave a second
    run of the key. The oldest is kept, by whoever sees them, and the others, still empty, are deleted.
    A copy of a reused run that was never completed (orchestration.reuse) is deleted too: the run trains."""
    runs = runs_of_key(client, experiment_id, run_spec.key)
    for run in [run for run in runs if is_unfinished_copy(run)]:
        client.delete_run(run.info.run_id)
        runs.remove(run)
    created = not runs
    if created:
        client.create_run(experiment_id, run_name=run_spec.name, tags=run_tags(run_spec, commit, identity))
        runs = runs_of_key(client, experiment_id, run_spec.key)
    kept, *extra = runs
    for run in extra:
        client.delete_run(run.info.run_id)
    return kept, created


def is_unfinished_copy(run) -> bool:
    return REUSED_FROM_TAG in run.data.tags and run.info.status != "FINISHED"


def sweep_runs(client, experiment_id: str, sweep: str) -> dict[str, Any]:
    """Every MLflow run of `sweep`, by run key."""
    runs = {}
    search = searched_runs(
        client, [experiment_id], filter_string=f"tags.`{SWEEP_TAG}` = '{sweep}'", order_by=["attributes.start_time ASC"]
    )
    for run in search:
        runs.setdefault(run_key_of(run.data.tags), run)
    return runs


def settle_runs(client, experiment_id: str, sweep: str, errors: dict[str, str]) -> None:
    """After Tune returned, nothing of the sweep runs: a run still RUNNING was stopped (KILLED), or its
    trial errored for good (`errors`, by run key; FAILED with the reason)."""
    for key, run in sweep_runs(client, experiment_id, sweep).items():
        if run.info.status == "FINISHED":
            continue
        if key in errors:
            # The trial's own reason (a Python error it caught) is more precise than Tune's.
            if FAILURE_TAG not in run.data.tags:
                client.set_tag(run.info.run_id, FAILURE_TAG, one_line(ERRORED_PREFIX + errors[key]))
            if run.info.status != "FAILED":
                client.set_terminated(run.info.run_id, "FAILED")
        elif run.info.status == "RUNNING":
            client.set_terminated(run.info.run_id, "KILLED")
