"""The dashboards' results cache (dashboards.history_cache): a second report of an unchanged sweep reads no
metric history, a run that logged more is read again, a damaged cache file is ignored and rewritten."""

import json
import shutil
from collections import Counter

import pytest
import yaml

from dashboards import cli
from dashboards.demo import DemoSweep, write_demo_sweep
from dashboards.history_cache import CACHE_FILE
from hiqc.schema import EVAL_TASK_METRICS, PROGRESS_METRIC

SCENE = "scene-play-v0"
SWEEP = "cached"
DEMO = DemoSweep(
    experiment=SWEEP,
    methods=("gcbc", "hiqc"),
    envs=(SCENE,),
    seeds=(0, 1),
    eval_every=500_000,
    log_every=250_000,
    policy_ablation=False,
    sensitivity=False,
    running=(("gcbc", SCENE, 1),),
    failed=(),
    missing=(),
)
FINISHED_RUNS = 3


@pytest.fixture()
def history_reads(monkeypatch):
    """Counts MlflowClient.get_metric_history calls, by run id."""
    from mlflow import MlflowClient

    reads = Counter()
    original = MlflowClient.get_metric_history

    def counted(self, run_id, key):
        reads[run_id] += 1
        return original(self, run_id, key)

    monkeypatch.setattr(MlflowClient, "get_metric_history", counted)
    return reads


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A sweep found by name: its spec and its embedded store, the demo's runs in it."""
    storage = tmp_path_factory.mktemp("sweeps")
    directory = storage / SWEEP
    (directory / "mlflow").mkdir(parents=True)
    spec = {"name": SWEEP, "methods": list(DEMO.methods), "environments": [SCENE], "seeds": list(DEMO.seeds)}
    (directory / "spec.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    write_demo_sweep(f"sqlite:///{directory / 'mlflow' / 'mlflow.db'}", DEMO)
    return storage


@pytest.fixture()
def sweep_storage(written, tmp_path):
    """A copy of the written sweep for one test: (its storage, its store's URI)."""
    storage = tmp_path / "sweeps"
    shutil.copytree(written, storage)
    return storage, f"sqlite:///{storage / SWEEP / 'mlflow' / 'mlflow.db'}"


def report(storage, out) -> str:
    assert cli.main(["report", SWEEP, "--storage", str(storage), "--out", str(out)]) == 0
    return (out / "table.md").read_text()


def test_a_second_report_reads_no_history_and_a_run_that_logged_more_is_read_again(
    sweep_storage, history_reads, tmp_path
):
    from mlflow import MlflowClient
    from mlflow.entities import Metric

    storage, uri = sweep_storage
    first = report(storage, tmp_path / "first")
    assert sum(history_reads.values()) == FINISHED_RUNS * len(EVAL_TASK_METRICS)
    cache_file = storage / SWEEP / "results-cache" / CACHE_FILE
    assert len(json.loads(cache_file.read_text())["runs"]) == FINISHED_RUNS

    history_reads.clear()
    assert report(storage, tmp_path / "second") == first
    assert sum(history_reads.values()) == 0

    client = MlflowClient(tracking_uri=uri)
    (extended, *_) = client.search_runs(
        [client.get_experiment_by_name(SWEEP).experiment_id], filter_string="attributes.status = 'FINISHED'"
    )
    step = DEMO.total_steps + DEMO.eval_every
    points = [Metric(key, 1.0, 0, step) for key in (*EVAL_TASK_METRICS, PROGRESS_METRIC)]
    client.log_batch(extended.info.run_id, metrics=points)
    history_reads.clear()
    third = report(storage, tmp_path / "third")
    assert history_reads == {extended.info.run_id: len(EVAL_TASK_METRICS)}
    assert third != first and f"{step:,}" in third  # the run's new final evaluation is in the table


@pytest.mark.parametrize(
    "damage",
    [
        "{not json",
        json.dumps({"format": 1, "runs": {"r": {"last_steps": {"eval/task1_success": "5"}, "histories": {}}}}),
        json.dumps({"format": 99, "runs": {}}),
        "[]",
    ],
)
def test_a_damaged_cache_file_is_ignored_and_rewritten(sweep_storage, history_reads, tmp_path, damage):
    from dashboards.fetch import load_runs

    _, uri = sweep_storage
    first = load_runs(SWEEP, uri, cache_dir=tmp_path / "cache")
    cache_file = tmp_path / "cache" / CACHE_FILE
    cache_file.write_text(damage)
    history_reads.clear()
    assert load_runs(SWEEP, uri, cache_dir=tmp_path / "cache").runs == first.runs
    assert sum(history_reads.values()) == FINISHED_RUNS * len(EVAL_TASK_METRICS)
    assert len(json.loads(cache_file.read_text())["runs"]) == FINISHED_RUNS
    history_reads.clear()
    assert load_runs(SWEEP, uri, cache_dir=tmp_path / "cache").runs == first.runs
    assert sum(history_reads.values()) == 0


def test_a_cached_history_whose_points_do_not_match_its_last_step_is_not_trusted(
    sweep_storage, history_reads, tmp_path
):
    from dashboards.fetch import load_runs

    _, uri = sweep_storage
    load_runs(SWEEP, uri, cache_dir=tmp_path / "cache")
    cache_file = tmp_path / "cache" / CACHE_FILE
    document = json.loads(cache_file.read_text())
    entry = next(iter(document["runs"].values()))
    entry["histories"][EVAL_TASK_METRICS[0]][-1][1] = 0.0  # a value changed: still well-formed, kept
    entry["histories"][EVAL_TASK_METRICS[1]].pop()  # its last point gone: the entry no longer matches
    cache_file.write_text(json.dumps(document))
    history_reads.clear()
    load_runs(SWEEP, uri, cache_dir=tmp_path / "cache")
    assert sum(history_reads.values()) == FINISHED_RUNS * len(EVAL_TASK_METRICS)


def test_runs_read_without_a_sweep_are_cached_per_store_and_experiment(
    sweep_storage, monkeypatch, tmp_path, history_reads
):
    _, uri = sweep_storage
    monkeypatch.setenv("HIQC_RESULTS_CACHE", str(tmp_path / "cache"))
    argv = ["report", "--experiment", SWEEP, "--tracking-uri", uri, "--out", str(tmp_path / "out")]
    assert cli.main(argv) == 0 and cli.main(argv) == 0
    assert sum(history_reads.values()) == FINISHED_RUNS * len(EVAL_TASK_METRICS)
    (cache_file,) = (tmp_path / "cache").glob(f"*/{CACHE_FILE}")
    monkeypatch.setenv("HIQC_RESULTS_CACHE", "off")
    assert cli.main(argv) == 0
    assert sum(history_reads.values()) == 2 * FINISHED_RUNS * len(EVAL_TASK_METRICS)
