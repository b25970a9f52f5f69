"""Read one sweep's runs from MLflow, exactly as docs/tracking.md says the sweep layer writes them.

Everything else in `dashboards` works on the :class:`SweepRuns` returned by :func:`load_runs`, so
this is the only module that talks to MLflow. Runs are read with paged `search_runs`, which also gives
each metric's last step (where a run's last step was needs no history); metric histories are read only
for FINISHED runs (the only ones that enter a table), only for the five per-task evaluation metrics, and
only where the results cache (`dashboards.history_cache`) lacks them at the run's last steps. An SQLite
store gets its planner statistics first (`orchestration.store_reads`), so each history read uses the
per-run index.
"""

from __future__ import annotations

import json
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

from dashboards.history_cache import History, HistoryCache, default_cache_dir
from dashboards.pictures import load_pictures
from hiqc.errors import fail
from hiqc.schema import (
    ANY_CODE_IDENTITY_TAG,
    DEFAULT_VARIANT,
    ENV_TAG,
    EVAL_TASK_METRICS,
    FAILURE_TAG,
    GIT_COMMIT_TAG,
    IDENTITY_TAGS,
    METHOD_TAG,
    SEED_TAG,
    SPEC_ARTIFACT,
    SWEEP_TAG,
    VARIANT_TAG,
    VERSIONS_TAG,
    axes_of_tags,
)
from orchestration.embedded_tracking import EmbeddedTracking, run_artifact
from orchestration.store_reads import give_planner_statistics, last_points, searched_runs, sqlite_database_path

# Histories are one request each; a few in flight hide a remote server's latency.
HISTORY_FETCH_THREADS = 8


@dataclass(frozen=True)
class RunRecord:
    """The dashboards' record of one run (method, env, seed, overrides) of a sweep: one MLflow run."""

    run_id: str
    name: str
    status: str  # MLflow's: RUNNING, SCHEDULED, FINISHED, FAILED, KILLED
    sweep: str
    method: str
    env: str
    seed: int
    variant: str
    axes: dict[str, str]  # grid-axis key -> value, from the `hiqc.axis.<key>` tags
    git_commit: str | None
    versions: dict[str, str]  # package -> version, from the `hiqc.versions` tag
    failure: str | None
    last_steps: dict[str, int]  # every logged metric -> the last step it was logged at
    params: dict[str, str] = field(default_factory=dict)  # the resolved config, as logged
    # What the run computes apart from the code version (the `hiqc.identity_any_code` tag); None for a
    # run recorded before runs carried identities.
    identity: str | None = None
    # (step, value) pairs sorted by step, for FINISHED runs only: the EVAL_TASK_METRICS.
    histories: dict[str, History] = field(default_factory=dict)

    @property
    def logged_metrics(self) -> frozenset[str]:
        return frozenset(self.last_steps)


@dataclass(frozen=True)
class SweepRuns:
    """Every run of one experiment (optionally restricted to one sweep), with the sweep's specs."""

    experiment_name: str
    experiment_id: str
    tracking_uri: str
    sweep_filter: str | None
    runs: tuple[RunRecord, ...]
    untagged_run_ids: tuple[str, ...]  # runs without the hiqc.method/env/seed tags: counted, not used
    specs: dict[str, str]  # sweep name -> its spec.yaml, as logged by one of its runs
    spec_problems: dict[str, str] = field(default_factory=dict)  # sweep name -> why its spec could not be read
    # run id -> task -> PNG: the pictures of the final evaluation of seed 0 of each maze cell (dashboards.pictures)
    pictures: dict[str, dict[int, bytes]] = field(default_factory=dict)


