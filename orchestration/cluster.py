"""The running parts a sweep talks to: Ray (a local instance or an existing cluster), the embedded MLflow
tracking server, and Ray Jobs for submitted sweeps.

What listens where (Ray 2.61, measured with `ss -ltnp`; docs/tracking.md has the table):

- on 127.0.0.1 only: the embedded MLflow server and the local Ray's dashboard (`dashboard_host`);
- on all interfaces: the local Ray's GCS, raylet (node manager and object manager), every worker's gRPC
  server, the dashboard agent's gRPC port and Ray's metrics ports. Ray 2.61 has no option to narrow
  them: `ray.init` maps a loopback `_node_ip_address` to the machine's address, and its gRPC servers
  bind 0.0.0.0. Only `ray start --node-ip-address=127.0.0.1` (the tests' clusters) advertises loopback,
  and its gRPC servers still bind every interface.

So whoever can reach this machine can reach those ports, and Ray's token authentication is what keeps
them from running code on it: the local Ray is started with `RAY_AUTH_MODE=token` unless the caller
set the mode (Ray then creates ~/.ray/auth_token when no token exists). The token comes from
`RAY_AUTH_TOKEN`, `RAY_AUTH_TOKEN_PATH` or ~/.ray/auth_token: this module never reads, prints or
forwards it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

from hiqc.errors import fail
from orchestration import lifeline

LOOPBACK = "127.0.0.1"
AUTH_MODE_ENV = "RAY_AUTH_MODE"
PROJECT_ROOT = Path(__file__).resolve().parent.parent
MLFLOW_START_TIMEOUT_S = 180.0
# The embedded tracking server's files in its directory: its SQLite store and its proxied artifacts.
EMBEDDED_DATABASE = "mlflow.db"
EMBEDDED_ARTIFACTS = "artifacts"
# A metric write holds two of the store's connections at once (the run's, and its metrics' own session;
# MLflow 3.18's SqlAlchemyStore.log_batch, no upstream issue found). With SQLAlchemy's default pool of 15,
# about 15 writes in flight each hold one and wait for a second until the pool times them out. SQLite
# connections cost only a file handle: one per session, no pool.
EMBEDDED_POOL = {"MLFLOW_SQLALCHEMYSTORE_POOLCLASS": "NullPool"}
# The most trials at once that the embedded server (one process over SQLite) was measured keeping up with,
# each logging every half second (bench/tracking_load.py; figures in docs/reliability.md). Past it, a sweep
# should track to `hiqc tracking serve` on PostgreSQL.
EMBEDDED_TRIALS_MEASURED = 64


def check_ray_address(address: str, option: str) -> str:
    """A Ray cluster address for `ray.init` (HOST:PORT of the GCS, or ray://HOST:PORT), not a dashboard URL."""
    if urlsplit(address).scheme in ("http", "https"):
        fail(
            f"{option}: {address!r} is a dashboard (Jobs) address; `hiqc sweep run` takes the cluster address "
            f"HOST:6379 (or ray://HOST:10001), and `hiqc sweep submit --address http://HOST:8265` submits a job"
        )
    return address


def check_dashboard_address(address: str) -> str:
    if urlsplit(address).scheme not in ("http", "https") or not urlsplit(address).hostname:
        fail(f"--address: {address!r} is not a Ray dashboard address; expected http://HOST:8265")
    return address


@contextlib.contextmanager
def ray_connection(address: str | None) -> Iterator[str]:
    """Connected to the cluster at `address` (or $RAY_ADDRESS), or to a new local Ray instance;
    yields a line saying which. A refused connection (a wrong token, say) is a one-line error."""
    import ray

    target = address or os.environ.get("RAY_ADDRESS")
    try:
        if target:
            ray.init(address=target)
            where = f"Ray cluster at {target}"
        else:
            # Its ports listen on every interface (see the module's docstring): token authentication on.
            os.environ.setdefault(AUTH_MODE_ENV, "token")
            # "local": a new instance even when a `ray start` cluster runs on this machine.
            context = ray.init(address="local", dashboard_host=LOOPBACK)
            where = f"a local Ray instance at {context.address_info['gcs_address']}" + (
                f" (dashboard http://{context.dashboard_url})" if context.dashboard_url else ""
            )
    except (ConnectionError, ray.exceptions.AuthenticationError, RuntimeError) as err:
        fail(f"cannot connect to the Ray cluster at {target}: {err}")  # (fail joins its lines into one)
    try:
        yield where
    finally:
        ray.shutdown()


def trial_nodes() -> list[dict[str, float]]:
    """The resources of every node a trial could be placed on: the node types an autoscaler may
    launch, when the cluster has one that reported them, else the live nodes."""
    import ray
    from ray._private.state import state

    config = state.get_cluster_config()
    groups = [dict(group.resources) for group in config.node_group_configs if group.max_count] if config else []
    return groups or [node["Resources"] for node in ray.nodes() if node["Alive"]]


def check_trial_fits(cpu: float, gpu: float) -> None:
    """Before any trial starts: some node can give one trial its resources, else Tune would wait
    forever behind the autoscaler's "No available node types can fulfill" warnings."""
    nodes = trial_nodes()
    most_cpu = max((node.get("CPU", 0.0) for node in nodes), default=0.0)
    most_gpu = max((node.get("GPU", 0.0) for node in nodes), default=0.0)
    advice = "lower it or add a node that has them"
    if cpu > most_cpu:
        fail(
            f"resources.cpu: a trial asks for {cpu:g} CPUs and no node of the Ray cluster has that many "
            f"(the most any has is {most_cpu:g}); {advice}"
        )
    if gpu > most_gpu:
        fail(
            f"resources.gpu: a trial asks for {gpu:g} GPU and no node of the Ray cluster has that much "
            f"(the most any has is {most_gpu:g}); {advice}"
        )
    if not any(node.get("CPU", 0.0) >= cpu and node.get("GPU", 0.0) >= gpu for node in nodes):
        fail(
            f"resources: a trial asks for {cpu:g} CPUs and {gpu:g} GPU on one node, and no node of the Ray "
            f"cluster has both; {advice}"
        )


def node_label(node: dict) -> str:
    """A node of `ray.nodes()` as the one-line errors name it: its address and the start of its id."""
    return f"{node['NodeManagerAddress']} ({node['NodeID'][:8]})"


def on_each_node(function, *args) -> list[tuple[dict, object]]:
    """`function(*args)` as a Ray task (no CPU) pinned to each alive node: each node with its task's ref."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    task = ray.remote(num_cpus=0)(function)
    nodes = [node for node in ray.nodes() if node["Alive"]]
    return [
        (
            node,
            task.options(scheduling_strategy=NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)).remote(*args),
        )
        for node in nodes
    ]


@contextlib.contextmanager
def marker_in(directory: Path) -> Iterator[Path]:
    """An empty file written in `directory` (created when missing) for the nodes to look for, removed after."""
    directory.mkdir(parents=True, exist_ok=True)
    marker = directory / f".node-check-{uuid.uuid4().hex}"
    marker.write_text("")
    try:
        yield marker
    finally:
        marker.unlink(missing_ok=True)


def check_nodes_see(directory: Path) -> None:
    """Before any trial starts: every alive node of the cluster sees the sweep's directory storage. The
    driver writes a marker there, and a task pinned to each node looks for it; a node that does not see
    it would lose its trials' datasets and checkpoints (Ray Tune keeps them in that storage)."""
    import ray

    with marker_in(directory) as marker:
        tasks = on_each_node(os.path.isfile, str(marker))
        answers = ray.get([ref for _, ref in tasks])
    blind = [node_label(node) for (node, _), seen in zip(tasks, answers) if not seen]
    if blind:
        fail(
            f"storage: {len(blind)} of the cluster's {len(tasks)} nodes do not see {directory.parent} "
            f"(node {', '.join(blind)}); give storage an object-store URI s3://BUCKET/PREFIX (or a shared "
            f"filesystem mounted at the same path on every node)"
        )


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind((LOOPBACK, 0))
        return sock.getsockname()[1]


class MlflowServer:
    """An MLflow tracking server over an SQLite file: the one writer to it, which every trial process
    talks to over HTTP. It runs under `orchestration.lifeline`, so it ends with the process that started
    it, however that ends, and in its own session: a Ctrl-C to the sweep reaches only the driver, which
    still needs the server to record the runs as KILLED."""

    def __init__(self, directory: Path):
        self.directory = directory
        self.database = directory / EMBEDDED_DATABASE
        self.artifacts = directory / EMBEDDED_ARTIFACTS
        self.port = free_port()
        self.url = f"http://{LOOPBACK}:{self.port}"
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        """Start the server without waiting for it (see `wait_until_ready`)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        log = (self.directory / "server.log").open("ab")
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
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **EMBEDDED_POOL}
        self.process = subprocess.Popen(
            command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.PIPE, env=env, start_new_session=True
        )
        log.close()

    def wait_until_ready(self) -> None:
        deadline = time.monotonic() + MLFLOW_START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                fail(
                    f"the MLflow server exited with status {self.process.returncode}; "
                    f"see {self.directory / 'server.log'}"
                )
            if server_answers(self.url):
                return
            time.sleep(0.5)
        self.stop()
        fail(
            f"the MLflow server did not answer within {MLFLOW_START_TIMEOUT_S:.0f} s; "
            f"see {self.directory / 'server.log'}"
        )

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


def browse_command(directory: Path) -> str:
    """The command that serves an embedded sweep's results after the sweep has ended."""
    return (
        f"mlflow server --backend-store-uri sqlite:///{directory / EMBEDDED_DATABASE} "
        f"--artifacts-destination {directory / EMBEDDED_ARTIFACTS} --host {LOOPBACK} --port 5000"
    )


def experiment_page(server: str, experiment_id: str) -> str:
    """The MLflow UI's page of an experiment's training runs. The UI opens in its GenAI mode unless the
    address asks for the machine-learning one (its choice is then kept in the browser)."""
    return f"{server}/#/experiments/{experiment_id}?workflowType=machine_learning"


def job_client(address: str):
    """A Ray Jobs client for the dashboard at `address`; a refused connection is a one-line error."""
    import ray
    from ray.job_submission import JobSubmissionClient

    try:
        return JobSubmissionClient(address)
    except (ConnectionError, ray.exceptions.AuthenticationError, RuntimeError) as err:
        fail(f"cannot reach the Ray dashboard at {address}: {err}")
