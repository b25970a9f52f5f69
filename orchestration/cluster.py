"""The running parts a sweep talks to: Ray (a local instance or an existing cluster) and Ray Jobs for
submitted sweeps (the embedded MLflow tracking server is `orchestration.embedded_tracking`).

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
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

from hiqc.errors import fail

LOOPBACK = "127.0.0.1"
AUTH_MODE_ENV = "RAY_AUTH_MODE"
PROJECT_ROOT = Path(__file__).resolve().parent.parent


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


def job_client(address: str):
    """A Ray Jobs client for the dashboard at `address`; a refused connection is a one-line error."""
    import ray
    from ray.job_submission import JobSubmissionClient

    try:
        return JobSubmissionClient(address)
    except (ConnectionError, ray.exceptions.AuthenticationError, RuntimeError) as err:
        fail(f"cannot reach the Ray dashboard at {address}: {err}")