def load_runs(
    experiment: str,
    tracking_uri: str | None = None,
    sweep: str | None = None,
    cache_dir: Path | None = None,
    embedded: EmbeddedTracking | None = None,
) -> SweepRuns:
    """Read every active run of `experiment` (only those tagged `hiqc.sweep` = `sweep` if given), its
    histories through the results cache in `cache_dir` (default: `history_cache.default_cache_dir`), from
    `tracking_uri`, or from a sweep's `embedded` tracking: through its server while one answers, else from
    its SQLite file (`EmbeddedTracking.read`).

    Raises HiqcError, with one line, when the store cannot be reached, the experiment does not exist or
    has no runs, or two runs claim the same method, env, seed and variant.
    """
    uri = None if embedded else tracking_uri or _default_tracking_uri()
    if uri is not None:
        _check_reachable(uri)
    from mlflow.exceptions import MlflowException  # after the check: importing MLflow takes seconds
    from sqlalchemy.exc import SQLAlchemyError

    try:
        if embedded is not None:
            return embedded.read(lambda read_uri: _read_runs(experiment, read_uri, sweep, cache_dir))[1]
        return _read_runs(experiment, uri, sweep, cache_dir)
    except (MlflowException, SQLAlchemyError) as err:
        fail(f"MLflow at {uri or embedded.file_uri} failed: {_first_sentence(str(err))}")


def _read_runs(experiment: str, uri: str, sweep: str | None, cache_dir: Path | None) -> SweepRuns:
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        fail(f"no MLflow experiment named {experiment!r} at {uri}")
    if sweep and "'" in sweep:
        fail(f"sweep name {sweep!r} contains a quote, which an MLflow filter cannot hold")
    search = searched_runs(
        client,
        [found.experiment_id],
        filter_string=f"tags.`{SWEEP_TAG}` = '{sweep}'" if sweep else "",
        order_by=["attributes.start_time ASC"],
    )
    records, untagged = _parse_runs(list(search))
    if not records:
        where = f"experiment {experiment!r}" + (f" for sweep {sweep!r}" if sweep else "")
        fail(f"no hiqc runs in {where} at {uri}")
    _check_one_run_each(records)
    cache_dir = cache_dir or default_cache_dir(uri, experiment)
    cache = HistoryCache(cache_dir)
    records = _with_histories(client, records, cache)
    cache.save()
    specs, spec_problems = _load_specs(client, records, uri)
    pictures = load_pictures(client, uri, records, cache_dir)
    return SweepRuns(
        experiment_name=experiment,
        experiment_id=found.experiment_id,
        tracking_uri=uri,
        sweep_filter=sweep,
        runs=tuple(records),
        untagged_run_ids=tuple(untagged),
        specs=specs,
        spec_problems=spec_problems,
        pictures=pictures,
    )


def _default_tracking_uri() -> str:
    import mlflow

    return mlflow.get_tracking_uri()


def _check_reachable(uri: str) -> None:
    """Fail fast, in one line, where MLflow would retry for minutes or silently create a new store."""
    from orchestration.tracking import check_tracking_server

    database = sqlite_database_path(uri)
    if database is not None and not database.is_file():
        fail(f"no MLflow database at {database} (tracking URI {uri})")  # MLflow would create an empty one
    if database is not None:
        give_planner_statistics(database)
    check_tracking_server(uri, "tracking URI")


def _parse_runs(raw_runs: list) -> tuple[list[RunRecord], list[str]]:
    records, untagged = [], []
    for run in raw_runs:
        tags = run.data.tags
        if not all(key in tags for key in IDENTITY_TAGS):
            untagged.append(run.info.run_id)
            continue
        try:
            seed = int(tags[SEED_TAG])
        except ValueError:
            fail(f"run {run.info.run_id} has a non-integer {SEED_TAG} tag {tags[SEED_TAG]!r}")
        records.append(
            RunRecord(
                run_id=run.info.run_id,
                name=run.info.run_name or run.info.run_id,
                status=run.info.status,
                sweep=tags.get(SWEEP_TAG, ""),
                method=tags[METHOD_TAG],
                env=tags[ENV_TAG],
                seed=seed,
                variant=tags.get(VARIANT_TAG, DEFAULT_VARIANT),
                axes=axes_of_tags(tags),
                git_commit=tags.get(GIT_COMMIT_TAG),
                versions=_parse_versions(tags.get(VERSIONS_TAG)),
                failure=tags.get(FAILURE_TAG),
                last_steps={key: step for key, (step, _, _) in last_points(run).items()},
                params=dict(run.data.params),
                identity=tags.get(ANY_CODE_IDENTITY_TAG),
            )
        )
    return records, untagged


