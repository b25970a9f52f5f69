"""A sweep's datasets on every node of the cluster.

The driver writes each generated dataset once, into the sweep's `data/` directory, with a
`checksums.json` (the SHA-256 of each file). The checksums are written last, so they also say that the
files are complete. With the spec's `stage_datasets`, the driver also copies there the files of every
other environment (from its own OGBench cache or from their directory), for clusters whose workers
have no internet access.

A trial reads a dataset in directory storage where it is: every node sees that directory, which the
driver checks before any trial starts. From an object store, the trial fetches the dataset into its
node's cache (`~/.cache/hiqc/datasets`). The fetch runs under a file lock, checks the checksum and
renames the file into place (`hiqc.data.cache`). Datasets from the OGBench source download into each
node's OGBench cache, also under a lock.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from hiqc.errors import HiqcError, fail
from hiqc.schema import DATASET_CONTEXT, DATASET_CONTEXT_TAG, DATASET_DIGEST_LENGTH
from orchestration.object_store import StoreLocation
from orchestration.spec import Environment
from orchestration.storage import storage_for
from orchestration.sweep import Sweep, generation_size

CHECKSUMS_FILE = "checksums.json"
NODE_CACHE = Path("~/.cache/hiqc/datasets").expanduser()


def source_directory(env: Environment) -> Path | None:
    """Where `env`'s files are found on the driver (None: its OGBench cache); generated ones excepted."""
    return Path(env.directory).expanduser().absolute() if env.source == "directory" else None


def check_sources(sweep: Sweep) -> None:
    """Before anything starts: the files of every environment that is not generated are there on the
    driver (OGBench ones are downloaded into its cache when missing and the network allows), else a
    one-line error."""
    from hiqc.data import find_dataset_files

    for env in sweep.spec.environments:
        if env.source != "generate":
            find_dataset_files(env.id, source_directory(env))


def prepare(sweep: Sweep, workers: int) -> None:
    """Write into the sweep's storage every dataset the trials read from there (generated, or staged),
    once per sweep: a dataset whose checksums are there already is kept."""
    from hiqc.data import dataset_paths, find_dataset_files
    from hiqc.data.generate import generate

    for env in sweep.spec.environments:
        location = sweep.dataset_dir(env)
        if location is None or location == source_directory(env) or (location / CHECKSUMS_FILE).is_file():
            continue
        if env.source != "generate":
            print(f"staging {env.id} into {location}", flush=True)
            publish(list(find_dataset_files(env.id, source_directory(env))), location)
            continue
        with tempfile.TemporaryDirectory(prefix="hiqc-generated-") as scratch:
            # In directory storage the files are generated in place (a rerun keeps files already there).
            directory = sweep.storage.local_directory(location) or Path(scratch)
            files = list(dataset_paths(env.id, directory))
            if not all(path.is_file() for path in files):
                episodes, episode_steps = generation_size(env)
                print(f"generating {env.id} ({episodes} episodes x {episode_steps} steps) into {location}", flush=True)
                generate(
                    env.id,
                    directory,
                    num_episodes=episodes,
                    episode_steps=episode_steps,
                    seed=env.data_seed,
                    workers=workers,
                    progress=True,
                )
            publish(files, location)


def publish(files: list[Path], location: Path | StoreLocation) -> None:
    """The local `files` in `location`, with their checksums written last."""
    from hiqc.data.cache import sha256_of

    storage = storage_for(location)
    checksums = {}
    for path in files:
        checksums[path.name] = sha256_of(path)
        storage.put_file(path, location / path.name)
    storage.write_text(location / CHECKSUMS_FILE, json.dumps(checksums, indent=2, sort_keys=True) + "\n")


def checksums(sweep: Sweep, env: Environment) -> tuple[str, dict[str, str]]:
    """Where the driver finds `env`'s files, and their SHA-256 by file name: as published with them in
    the sweep's storage, else computed from the files."""
    from hiqc.data import find_dataset_files
    from hiqc.data.cache import sha256_of

    location = sweep.dataset_dir(env)
    if location is not None and (location / CHECKSUMS_FILE).is_file():
        return str(location), json.loads((location / CHECKSUMS_FILE).read_text())
    files = find_dataset_files(env.id, location, download=False)
    return str(files[0].parent), {path.name: sha256_of(path) for path in files}


