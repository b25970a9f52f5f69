"""The embedded MLflow tracking of a sweep in directory storage: an MLflow server over an SQLite file,
started by the sweep's driver, and the files it keeps in `<sweep directory>/mlflow/` (the SQLite file,
the artifacts it proxies, its log). `EmbeddedTracking` is the one place that knows them: it starts the
server, and says where the sweep's runs are read from, with the SQLite file standing in for a server
that has gone.

A cluster's own tracking server (`hiqc tracking serve`) is `orchestration.cluster_tracking`.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar
from urllib.parse import urlsplit

from hiqc.environ import environment
from hiqc.errors import fail
from orchestration import lifeline
from orchestration.cluster import LOOPBACK, free_port
from orchestration.store_reads import give_planner_statistics, sqlite_database_path

# The embedded tracking's folder in the sweep directory, and its files there.
MLFLOW_DIR = "mlflow"
DATABASE_FILE = "mlflow.db"
ARTIFACTS_DIR = "artifacts"
SERVER_LOG = "server.log"
START_TIMEOUT_S = 180.0
# A metric write holds two of the store's connections at once (the run's, and its metrics' own session;
# MLflow 3.18's SqlAlchemyStore.log_batch, no upstream issue found). With SQLAlchemy's default pool of 15,
# about 15 writes in flight each hold one and wait for a second until the pool times them out. SQLite
# connections cost only a file handle: one per session, no pool.
POOL_SETTINGS = {"MLFLOW_SQLALCHEMYSTORE_POOLCLASS": "NullPool"}
# The most trials at once that the embedded server (one process over SQLite) was measured keeping up with,
# each logging every half second (bench/tracking_load.py; figures in docs/reliability.md). Past it, a sweep
# should track to `hiqc tracking serve` on PostgreSQL.
TRIALS_MEASURED = 64
# MLflow's client settings for a server on this machine: its defaults retry for minutes, and a server here
# that does not answer at once has stopped.
QUICK_REQUESTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "1", "MLFLOW_HTTP_REQUEST_TIMEOUT": "30"}

T = TypeVar("T")


class MlflowServer:
    """An MLflow tracking server over the SQLite file in `directory`: the one writer to it, which every
    trial process talks to over HTTP. It runs under `orchestration.lifeline`, so it ends with the process
    that started it, however that ends, and in its own session: a Ctrl-C to the sweep reaches only the
    driver, which still needs the server to record the runs as KILLED."""

    def __init__(self, directory: Path):
        self.directory = directory
        self.database = directory / DATABASE_FILE
        self.artifacts = directory / ARTIFACTS_DIR
        self.port = free_port()
        self.url = f"http://{LOOPBACK}:{self.port}"
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        """Start the server without waiting for it (see `wait_until_ready`)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        log = (self.directory / SERVER_LOG).open("ab")
        command = [
            sys.executable,
            "-m",
            "orchestration.lifeline",
            sys.executable,
            "-m",
            "mlflow",
            "server",
            "--backend-store-uri",
            f"sqlite:///{self.database}",
            "--artifacts-destination",
            str(self.artifacts),
            "--host",
            LOOPBACK,
            "--port",
            str(self.port),
            # SQLite takes one writer.
            "--workers",
            "1",
        ]
        # The server's background job runner serves MLflow's GenAI features, which a sweep does not use.
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **POOL_SETTINGS}
        self.process = subprocess.Popen(
            command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.PIPE, env=env, start_new_session=True
        )
        log.close()

    def wait_until_ready(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                fail(
                    f"the MLflow server exited with status {self.process.returncode}; see {self.directory / SERVER_LOG}"
                )
            if server_answers(self.url):
                return
            time.sleep(0.5)
        self.stop()
        fail(f"the MLflow server did not answer within {START_TIMEOUT_S:.0f} s; see {self.directory / SERVER_LOG}")

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.stdin.close()  # the lifeline: the server's process group is stopped
        try:
            self.process.wait(lifeline.STOP_TIMEOUT_S + 5)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()


def server_answers(url: str) -> bool:
    """Whether an MLflow server answers its health check at `url`."""
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=5) as response:
            return response.status == 200
    except OSError:
        return False