def _parse_versions(raw: str | None) -> dict[str, str]:
    if not raw:
        return {}
    try:
        versions = json.loads(raw)
    except json.JSONDecodeError:
        return {f"(unparsable {VERSIONS_TAG} tag)": raw}
    return {str(name): str(version) for name, version in sorted(versions.items())}


def _check_one_run_each(records: list[RunRecord]) -> None:
    seen: dict[tuple, RunRecord] = {}
    for record in records:
        key = (record.method, record.env, record.seed, record.variant)
        if key in seen:
            other = seen[key]
            fail(
                f"runs {other.run_id} (sweep {other.sweep!r}) and {record.run_id} (sweep {record.sweep!r}) "
                f"are both {record.name}; one run per method, env, seed and variant is expected (pick one sweep with "
                f"--sweep)"
            )
        seen[key] = record


def _with_histories(client, records: list[RunRecord], cache: HistoryCache) -> list[RunRecord]:
    histories: dict[str, dict[str, History]] = {}
    wanted: list[tuple[RunRecord, str]] = []
    for record in records:
        if record.status != "FINISHED":
            continue
        last_steps = {key: record.last_steps[key] for key in EVAL_TASK_METRICS if key in record.last_steps}
        cached = cache.get(record.run_id, last_steps)
        if cached is not None:
            histories[record.run_id] = cached
        else:
            wanted += [(record, key) for key in last_steps]

    def fetch(item: tuple[RunRecord, str]) -> History:
        record, key = item
        points = client.get_metric_history(record.run_id, key)
        return tuple(sorted((int(point.step), float(point.value)) for point in points))

    with ThreadPoolExecutor(max_workers=HISTORY_FETCH_THREADS) as pool:
        fetched = list(pool.map(fetch, wanted))
    read: dict[str, dict[str, History]] = {}
    for (record, key), history in zip(wanted, fetched):
        read.setdefault(record.run_id, {})[key] = history
    for run_id, run_histories in read.items():
        if all(run_histories.values()):
            cache.put(run_id, run_histories)
        histories[run_id] = run_histories
    return [replace(record, histories=histories.get(record.run_id, {})) for record in records]


def _load_specs(client, records: list[RunRecord], uri: str) -> tuple[dict[str, str], dict[str, str]]:
    """One spec per sweep (every run of a sweep logs the same spec.yaml), and why any could not be read.

    A missing spec does not stop the report: it is provenance, shown as missing. With a server that
    proxies artifacts (`mlflow-artifacts:` URIs), the spec is read through that server, or, when the
    store is read straight from its SQLite file, from the server's artifact directory beside the file
    (the layout of a sweep's embedded server).
    """
    from mlflow.exceptions import MlflowException

    first_run_of_sweep: dict[str, RunRecord] = {}
    for record in records:
        first_run_of_sweep.setdefault(record.sweep, record)
    specs, problems = {}, {}
    with tempfile.TemporaryDirectory(prefix="hiqc-spec-") as tmp:
        for sweep_name, record in sorted(first_run_of_sweep.items()):
            try:
                local = run_artifact(client, uri, record.run_id, SPEC_ARTIFACT, Path(tmp))
                text = None if local is None else local.read_text(encoding="utf-8")
            except (MlflowException, OSError) as err:
                text, why = None, _first_sentence(str(err))
            else:
                why = "the run has none"
            if text is None:
                problems[sweep_name] = f"{SPEC_ARTIFACT} of run {record.run_id} could not be read: {why}"
            else:
                specs[sweep_name] = text
    return specs, problems


def _first_sentence(text: str) -> str:
    """MLflow's and SQLAlchemy's messages run over many lines; the first sentence says what went wrong."""
    line = text.strip().splitlines()[0] if text.strip() else "unknown error"
    return line.split(". ")[0][:300]
