"""Sweep storage on local disk against an S3-compatible object store on loopback (moto's server, which
the test extra installs): what a trial pays for its checkpoints and datasets when the cluster's
storage is `s3://`.

- Checkpoint: a paper-size HiQC train state (batch 1024, hidden 512x3, cube-double dimensions).
  save = serialize it (hiqc.checkpoint) and persist the checkpoint directory to the storage, as Ray
  Tune does for each report; restore = copy it back and deserialize.
- Dataset fetch on a node (orchestration.datasets.on_this_node): 1M rows of pointmaze and 5M rows of
  manipulation dimensions (synthetic arrays): cold (an empty node cache: download, checksum, rename)
  and warm (cached: the checksum check only).

    python -m bench.storage [--rounds 3] [--skip-5m]

moto keeps objects in memory and serves them from one Python process, so the object-store figures
are an upper bound on the per-request overhead, not a measure of a real store's bandwidth.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from bench import common

CHECKPOINT_ENV = "cube-double-play-v0"
DATASETS = (
    ("pointmaze 1M", "pointmaze-large-navigate-v0", 1_000_000),
    ("manipulation 5M", "cube-double-play-v0", 5_000_000),
)
BUCKET = "bench"


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_store(log: Path) -> subprocess.Popen:
    """moto's S3 server on a free loopback port, named to this process through AWS_ENDPOINT_URL."""
    port = free_port()
    process = subprocess.Popen(
        [str(Path(sys.executable).parent / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
    )
    os.environ.update(
        AWS_ENDPOINT_URL=f"http://127.0.0.1:{port}",
        AWS_ACCESS_KEY_ID="bench",
        AWS_SECRET_ACCESS_KEY="bench",
        AWS_DEFAULT_REGION="us-east-1",
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/moto-api/", timeout=2)
            break
        except OSError:
            time.sleep(0.3)
    from pyarrow import fs

    fs.S3FileSystem(endpoint_override=os.environ["AWS_ENDPOINT_URL"], allow_bucket_creation=True).create_dir(BUCKET)
    return process


def storages(scratch: Path) -> dict:
    """(pyarrow filesystem, root path) of each storage compared."""
    from pyarrow import fs

    from orchestration.object_store import store_filesystem

    return {
        "local disk": (fs.LocalFileSystem(), str(scratch / "storage")),
        "object store": (store_filesystem(), f"{BUCKET}/storage"),
    }


def checkpoint_rows(scratch: Path, rounds: int) -> list[dict]:
    from pyarrow import fs

    from bench.train_throughput import build_agent
    from hiqc import checkpoint
    from hiqc.train import init_state

    agent = build_agent("hiqc", "paper", CHECKPOINT_ENV, common.env_dims(CHECKPOINT_ENV))
    state = init_state(agent, 0)
    local = fs.LocalFileSystem()
    times = {name: {"save": [], "restore": []} for name in storages(scratch)}
    size = 0
    for index in range(rounds):
        for name, (filesystem, root) in storages(scratch).items():
            trial_dir, restored_dir = scratch / f"trial-{index}", scratch / f"restored-{index}"
            target = f"{root}/checkpoint_{index:06d}"
            started = time.perf_counter()
            path = checkpoint.save(trial_dir / "checkpoint", state, {"step": index})
            fs.copy_files(str(trial_dir), target, source_filesystem=local, destination_filesystem=filesystem)
            times[name]["save"].append(time.perf_counter() - started)
            size = path.stat().st_size
            started = time.perf_counter()
            fs.copy_files(target, str(restored_dir), source_filesystem=filesystem, destination_filesystem=local)
            restored, _ = checkpoint.restore(restored_dir / "checkpoint", state)
            restored.params  # noqa: B018  (restored to device arrays)
            times[name]["restore"].append(time.perf_counter() - started)
            shutil.rmtree(trial_dir)
            shutil.rmtree(restored_dir)
    return [
        {
            "what": "HiQC paper-size checkpoint",
            "storage": name,
            "mib": common.mib(size),
            "save_s": statistics.median(found["save"]),
            "restore_s": statistics.median(found["restore"]),
        }
        for name, found in times.items()
    ]


def copy_into_cache(directory: Path, cache: Path) -> None:
    import json

    from hiqc.data.cache import fetch_verified

    checksums = json.loads((directory / "checksums.json").read_text())
    for name, sha256 in checksums.items():
        fetch_verified(cache / name, sha256, lambda temporary, name=name: shutil.copyfile(directory / name, temporary))


def dataset_rows(scratch: Path, rounds: int, skip_5m: bool) -> list[dict]:
    from orchestration import datasets, object_store

    rows = []
    for label, dataset_id, rows_count in DATASETS:
        if skip_5m and rows_count > 1_000_000:
            continue
        source = scratch / label.replace(" ", "-")
        source.mkdir()
        arrays = common.synthetic_arrays(rows_count, *common.env_dims(dataset_id))
        files = []
        for split in ("", "-val"):
            files.append(source / f"{dataset_id}{split}.npz")
            np.savez(files[-1], **arrays)
        del arrays
        size = sum(path.stat().st_size for path in files)
        targets = {
            "local disk": scratch / "storage" / "data" / label.replace(" ", "-"),
            "object store": object_store.StoreLocation(f"s3://{BUCKET}/storage/data/{label.replace(' ', '-')}"),
        }
        for name, location in targets.items():
            started = time.perf_counter()
            datasets.publish(files, location)
            publish_s = time.perf_counter() - started
            cold, warm = [], []
            for _ in range(rounds):
                datasets.NODE_CACHE = scratch / "node-cache"
                shutil.rmtree(datasets.NODE_CACHE, ignore_errors=True)
                # Trials read directory storage in place; its row is the same fetch into a node cache with
                # a local copy, the floor of what a fetch can cost.
                fetch = (
                    (lambda: datasets.on_this_node(str(location)))
                    if name == "object store"
                    else (lambda: copy_into_cache(location, datasets.NODE_CACHE / "local"))
                )
                started = time.perf_counter()
                fetch()
                cold.append(time.perf_counter() - started)
                started = time.perf_counter()
                fetch()
                warm.append(time.perf_counter() - started)
            rows.append(
                {
                    "what": f"dataset {label} rows",
                    "storage": name,
                    "mib": common.mib(size),
                    "publish_s": publish_s,
                    "fetch_cold_s": statistics.median(cold),
                    "fetch_warm_s": statistics.median(warm),
                }
            )
        shutil.rmtree(source)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--skip-5m", action="store_true", help="leave out the 5M-row dataset")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="hiqc-bench-storage-") as scratch_dir:
        scratch = Path(scratch_dir)
        store = start_store(scratch / "moto.log")
        try:
            rows = checkpoint_rows(scratch, args.rounds) + dataset_rows(scratch, args.rounds, args.skip_5m)
        finally:
            store.terminate()
            store.wait()
    common.print_table(
        rows,
        [
            ("what", "what", ""),
            ("storage", "storage", ""),
            ("mib", "MiB", ".1f"),
            ("save_s", "save s", ".3f"),
            ("restore_s", "restore s", ".3f"),
            ("publish_s", "publish s", ".2f"),
            ("fetch_cold_s", "fetch cold s", ".2f"),
            ("fetch_warm_s", "fetch warm s", ".2f"),
        ],
    )
    path = common.write_results(
        "storage", {"rounds": args.rounds, "store": "moto (S3-compatible) on 127.0.0.1", "rows": rows}, args.out
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
