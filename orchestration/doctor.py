"""`hiqc doctor [--address HEAD] [--storage S] [--tracking-uri U]`: is this machine, or every node of a
Ray cluster, ready to train a sweep?

It prints one line per check and per node, ok or FAIL with the problem and its fix, and exits 1 if any
check failed. A node's checks are `hiqc.doctor.machine_checks` (versions, JAX's devices, a matmul on each
device, MuJoCo, the OGBench and hiqc dataset caches), and, when given, the storage (reachable and
writable from that node; a directory must be the one the driver sees) and the tracking server (it
answers). With `--address`, the Ray token must be accepted, and each node runs its checks as one Ray task
pinned to it. An address where nothing answers is one line within `ADDRESS_TIMEOUT_S`, exit status 2.
"""

from __future__ import annotations

import contextlib
import socket
import time
from pathlib import Path
from urllib.parse import urlsplit

from hiqc.doctor import Check, checked, machine_checks
from hiqc.errors import HiqcError, fail

# A TCP connection to the head's GCS port, tried before Ray's own client (which retries for minutes).
ADDRESS_TIMEOUT_S = 10
# The most one node's checks may take (JAX's import and first compilations, an environment's build).
NODE_CHECKS_TIMEOUT_S = 300


def dataset_caches() -> dict[str, Path]:
    """The dataset caches a node writes, by name, as this node's environment places them."""
    from hiqc.data import ogbench_cache
    from orchestration.datasets import NODE_CACHE

    return {"OGBench dataset cache": ogbench_cache(), "hiqc dataset cache": NODE_CACHE}


def storage_check(storage: str, marker: str | None) -> Check:
    """The storage reachable and writable from this node; with `marker` (a file the driver wrote in a
    directory storage), that this node sees the driver's directory, not a directory of its own there."""
    from orchestration.storage import storage_for

    return checked(f"storage {storage}", lambda: storage_for(storage).check_from_node(marker))


def tracking_check(uri: str) -> Check:
    from orchestration.tracking import check_tracking_server, redact_uri

    def probe() -> str:
        check_tracking_server(uri, "--tracking-uri")
        return f"an MLflow server answers at {redact_uri(uri)}"

    return checked("tracking server", probe)


def node_checks(storage: str | None, marker: str | None, tracking_uri: str | None) -> list[Check]:
    """Every check of the node this runs on (a Ray task pinned to it, or this machine)."""
    checks = machine_checks(dataset_caches())
    if storage is not None:
        checks.append(storage_check(storage, marker))
    if tracking_uri is not None:
        checks.append(tracking_check(tracking_uri))
    return checks


def check_address_answers(address: str) -> None:
    """One line, quickly, when nothing listens at the head's HOST:PORT."""
    parts = urlsplit(address if "://" in address else f"ray://{address}")
    try:
        port = parts.port or 6379
    except ValueError:
        fail(f"--address: {address!r} is not HOST:PORT")
    try:
        socket.create_connection((parts.hostname or "", port), timeout=ADDRESS_TIMEOUT_S).close()
    except OSError as err:
        reason = f"no answer within {ADDRESS_TIMEOUT_S} s" if isinstance(err, TimeoutError) else err.strerror or err
        fail(
            f"--address: nothing answers at {address} ({reason}); give the Ray head's HOST:6379, reachable "
            f"from this machine"
        )


@contextlib.contextmanager
def storage_marker(storage: str | None):
    """For a directory storage, a marker file written there from this machine (its path), else None."""
    from orchestration import cluster
    from orchestration.storage import storage_for

    found = storage_for(storage) if storage is not None else None
    if found is None or not found.nodes_must_see:
        yield None
        return
    with contextlib.ExitStack() as stack:
        try:
            marker = str(stack.enter_context(cluster.marker_in(found.root)))
        except OSError:  # this machine cannot write it: each node's storage check says why, for that node
            marker = None
        yield marker


def cluster_lines(address: str, storage: str | None, tracking_uri: str | None) -> list[str]:
    """The cluster's lines: its token, then each node's checks, run as one Ray task pinned to each node."""
    import ray

    from orchestration import cluster

    check_address_answers(address)
    connection = contextlib.ExitStack()
    try:
        where = connection.enter_context(cluster.ray_connection(address))
    except HiqcError as err:
        return [Check("Ray token", False, str(err)).line("cluster")]
    lines = []
    with connection, storage_marker(storage) as marker:
        tasks = cluster.on_each_node(node_checks, storage, marker, tracking_uri)
        lines.append(Check("Ray token", True, f"accepted by the {where} ({len(tasks)} alive nodes)").line("cluster"))
        deadline = time.monotonic() + NODE_CHECKS_TIMEOUT_S
        for node, ref in tasks:
            label = f"node {cluster.node_label(node)}"
            try:
                checks = ray.get(ref, timeout=max(0.0, deadline - time.monotonic()))
            except ray.exceptions.GetTimeoutError:
                checks = [Check("checks", False, f"no answer within {NODE_CHECKS_TIMEOUT_S} s; is the node busy?")]
            except ray.exceptions.RayError as err:
                checks = [Check("checks", False, " ".join(str(err).split())[:500])]
            lines += [check.line(label) for check in checks]
    return lines


def cmd_doctor(args) -> int:
    from orchestration import cluster
    from orchestration.cli import checked_storage, checked_tracking_uri

    storage = checked_storage(args.storage) if args.storage is not None else None
    tracking_uri = checked_tracking_uri(args.tracking_uri)
    if args.address:
        lines = cluster_lines(cluster.check_ray_address(args.address, "--address"), storage, tracking_uri)
    else:
        checks = node_checks(storage, None, tracking_uri)
        lines = [check.line(f"this machine ({socket.gethostname()})") for check in checks]
    for line in lines:
        print(line, flush=True)
    return 1 if any(line.startswith("FAIL") for line in lines) else 0


def add_subcommands(subparsers) -> None:
    doctor = subparsers.add_parser(
        "doctor", help="check this machine (or every node of a Ray cluster) for training: one line per check"
    )
    doctor.add_argument("--address", default=None, help="a Ray cluster HOST:6379: run the checks on each of its nodes")
    doctor.add_argument("--storage", default=None, help="a sweep storage (directory or s3://BUCKET/PREFIX) to check")
    doctor.add_argument("--tracking-uri", dest="tracking_uri", default=None, help="an MLflow server to check")
    doctor.set_defaults(func=cmd_doctor)
