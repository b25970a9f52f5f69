"""The parts of a real cluster, started on this machine's loopback for the tests (tests/test_cluster.py,
tests/test_sweep_run.py) and the fault benchmark (bench/faults.py) alike, on ports picked free at run
time: a throwaway PostgreSQL server (Debian's binaries, run as the `postgres` user), an S3-compatible
object store (moto, `bench/s3_server.py`), MLflow tracking servers on PostgreSQL started with `hiqc
tracking serve`, and Ray nodes (`ray start --block`), a worker node optionally in its own mount
namespace where tmpfs mounts hide the driver's files and the home caches. Each is stopped by its own
process id; each can also be stopped and started again on its port, for the faults.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import secrets
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

BIN = Path(sys.executable).parent
START_TIMEOUT_S = 120
NODE_START_TIMEOUT_S = 120
S3_REGION = "us-east-1"
HOME_CACHES = (Path("~/.ogbench").expanduser(), Path("~/.cache/hiqc").expanduser())


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(condition, timeout: float, what: str, interval: float = 0.5):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=5) as response:
            return response.status < 500
    except OSError:
        return False


def base_env(**extra: str) -> dict[str, str]:
    """This process's environment without Ray's variables, on CPU, with the venv's commands first."""
    env = {key: value for key, value in os.environ.items() if not key.startswith("RAY_")}
    env.update(JAX_PLATFORMS="cpu", PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}", **extra)
    return env


def postgres_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(found[-1]).parent if found else None


def stop_process(process: subprocess.Popen, timeout: float = 30) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


class Postgres:
    """A PostgreSQL server in a temporary directory owned by `postgres`, with one password-protected
    role and one database; the password is only ever passed through PGPASSWORD."""

    user = "hiqc"
    database = "mlflow"

    def __init__(self):
        self.bin = postgres_bin()
        self.root = Path(tempfile.mkdtemp(prefix="hiqc-pg-"))
        shutil.chown(self.root, "postgres", "postgres")
        self.data = self.root / "data"
        self.port = free_port()
        self.password = secrets.token_hex(12)
        password_file = self.root / "password"
        password_file.write_text(self.password + "\n")
        shutil.chown(password_file, "postgres", "postgres")
        self.as_postgres(
            "initdb",
            "-D",
            str(self.data),
            "-U",
            self.user,
            "--auth=scram-sha-256",
            f"--pwfile={password_file}",
            "-E",
            "UTF8",
            "--no-sync",
        )
        password_file.unlink()
        self.start()
        subprocess.run(
            [str(self.bin / "createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U", self.user, self.database],
            env=self.client_env(),
            check=True,
            capture_output=True,
        )

    def as_postgres(self, program: str, *args: str) -> None:
        subprocess.run(
            ["runuser", "-u", "postgres", "--", str(self.bin / program), *args],
            check=True,
            capture_output=True,
            cwd=self.root,
        )

    def start(self) -> None:
        """The server on its port and data directory (again, after `shut_down`)."""
        options = f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.root} -c fsync=off"
        self.as_postgres(
            "pg_ctl", "-D", str(self.data), "-o", options, "-l", str(self.root / "server.log"), "-w", "start"
        )

    def shut_down(self) -> None:
        """The server stopped (its clients' connections closed), its data kept."""
        self.as_postgres("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")

    @property
    def uri(self) -> str:
        """The backend-store URI, without the password."""
        return f"postgresql://{self.user}@127.0.0.1:{self.port}/{self.database}"

    def client_env(self) -> dict[str, str]:
        return {**os.environ, "PGPASSWORD": self.password}

    @contextlib.contextmanager
    def connection(self):
        """A SQLAlchemy connection to the backend store."""
        import sqlalchemy

        engine = sqlalchemy.create_engine(
            self.uri.replace("postgresql://", "postgresql+psycopg://"), connect_args={"password": self.password}
        )
        try:
            with engine.connect() as connection:
                yield connection
        finally:
            engine.dispose()

    def stop(self) -> None:
        self.shut_down()
        shutil.rmtree(self.root, ignore_errors=True)


def backend_runs(postgres: Postgres, experiment: str, run_key_tag: str) -> dict[str, list[str]]:
    """Run ids by run key (the `run_key_tag` tag), read straight from the PostgreSQL backend store."""
    import sqlalchemy

    query = sqlalchemy.text(
        "SELECT tags.value, runs.run_uuid FROM runs JOIN tags ON tags.run_uuid = runs.run_uuid "
        "JOIN experiments ON experiments.experiment_id = runs.experiment_id "
        "WHERE tags.key = :key AND experiments.name = :name"
    )
    with postgres.connection() as connection:
        rows = connection.execute(query, {"key": run_key_tag, "name": experiment}).all()
    found: dict[str, list[str]] = {}
    for key, run_id in rows:
        found.setdefault(key, []).append(run_id)
    return found