def node_cache_for(location: StoreLocation) -> Path:
    digest = hashlib.sha256(location.uri.encode()).hexdigest()[:16]
    return NODE_CACHE / f"{location.name}-{digest}"


def on_this_node(dataset_dir: str | None) -> str | None:
    """The trial's `dataset_dir` as this node reads it: a dataset in an object store is fetched into the
    node's cache (once per node, checked against its checksums); anything else is read where it is.
    A dataset that cannot be fetched is a one-line error naming it."""
    storage = storage_for(dataset_dir) if dataset_dir is not None else None
    if storage is None or storage.nodes_must_see:  # a directory every node sees is read where it is
        return dataset_dir
    from hiqc.data.cache import fetch_verified

    location = storage.root
    local = node_cache_for(location)
    try:
        checksums = json.loads((location / CHECKSUMS_FILE).read_text())
        for name, sha256 in sorted(checksums.items()):
            if fetch_verified(local / name, sha256, (location / name).download):
                print(f"fetched {location / name} into {local}", flush=True)
    except HiqcError as err:
        fail(f"dataset {location}: cannot be fetched into {local}: {err}")
    except OSError as err:
        fail(f"dataset {location}: cannot be fetched into {local}: {file_error_reason(err, local)}")
    except ValueError as err:
        fail(f"dataset {location}: cannot be fetched into {local}: {type(err).__name__}: {err}")
    return str(local)


def file_error_reason(err: OSError, directory: Path) -> str:
    """One reason for a failed fetch into `directory`: for an error of the node's filesystem, the system's
    words for its number (pyarrow's message says it twice: "[Errno 28] Error writing bytes to file.
    Detail: [errno 28] No space left on device") and, when that filesystem is full, its free space; an
    error of the store (which has no number) as it was raised."""
    if err.errno is None:
        return f"{type(err).__name__}: {err}"
    reason = os.strerror(err.errno) + (f": {err.filename}" if err.filename else "")
    if err.errno == errno.ENOSPC:
        existing = next(path for path in (directory, *directory.parents) if path.exists())
        reason += f" ({shutil.disk_usage(existing).free:,} bytes free on the filesystem of the node's dataset cache)"
    return reason


@dataclasses.dataclass(frozen=True)
class DatasetRecord:
    """What a run trained on, as an MLflow dataset input: the dataset id, where its files came from (a
    JSON description) and a digest of their contents."""

    name: str
    source_type: str  # ogbench, generated or directory
    source: str
    digest: str

    def as_input(self):
        from mlflow.entities import Dataset, DatasetInput, InputTag

        return DatasetInput(
            Dataset(self.name, self.digest, self.source_type, self.source),
            tags=[InputTag(DATASET_CONTEXT_TAG, DATASET_CONTEXT)],
        )


def dataset_record(
    dataset_id: str, source_type: str, location: str, checksums: dict[str, str], **source: Any
) -> DatasetRecord:
    """The record of a dataset whose files (train and validation split) are in `location`, from their
    SHA-256 checksums by file name."""
    digest = hashlib.sha256(json.dumps(checksums, sort_keys=True).encode()).hexdigest()
    description = json.dumps({"location": location, "files": sorted(checksums), **source}, sort_keys=True)
    return DatasetRecord(dataset_id, source_type, description, digest[:DATASET_DIGEST_LENGTH])


def records(sweep: Sweep) -> dict[str, DatasetRecord]:
    """What each environment's runs train on (after the datasets are prepared), by dataset id."""
    records = {}
    for env in sweep.spec.environments:
        location, files = checksums(sweep, env)
        if env.source == "generate":
            episodes, episode_steps = generation_size(env)
            records[env.id] = dataset_record(
                env.id,
                "generated",
                location,
                files,
                episodes=episodes,
                episode_steps=episode_steps,
                seed=env.data_seed,
            )
        else:
            records[env.id] = dataset_record(env.id, env.source, location, files)
    return records