def served_artifact(database: Path, artifact_uri: str, name: str) -> Path | None:
    """Where the artifact `name` of a run whose artifact URI is `artifact_uri` lies when its SQLite store
    `database` is read without its server: for a proxied artifact (`mlflow-artifacts:`), in the artifacts
    folder beside the file, as the embedded server keeps them; None for any other artifact."""
    parts = urlsplit(artifact_uri)
    if parts.scheme != "mlflow-artifacts":
        return None
    return database.parent / ARTIFACTS_DIR / parts.path.lstrip("/") / name


def run_artifact(client, uri: str, run_id: str, name: str, into: Path) -> Path | None:
    """A run's top-level artifact `name` (a file or a directory) on this machine, None when the run has
    none. An SQLite store read without its server holds proxied artifacts beside its file
    (`served_artifact`); from any other store the artifact is downloaded into `into`."""
    database = sqlite_database_path(uri)
    served = served_artifact(database, client.get_run(run_id).info.artifact_uri, name) if database else None
    if served is not None:
        return served if served.exists() else None
    if name not in {artifact.path for artifact in client.list_artifacts(run_id)}:
        return None
    # MLflow draws a progress bar on stderr for every download; a command reading runs should not.
    with environment({"MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}):
        return Path(client.download_artifacts(run_id, name, str(into)))


class EmbeddedTracking:
    """The embedded tracking of the sweep directory `sweep_directory`; `last_server` is the address of the
    server last started over it (the sweep's record), None if none was."""

    def __init__(self, sweep_directory: Path, last_server: str | None = None):
        self.directory = sweep_directory / MLFLOW_DIR
        self.database = self.directory / DATABASE_FILE
        self.artifacts = self.directory / ARTIFACTS_DIR
        self.last_server = last_server

    @property
    def file_uri(self) -> str:
        """The SQLite file's URI: the store read without the server."""
        return f"sqlite:///{self.database}"

    def recorded(self) -> bool:
        """Whether a driver has created the store (before, no run can have been recorded)."""
        return self.database.is_file()

    def start(self) -> MlflowServer:
        """The server over the store, started without waiting for it (`MlflowServer.wait_until_ready`)."""
        server = MlflowServer(self.directory)
        server.start()
        return server

    def read_uri(self) -> str | None:
        """Where to read the store: its server while one runs (the SQLite file has one writer, which may be
        creating its tables), else the SQLite file itself; None before a driver created it. Either way the
        file gets its planner's statistics first, so that reading each run's history costs the same however
        many runs it holds."""
        if self.recorded():
            give_planner_statistics(self.database)
        if self.last_server and server_answers(self.last_server):
            return self.last_server
        return self.file_uri if self.recorded() else None

    def read(self, read: Callable[[str | None], T]) -> tuple[str | None, T]:
        """`read(uri)` at `read_uri()`, and the URI it read. Through the server, MLflow's requests are
        not retried (`QUICK_REQUESTS`), and if the server goes before `read` returns (its sweep has just
        ended, or its driver was killed), `read` runs again on the SQLite file, which then has no writer."""
        from mlflow.exceptions import MlflowException

        uri = self.read_uri()
        if uri is None or uri != self.last_server:
            return uri, read(uri)
        try:
            with environment(QUICK_REQUESTS):
                return uri, read(uri)
        except MlflowException:
            uri = self.file_uri if self.recorded() else None
            return uri, read(uri)

    @classmethod
    def every_one_under(cls, root: Path) -> list[EmbeddedTracking]:
        """The embedded tracking of every sweep directory in `root` whose store a driver created, by
        sweep name."""
        return [cls(database.parent.parent) for database in sorted(root.glob(f"*/{MLFLOW_DIR}/{DATABASE_FILE}"))]

    def browse_command(self) -> str:
        """The command that serves the sweep's results after the sweep has ended."""
        return (
            f"mlflow server --backend-store-uri {self.file_uri} --artifacts-destination {self.artifacts} "
            f"--host {LOOPBACK} --port 5000"
        )
