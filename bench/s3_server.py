"""moto's S3 server, with its buckets and objects kept on disk across a stop: what
`bench.local_cluster.ObjectStore` runs.

moto keeps every bucket and object in its process's memory and has no persistence option, so a stopped
`moto_server` comes back empty. This one, on SIGTERM, closes its listener and writes each bucket's
objects (their newest versions) under STATE_DIR, then exits; started again on STATE_DIR, it loads them
before it listens. Uploads in flight at the stop are lost, as with a store that crashes.

    python bench/s3_server.py PORT STATE_DIR
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
from pathlib import Path
from urllib.parse import quote, unquote

from moto.moto_server.threaded_moto_server import ThreadedMotoServer
from moto.s3.models import s3_backends

HOST = "127.0.0.1"
BUCKETS_FILE = "buckets.json"


def save(state: Path) -> None:
    """Every bucket (account, partition, region) in BUCKETS_FILE, each object in <bucket>/<quoted key>."""
    buckets = []
    for account, partitions in s3_backends.items():
        for partition, backend in partitions.items():
            for name, bucket in backend.buckets.items():
                buckets.append({"account": account, "partition": partition, "name": name, "region": bucket.region_name})
                directory = state / name
                directory.mkdir(parents=True, exist_ok=True)
                for key, value in bucket.keys.items():
                    (directory / quote(key, safe="")).write_bytes(value.value)
    (state / BUCKETS_FILE).write_text(json.dumps(buckets))


def load(state: Path) -> int:
    """The buckets and objects `save` wrote; returns how many objects."""
    if not (state / BUCKETS_FILE).is_file():
        return 0
    objects = 0
    for bucket in json.loads((state / BUCKETS_FILE).read_text()):
        backend = s3_backends[bucket["account"]][bucket["partition"]]
        backend.create_bucket(bucket["name"], bucket["region"])
        for path in (state / bucket["name"]).iterdir():
            backend.put_object(bucket["name"], unquote(path.name), path.read_bytes())
            objects += 1
    return objects


def serve(port: int, state: Path) -> None:
    stopping = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    objects = load(state)
    server = ThreadedMotoServer(HOST, port, verbose=False)
    server.start()
    print(f"S3 server listening on {HOST}:{port} with {objects} objects from {state}", flush=True)
    while not stopping.wait(1.0):
        pass
    # Not ThreadedMotoServer.stop(): it waits for the threads of idle keep-alive connections forever.
    server._server.socket.close()
    for path in state.glob("*"):
        for stored in path.iterdir() if path.is_dir() else ():
            stored.unlink()
    save(state)
    print(f"S3 server stopped; its objects saved in {state}", flush=True)
    os._exit(0)


if __name__ == "__main__":
    serve(int(sys.argv[1]), Path(sys.argv[2]))
