"""Runs identified by what they compute, reused across sweeps (orchestration/reuse.py): for real, on a
local Ray with the embedded MLflow servers, and a copy cut short in one process."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest
from test_sweep_run import TINY_OVERRIDES, hiqc, runs_of, steps, write_spec

from bench.local_cluster import base_env
from hiqc.schema import REUSED_FROM_TAG, RUN_IDENTITY_TAG, RUN_KEY_TAG, STEPS_PER_SECOND_METRIC, train_metric
from orchestration.sweep import load_spec

POINTMAZE = "pointmaze-medium-navigate-v0"
GENERATED = {"id": POINTMAZE, "source": "generate", "episodes": 20, "episode_steps": 200}


def store_of(sweep) -> str:
    return f"sqlite:///{sweep.directory / 'mlflow' / 'mlflow.db'}"


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_copy_cut_short_is_never_finished_and_its_run_trains(tmp_path, capsys):
    """The sweep's tracking server goes away in the middle of a copy: the copy is never FINISHED, and the
    trial attaching to the run (the server back) deletes it and trains the run itself."""
    import sqlite3
    import threading

    from mlflow import MlflowClient
    from mlflow.entities import Metric
    from test_plan import finished_run

    from bench.local_cluster import wait_until
    from hiqc.environ import environment
    from orchestration.embedded_tracking import QUICK_REQUESTS, MlflowServer
    from orchestration.identity import sweep_identities
    from orchestration.reuse import stores_in_reach, take_finished
    from orchestration.tracking import client_for, experiment_id_for, the_run

    spec = write_spec(tmp_path, "taker", environments=[GENERATED], seeds=[0])
    sweep = load_spec(spec)
    identities = sweep_identities(sweep)
    (run,) = sweep.runs
    source_store = finished_run(tmp_path, "earlier", identities[run.key].tags())
    # A long history: the copy takes many requests.
    source = MlflowClient(source_store)
    (source_run,) = source.search_runs([source.get_experiment_by_name("earlier").experiment_id])
    for key in range(10):
        points = [Metric(f"train/loss{key}", 1.0, 0, step) for step in range(2000)]
        for start in range(0, len(points), 1000):
            source.log_batch(source_run.info.run_id, metrics=points[start : start + 1000])

    server = MlflowServer(tmp_path / "target")
    server.start()
    server.wait_until_ready()
    experiment_id = experiment_id_for(client_for(server.url), "taker")

    def stop_once_the_copy_exists():
        with sqlite3.connect(server.database) as database:
            wait_until(lambda: database.execute("select count(*) from runs").fetchone()[0], 60, "the copy", 0.01)
        server.stop()

    stopper = threading.Thread(target=stop_once_the_copy_exists)
    stopper.start()
    try:
        with environment(QUICK_REQUESTS):
            copied = take_finished(
                sweep, client_for(server.url), experiment_id, identities, stores_in_reach(sweep, None), sweep.text, "t"
            )
    finally:
        stopper.join()
    assert copied == 0 and f"not reused {run.name}" in " ".join(capsys.readouterr().out.split())
    store = f"sqlite:///{server.database}"
    (cut_short,) = MlflowClient(store).search_runs([experiment_id])
    assert cut_short.info.status != "FINISHED" and REUSED_FROM_TAG in cut_short.data.tags
    attached, created = the_run(client_for(store), experiment_id, run, "test", identities[run.key])
    assert created and REUSED_FROM_TAG not in attached.data.tags
    assert [found.info.run_id for found in MlflowClient(store).search_runs([experiment_id])] == [attached.info.run_id]


@pytest.mark.slow
def test_a_sweep_grows_and_a_second_sweep_trains_only_its_own_runs(tmp_path):
    """A finished sweep extended by a seed trains exactly that seed; a second sweep then trains only its
    own runs and copies the ones the first computed, reading the first's store only; the first, shrunk
    to one seed, drops the other from its status."""
    spec_path = write_spec(tmp_path, "growing", environments=[GENERATED], seeds=[0])
    never = hiqc("sweep", "run", str(spec_path), "--extend", env=base_env())
    assert never.returncode == 2 and never.stderr.count("\n") == 1, never.stderr
    assert "--extend: sweep 'growing' never ran in" in never.stderr
    ran = hiqc("sweep", "run", str(spec_path), env=base_env())
    assert ran.returncode == 0, ran.stdout[-4000:] + ran.stderr[-4000:]
    sweep = load_spec(spec_path)
    (first,) = runs_of(store_of(sweep), "growing")

    spec_path = write_spec(tmp_path, "growing", environments=[GENERATED], seeds=[0, 1])
    again = hiqc("sweep", "run", str(spec_path), env=base_env())
    assert again.returncode == 2 and "hiqc sweep run SPEC --extend" in again.stderr, again.stderr
    extended = hiqc("sweep", "run", str(spec_path), "--extend", env=base_env())
    output = extended.stdout + extended.stderr
    assert extended.returncode == 0, output[-6000:]
    grown = load_spec(spec_path)
    started = re.findall(r"^\d\d:\d\d:\d\d started +(\S+)$", output, re.MULTILINE)
    assert started == [run.name for run in grown.runs if run.seed == 1], output
    runs = {run.data.tags[RUN_KEY_TAG]: run for run in runs_of(store_of(grown), "growing")}
    assert set(runs) == {run.key for run in grown.runs} and all(r.info.status == "FINISHED" for r in runs.values())
    assert runs[first.data.tags[RUN_KEY_TAG]].info.end_time == first.info.end_time  # untouched

    # A second sweep: its runs at batch 64 are the first sweep's (the same computation under another name
    # and layout).
    database = grown.directory / "mlflow" / "mlflow.db"
    before = sha256_of(database)
    sources = {run.data.tags[RUN_IDENTITY_TAG]: run for run in runs_of(store_of(grown), "growing")}
    second_spec = write_spec(
        tmp_path,
        "second",
        environments=[GENERATED],
        seeds=[0, 1],
        grid={"batch_size": [TINY_OVERRIDES["batch_size"], 32]},
    )
    second = load_spec(second_spec)
    result = hiqc("sweep", "run", str(second_spec), env=base_env())
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-6000:]
    shared = [run for run in second.runs if run.config["batch_size"] == TINY_OVERRIDES["batch_size"]]
    for run in second.runs:
        reused = re.search(rf"^\d\d:\d\d:\d\d reused +{re.escape(run.name)}  experiment", output, re.MULTILINE)
        started = re.search(rf"^\d\d:\d\d:\d\d started +{re.escape(run.name)}$", output, re.MULTILINE)
        assert (bool(reused), bool(started)) == ((True, False) if run in shared else (False, True)), (run.name, output)
    assert sha256_of(database) == before  # the first sweep's store is only read

    runs = {run.data.tags[RUN_KEY_TAG]: run for run in runs_of(store_of(second), "second")}
    assert set(runs) == {run.key for run in second.runs}
    assert all(run.info.status == "FINISHED" for run in runs.values())
    for run_spec in shared:
        copy = runs[run_spec.key]
        source = sources[copy.data.tags[RUN_IDENTITY_TAG]]
        assert json.loads(copy.data.tags[REUSED_FROM_TAG])["run_id"] == source.info.run_id
        assert copy.data.tags["hiqc.sweep"] == "second" and copy.info.run_name == run_spec.name
        assert copy.data.params == source.data.params and copy.data.metrics == source.data.metrics
        for metric in (train_metric("total_loss"), STEPS_PER_SECOND_METRIC):
            assert steps(store_of(second), copy.info.run_id, metric) == steps(
                store_of(grown), source.info.run_id, metric
            )
        assert [item.dataset.digest for item in copy.inputs.dataset_inputs] == [
            item.dataset.digest for item in source.inputs.dataset_inputs
        ]
        # The source's pictures of its final evaluation, byte for byte.
        copied, drawn = (
            sweep.directory / "mlflow" / "artifacts" / run.info.experiment_id / run.info.run_id / "artifacts"
            for sweep, run in ((second, copy), (grown, source))
        )
        assert {p.name: p.read_bytes() for p in (copied / "episode_paths").iterdir()} == {
            p.name: p.read_bytes() for p in (drawn / "episode_paths").iterdir()
        }
        assert len(list((copied / "episode_paths").iterdir())) == 6

    storage = str(second.directory.parent)
    status = hiqc("sweep", "status", "second", "--storage", storage, env=base_env())
    assert "sweep second: 4 finished (2 reused)" in status.stdout, status.stdout + status.stderr
    report = hiqc("report", "second", "--storage", storage, "--out", str(tmp_path / "report"), env=base_env())
    assert report.returncode == 0, report.stdout + report.stderr
    page = (tmp_path / "report" / "report.html").read_text()
    assert all(run.variant in page for run in second.runs)

    # Resumed, it copies nothing again and trains nothing.
    resumed = hiqc("sweep", "resume", "second", "--storage", storage, env=base_env())
    assert resumed.returncode == 0, resumed.stdout[-4000:] + resumed.stderr[-4000:]
    assert not re.search(r"^\S+ (reused|started) ", resumed.stdout, re.MULTILINE), resumed.stdout
    assert len(runs_of(store_of(second), "second")) == 4
    assert sha256_of(database) == before

    # The first sweep without seed 0: its run stays in MLflow and leaves the sweep's status.
    spec_path = write_spec(tmp_path, "growing", environments=[GENERATED], seeds=[1])
    shrunk = hiqc("sweep", "run", str(spec_path), "--extend", env=base_env())
    assert shrunk.returncode == 0, shrunk.stdout[-4000:] + shrunk.stderr[-4000:]
    assert not re.search(r"^\S+ (reused|started) ", shrunk.stdout, re.MULTILINE), shrunk.stdout
    assert len(runs_of(store_of(grown), "growing")) == 2
    status = hiqc("sweep", "status", "growing", "--storage", str(grown.directory.parent), env=base_env())
    assert "sweep growing: 1 finished" in status.stdout and "/s0" not in status.stdout, status.stdout
    from dashboards.fetch import load_runs

    (reported,) = load_runs("growing", store_of(grown), sweep="growing").runs
    assert reported.seed == 1
