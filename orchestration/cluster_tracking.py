"""`hiqc tracking serve`: the MLflow tracking server of a cluster.

Its backend store is PostgreSQL, which takes the writes of many trials at once (SQLite takes one
writer). It proxies the artifacts (`--serve-artifacts`), so the trials need only its URL: they never
reach the artifact store themselves. The database password comes from PostgreSQL's own environment
(PGPASSWORD, or a password file: ~/.pgpass, PGPASSFILE). The URI never holds it: a URI shows in the
process list and in MLflow's log. Clients pass the server's own credentials, if it has any, in
MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from urllib.parse import urlsplit

from hiqc.errors import fail
from orchestration.storage import is_object_store, storage_problem

BACKEND_SCHEMES = ("postgresql", "postgresql+psycopg")
DEFAULT_PORT = 5000
DEFAULT_WORKERS = 2
CONNECT_TIMEOUT_S = 10
# Each server process takes at most this many requests at once (the thread pool of MLflow 3's ASGI-to-WSGI
# bridge, anyio's default), and a metric write (MLflow 3.18's SqlAlchemyStore.log_batch; no upstream issue
# found) holds two database connections at once. A pool smaller than the requests in flight plus one can
# deadlock: every request holds one connection and waits for a second, until the pool's timeout fails them
# all. So each process's pool can open one connection more than it takes requests, and keeps a few of them open.
REQUESTS_PER_WORKER = 40
CONNECTIONS_PER_WORKER = REQUESTS_PER_WORKER + 1
CONNECTIONS_KEPT = 8


def backend_store_problem(uri: str) -> str | None:
    """Why `uri` is not a PostgreSQL backend store this command takes, or None. Never repeats the URI."""
    parts = urlsplit(uri)
    if parts.scheme not in BACKEND_SCHEMES or not parts.hostname or not parts.path.strip("/"):
        return "expected postgresql://[USER@]HOST[:PORT]/DATABASE"
    if parts.password is not None:
        return (
            "holds a password, which would show in the process list and the server's log; set PGPASSWORD "
            "or put it in ~/.pgpass (or the file PGPASSFILE names) instead"
        )
    return None


def artifacts_destination(destination: str) -> str:
    """An object-store URI, or a directory made absolute (the server resolves it against its own cwd)."""
    if is_object_store(destination):
        if (problem := storage_problem(destination)) is not None:
            fail(f"--artifacts-destination: {problem}")
        return destination
    return str(Path(destination).expanduser().absolute())


def pool_settings() -> dict[str, str]:
    """The environment of the server's processes that sizes their connection pools."""
    return {
        "MLFLOW_SQLALCHEMYSTORE_POOL_SIZE": str(CONNECTIONS_KEPT),
        "MLFLOW_SQLALCHEMYSTORE_MAX_OVERFLOW": str(CONNECTIONS_PER_WORKER - CONNECTIONS_KEPT),
    }


def check_backend_store(uri: str, workers: int) -> None:
    """The database answers, and takes as many connections as the server's pools may open (before
    MLflow's server, whose failure would be a long traceback in its log)."""
    import sqlalchemy

    engine = sqlalchemy.create_engine(uri, connect_args={"connect_timeout": CONNECT_TIMEOUT_S})
    try:
        with engine.connect() as connection:
            allowed = int(connection.execute(sqlalchemy.text("SHOW max_connections")).scalar())
            reserved = int(connection.execute(sqlalchemy.text("SHOW superuser_reserved_connections")).scalar())
    except sqlalchemy.exc.SQLAlchemyError as err:
        reason = " ".join(str(getattr(err, "orig", None) or err).split())
        fail(f"--backend-store: PostgreSQL at {urlsplit(uri).hostname} cannot be used: {reason}")
    finally:
        engine.dispose()
    needed = workers * CONNECTIONS_PER_WORKER
    if needed > allowed - reserved:
        fail(
            f"--workers: {workers} server processes may open {needed} connections to PostgreSQL at "
            f"{urlsplit(uri).hostname}, which takes {allowed - reserved} (max_connections {allowed}, "
            f"{reserved} reserved); lower --workers to {max(1, (allowed - reserved) // CONNECTIONS_PER_WORKER)} "
            f"or raise max_connections"
        )


def server_command(backend_store: str, artifacts: str, host: str, port: int, workers: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "mlflow",
        "server",
        "--backend-store-uri",
        backend_store,
        "--artifacts-destination",
        artifacts,
        "--serve-artifacts",
        "--host",
        host,
        "--port",
        str(port),
        "--workers",
        str(workers),
    ]


def cmd_serve(args) -> int:
    if (problem := backend_store_problem(args.backend_store)) is not None:
        fail(f"--backend-store: {problem}")
    if not 0 < args.port < 65536:
        fail(f"--port: expected a TCP port 1-65535, got {args.port}")
    if args.workers < 1:
        fail(f"--workers: expected 1 or more, got {args.workers}")
    artifacts = artifacts_destination(args.artifacts_destination)
    check_backend_store(args.backend_store, args.workers)
    print(
        f"MLflow tracking server on http://{args.host}:{args.port} (backend store PostgreSQL "
        f"{urlsplit(args.backend_store).hostname}{urlsplit(args.backend_store).path}, artifacts {artifacts}); "
        f"point sweeps at it with mlflow.tracking_uri: http://{args.host}:{args.port}",
        flush=True,
    )
    # The server's background job runner serves MLflow's GenAI features, which a sweep does not use.
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **pool_settings()}
    # Replaced by the server: a signal to this command (Ctrl-C, a supervisor's SIGTERM) reaches it directly.
    command = server_command(args.backend_store, artifacts, args.host, args.port, args.workers)
    os.execve(command[0], command, env)


def add_subcommands(subparsers) -> None:
    tracking = subparsers.add_parser("tracking", help="the MLflow tracking server of a cluster")
    commands = tracking.add_subparsers(dest="tracking_command", required=True)
    serve = commands.add_parser("serve", help="run an MLflow tracking server on PostgreSQL with proxied artifacts")
    serve.add_argument(
        "--backend-store",
        dest="backend_store",
        required=True,
        help="postgresql://[USER@]HOST[:PORT]/DATABASE (its password from PGPASSWORD or ~/.pgpass)",
    )
    serve.add_argument(
        "--artifacts-destination",
        dest="artifacts_destination",
        required=True,
        help="where the server keeps the artifacts: a directory, or s3://BUCKET/PREFIX",
    )
    serve.add_argument(
        "--host",
        default="127.0.0.1",
        help="the address to listen on (default 127.0.0.1; on a cluster, one the nodes reach)",
    )
    serve.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"default {DEFAULT_PORT}")
    serve.add_argument(
        "--workers",
        type=int,
        default=DEFAULT_WORKERS,
        help=f"server processes taking requests (default {DEFAULT_WORKERS})",
    )
    serve.set_defaults(func=cmd_serve)
