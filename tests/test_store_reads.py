"""Reading runs in time linear in the store: SQLite's planner statistics, and no history where the last
values `search_runs` returns serve (orchestration.store_reads, dashboards.fetch)."""

import shutil
import sqlite3
from collections import Counter

import pytest

from dashboards.demo import DemoSweep
from hiqc.schema import EVAL_TASK_METRICS, PROGRESS_METRIC
from orchestration.store_reads import give_planner_statistics, last_points

SCENE = "scene-play-v0"
HISTORY_QUERY = (
    "EXPLAIN QUERY PLAN SELECT * FROM metrics WHERE run_uuid = 'r' AND key = 'eval/task1_success' "
    "ORDER BY timestamp, step, value"
)
# Every method on one task: enough runs that the per-run index is the better plan, once SQLite knows it.
SMALL_DEMO = DemoSweep(
    experiment="reads",
    envs=(SCENE,),
    seeds=(0, 1),
    eval_every=250_000,
    log_every=100_000,
    policy_ablation=False,
    sensitivity=False,
    running=(("gcbc", SCENE, 1),),
    failed=(),
    missing=(),
)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    from dashboards.demo import write_demo_sweep

    database = tmp_path_factory.mktemp("store") / "mlflow.db"
    write_demo_sweep(f"sqlite:///{database}", SMALL_DEMO)
    return database


@pytest.fixture()
def store(written, tmp_path):
    """A copy of the written store, without statistics, for one test."""
    shutil.copytree(written.parent, tmp_path / "store")
    return tmp_path / "store" / written.name


def query_plan(database) -> str:
    with sqlite3.connect(database) as connection:
        return " ".join(row[-1] for row in connection.execute(HISTORY_QUERY))


def test_loading_runs_gives_the_store_statistics_so_history_reads_use_the_per_run_index(store):
    from dashboards.fetch import load_runs

    assert "index_metrics_run_uuid_key_step" not in query_plan(store)  # the key-first primary key instead
    load_runs("reads", f"sqlite:///{store}")
    assert "index_metrics_run_uuid_key_step (run_uuid=? AND key=?)" in query_plan(store)


def test_a_store_whose_writer_holds_it_is_read_without_new_statistics(store):
    writer = sqlite3.connect(store, isolation_level=None)
    writer.execute("BEGIN EXCLUSIVE")  # as the embedded server does while it logs a batch
    try:
        assert give_planner_statistics(store) is False
    finally:
        writer.execute("ROLLBACK")
        writer.close()
    with sqlite3.connect(store) as connection:
        assert not connection.execute("SELECT name FROM sqlite_master WHERE name = 'sqlite_stat1'").fetchall()
    assert give_planner_statistics(store) is True


def test_only_the_evaluation_histories_are_read_and_the_last_step_comes_from_search(store, monkeypatch):
    from mlflow import MlflowClient

    from dashboards.aggregate import build_table, last_logged_step
    from dashboards.fetch import load_runs

    monkeypatch.setenv("HIQC_RESULTS_CACHE", "off")
    read = Counter()
    original = MlflowClient.get_metric_history

    def counted(self, run_id, key):
        read[key] += 1
        return original(self, run_id, key)

    monkeypatch.setattr(MlflowClient, "get_metric_history", counted)
    sweep = load_runs("reads", f"sqlite:///{store}")
    finished = [run for run in sweep.runs if run.status == "FINISHED"]
    assert read == {key: len(finished) for key in EVAL_TASK_METRICS}  # never the progress metric
    for run in finished:
        assert run.last_steps[PROGRESS_METRIC] == SMALL_DEMO.total_steps == last_logged_step(run)
    running = next(run for run in sweep.runs if run.status == "RUNNING")
    assert running.histories == {} and running.last_steps[PROGRESS_METRIC] == SMALL_DEMO.total_steps * 2 // 5
    assert build_table(sweep, n_resamples=100).selected_steps == (SMALL_DEMO.total_steps,)


def test_last_points_are_each_metrics_highest_step(tmp_path):
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    run_id = client.create_run(client.create_experiment("points")).info.run_id
    for step, value in ((5, 0.5), (10, 1.0), (7, 0.7)):  # logged out of order
        client.log_metric(run_id, PROGRESS_METRIC, value, step=step, timestamp=1000 + step)
    (run,) = client.search_runs([client.get_run(run_id).info.experiment_id])
    assert last_points(run) == {PROGRESS_METRIC: (10, 1.0, 1010)}


def test_the_embedded_store_of_a_sweep_gets_statistics_when_status_or_a_report_finds_it(store, tmp_path):
    import yaml

    from orchestration.sweep_files import embedded_tracking_of, find_sweep

    directory = tmp_path / "sweeps" / "reads"
    (directory / "mlflow").mkdir(parents=True)
    store.rename(directory / "mlflow" / "mlflow.db")
    spec = {"name": "reads", "methods": ["gcbc"], "environments": [SCENE], "seeds": [0]}
    (directory / "spec.yaml").write_text(yaml.safe_dump(spec))
    uri = embedded_tracking_of(find_sweep("reads", str(tmp_path / "sweeps"))).read_uri()
    assert uri == f"sqlite:///{directory / 'mlflow' / 'mlflow.db'}"  # no server runs: the file itself
    assert "index_metrics_run_uuid_key_step (run_uuid=? AND key=?)" in query_plan(directory / "mlflow" / "mlflow.db")
