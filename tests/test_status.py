"""`hiqc sweep status` and the dashboards on an embedded store whose server stops between its health
check and the reads (the sweep has just ended): the runs are read from the SQLite file instead, in
seconds, not after minutes of retries."""

from __future__ import annotations

import argparse
import http.server
import threading
import time

import pytest
import yaml

from hiqc.cli import main
from orchestration.embedded_tracking import MLFLOW_DIR
from orchestration.run_logger import RunLogger
from orchestration.sweep import parse_spec
from orchestration.sweep_files import RECORD_FILE, SPEC_FILE, write_json
from orchestration.tracking import client_for, experiment_id_for
from orchestration.tracking_writes import MetricWriter

POINTMAZE = "pointmaze-medium-navigate-v0"
COMMIT = "0123456789abcdef0123456789abcdef01234567"


class HealthOnly(http.server.BaseHTTPRequestHandler):
    """Answers MLflow's health check, and nothing else (as a server that is shutting down)."""

    def do_GET(self):
        self.send_response(200 if self.path == "/health" else 503)
        self.end_headers()

    do_POST = do_GET

    def log_message(self, *args):
        pass


@pytest.fixture
def ending(tmp_path):
    """A sweep whose runs are all in its embedded store, whose record names a server that answers its
    health check and nothing else."""
    spec = {
        "name": "ending",
        "methods": ["gcbc"],
        "environments": [{"id": POINTMAZE, "source": "generate", "episodes": 10, "episode_steps": 100}],
        "seeds": [0, 1],
        "storage": str(tmp_path / "sweeps"),
    }
    text = yaml.safe_dump(spec)
    sweep = parse_spec(text, "spec.yaml")
    sweep.directory.mkdir(parents=True)
    (sweep.directory / SPEC_FILE).write_text(text)
    client = client_for(f"sqlite:///{sweep.directory / MLFLOW_DIR / 'mlflow.db'}")
    experiment_id = experiment_id_for(client, sweep.experiment)
    with MetricWriter(client) as writer:
        for run in sweep.runs:
            RunLogger.attach(client, writer, experiment_id, run, text, COMMIT).finish()

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), HealthOnly)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}"
        write_json(sweep, RECORD_FILE, {"embedded_server": url, "experiment": sweep.experiment})
        yield sweep
    finally:
        server.shutdown()


def test_status_reads_the_sqlite_file_when_the_embedded_server_stops_answering(ending, tmp_path, capsys):
    sweep = ending
    started = time.monotonic()
    assert main(["sweep", "status", "ending", "--storage", str(tmp_path / "sweeps")]) == 0
    elapsed = time.monotonic() - started
    shown = capsys.readouterr().out
    assert f"MLflow: sqlite:///{sweep.directory / MLFLOW_DIR / 'mlflow.db'}" in shown, shown
    assert "sweep ending: 2 finished, 0 running, 0 pending, 0 failed" in shown, shown
    for run in sweep.runs:
        assert any(line.split()[:2] == ["finished", run.name] for line in shown.splitlines()), shown
    # MLflow's default retries of a failing server take minutes.
    assert elapsed < 30, elapsed


def test_a_report_reads_the_sqlite_file_when_the_embedded_server_stops_answering(ending, tmp_path):
    from dashboards.cli import runs_source
    from dashboards.fetch import load_runs

    sweep = ending
    found = argparse.Namespace(
        name="ending", storage=str(tmp_path / "sweeps"), experiment=None, tracking_uri=None, sweep=None
    )
    started = time.monotonic()
    runs = load_runs(*runs_source(found))
    elapsed = time.monotonic() - started
    assert runs.tracking_uri == f"sqlite:///{sweep.directory / MLFLOW_DIR / 'mlflow.db'}"
    assert sorted(run.name for run in runs.runs) == sorted(run.name for run in sweep.runs)
    assert {run.status for run in runs.runs} == {"FINISHED"}
    assert elapsed < 30, elapsed