class ObjectStore:
    """moto's S3 server on 127.0.0.1 (bench/s3_server.py, which keeps its objects across a stop), with one
    bucket. `env` is what a client needs: the endpoint through AWS_ENDPOINT_URL and (moto accepts any)
    credentials through the standard variables."""

    def __init__(self, log: Path, bucket: str = "hiqc-sweeps"):
        self.port = free_port()
        self.endpoint = f"http://127.0.0.1:{self.port}"
        self.bucket = bucket
        self.env = {
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": secrets.token_hex(8),
            "AWS_DEFAULT_REGION": S3_REGION,
        }
        self.log = log
        self.state = log.with_name(f"{log.stem}-state")  # where its objects are kept across a stop
        log.write_text("")
        self.start()
        self.filesystem(allow_bucket_creation=True).create_dir(bucket)

    def start(self) -> None:
        """The server on its port (again, after `stop`, with the objects it held); its log goes on."""
        with self.log.open("a") as out:
            self.process = subprocess.Popen(
                [sys.executable, str(Path(__file__).with_name("s3_server.py")), str(self.port), str(self.state)],
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        wait_until(
            lambda: self.process.poll() is not None or answers(f"{self.endpoint}/moto-api/"),
            START_TIMEOUT_S,
            "moto's S3 server",
        )
        assert self.process.poll() is None, self.log.read_text()[-2000:]

    def filesystem(self, **options):
        from pyarrow import fs

        return fs.S3FileSystem(
            endpoint_override=self.endpoint,
            access_key=self.env["AWS_ACCESS_KEY_ID"],
            secret_key=self.env["AWS_SECRET_ACCESS_KEY"],
            region=S3_REGION,
            **options,
        )

    def keys(self, prefix: str) -> list[str]:
        """Every object under `prefix` (BUCKET/...), as BUCKET/KEY paths."""
        from pyarrow import fs

        selector = fs.FileSelector(prefix, recursive=True, allow_not_found=True)
        return sorted(info.path for info in self.filesystem().get_file_info(selector) if info.type == fs.FileType.File)

    def stop(self) -> None:
        """The server stopped, its objects saved for `start`."""
        stop_process(self.process, timeout=START_TIMEOUT_S)


class TrackingServer:
    """`hiqc tracking serve` on PostgreSQL, its artifacts in `artifacts` (a directory or s3:// URI);
    started without waiting for it (see `wait_until_ready`), so that other parts can start meanwhile."""

    def __init__(self, postgres: Postgres, artifacts: str, env: dict[str, str], log: Path):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        self.command = [
            str(BIN / "hiqc"),
            "tracking",
            "serve",
            "--backend-store",
            postgres.uri,
            "--artifacts-destination",
            artifacts,
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            "1",
        ]
        self.env = {**env, "PGPASSWORD": postgres.password}
        log.write_text("")
        self.start()

    def start(self) -> None:
        """The server on its port (again, after `stop`); its log goes on in the same file."""
        with self.log.open("a") as out:
            self.process = subprocess.Popen(
                self.command, env=self.env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )

    def wait_until_ready(self) -> None:
        wait_until(
            lambda: self.process.poll() is not None or answers(f"{self.url}/health"),
            START_TIMEOUT_S,
            "the MLflow server on PostgreSQL",
        )
        assert self.process.poll() is None, self.log.read_text()[-3000:]

    def stop(self) -> None:
        # The server's session holds it and its worker processes.
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
        self.process.wait(60)


class RayNode:
    """One `ray start --block` process: stopping it (SIGTERM to its pid) stops the node's processes."""

    def __init__(self, args: list[str], env: dict, log: Path, launcher: tuple[str, ...] = ()):
        """`launcher`: a command that execs the `ray start` command line appended to it."""
        self.temp_dir = tempfile.mkdtemp(prefix="hiqc-ray-", dir="/tmp")  # short: Ray's socket paths live in it
        self.log = log
        with log.open("w") as out:
            self.process = subprocess.Popen(
                [
                    *launcher,
                    str(BIN / "ray"),
                    "start",
                    *args,
                    "--temp-dir",
                    self.temp_dir,
                    "--node-ip-address=127.0.0.1",
                    "--num-cpus=1",
                    "--disable-usage-stats",
                    "--block",
                    # Two nodes on one machine: each node's agents on their own ports.
                    f"--dashboard-agent-listen-port={free_port()}",
                    f"--dashboard-agent-grpc-port={free_port()}",
                    f"--runtime-env-agent-port={free_port()}",
                    f"--metrics-export-port={free_port()}",
                ],
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        wait_until(
            lambda: "Ray runtime started" in log.read_text() or self.process.poll() is not None,
            NODE_START_TIMEOUT_S,
            f"the Ray node of {log.name}",
        )
        assert self.process.poll() is None, log.read_text()[-3000:]

    def raylet_pid(self) -> int:
        """The node's raylet, a descendant of its `ray start` process."""
        import psutil

        (raylet,) = [
            child for child in psutil.Process(self.process.pid).children(recursive=True) if child.name() == "raylet"
        ]
        return raylet.pid

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(90)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        shutil.rmtree(self.temp_dir, ignore_errors=True)


def isolation_problem() -> str | None:
    """Why a process cannot get its own mounts here, or None."""
    if shutil.which("unshare") is None or os.geteuid() != 0:
        return "needs root and unshare(1) for a worker node with its own mount namespace"
    probe = tempfile.mkdtemp()
    try:
        done = subprocess.run(
            ["unshare", "--mount", "--propagation", "private", "--", "mount", "-t", "tmpfs", "tmpfs", probe],
            capture_output=True,
            text=True,
        )
    finally:
        os.rmdir(probe)
    return (
        None if done.returncode == 0 else f"unshare --mount / mount -t tmpfs not permitted here: {done.stderr.strip()}"
    )


def hiding_launcher(hidden: list[Path]) -> tuple[str, ...]:
    """A launcher (see RayNode) that runs its command in its own mount namespace, with an empty tmpfs over
    each of `hidden`."""
    mounts = " && ".join(f"mount -t tmpfs tmpfs {shlex.quote(str(path))}" for path in hidden)
    return ("unshare", "--mount", "--propagation", "private", "--", "sh", "-c", f'{mounts} && exec "$@"', "sh")


class IsolatedCluster:
    """A head node, and a worker node (a declared GPU, the custom resource `isolated`) that sees none of
    `hidden` (tmpfs covers them and the home caches there); 1 CPU each, token authentication."""

    def __init__(self, env: dict[str, str], token: str, logs: Path, hidden: list[Path], isolated: str):
        for cache in HOME_CACHES:
            cache.mkdir(parents=True, exist_ok=True)
        self.env = base_env(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token, **env)
        self.token = token
        self.logs = logs
        self.launcher = hiding_launcher([*hidden, *HOME_CACHES])
        gcs_port, dashboard_port = free_port(), free_port()
        self.gcs = f"127.0.0.1:{gcs_port}"
        self.dashboard = f"http://127.0.0.1:{dashboard_port}"
        self.worker_args = [f"--address={self.gcs}", "--num-gpus=1", f"--resources={json.dumps({isolated: 1})}"]
        # (Its client server on a free port too: other Ray heads may run on this machine.)
        self.head = RayNode(
            [
                "--head",
                f"--port={gcs_port}",
                "--dashboard-host=127.0.0.1",
                f"--dashboard-port={dashboard_port}",
                f"--ray-client-server-port={free_port()}",
            ],
            self.env,
            logs / "head.log",
        )
        try:
            self.worker = self.start_worker()
        except BaseException:
            self.head.stop()
            raise

    def start_worker(self, attempt: int = 0) -> RayNode:
        log = self.logs / ("worker.log" if attempt == 0 else f"worker-{attempt}.log")
        return RayNode(self.worker_args, self.env, log, launcher=self.launcher)

    def restart_worker(self, attempt: int) -> None:
        """A new worker node in place of the one whose raylet died, once its `ray start` has killed the
        node's other processes and exited (its monitor looks every second). A SIGTERM before that would
        drain the node instead, letting its running tasks finish."""
        wait_until(lambda: self.worker.process.poll() is not None, NODE_START_TIMEOUT_S, "the dead worker node's exit")
        self.worker.stop()
        self.worker = self.start_worker(attempt)

    def in_worker_mounts(self, *command: str) -> None:
        """`command` run in the worker node's mount namespace (through its raylet's)."""
        subprocess.run(
            ["nsenter", f"--target={self.worker.raylet_pid()}", "--mount", "--", *command],
            check=True,
            capture_output=True,
        )

    def check_alive(self) -> None:
        """An AssertionError naming the node whose `ray start` has exited (its log's tail), if one has."""
        for node in (self.head, self.worker):
            assert node.process.poll() is None, f"the Ray node of {node.log} has exited: {node.log.read_text()[-3000:]}"

    def stop(self) -> None:
        self.worker.stop()
        self.head.stop()


def trial_workers(dashboard: str) -> list:
    """The live Tune trials' actors on the cluster (each with its `pid` and `node_id`)."""
    from ray.util.state import list_actors

    return list_actors(
        address=dashboard, filters=[("state", "=", "ALIVE"), ("class_name", "=", "ImplicitFunc")], detail=True
    )


def trial_worker_pid(dashboard: str) -> int | None:
    """The process of the one live Tune trial on the cluster."""
    actors = trial_workers(dashboard)
    return actors[0].pid if len(actors) == 1 else None
