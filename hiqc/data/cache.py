"""Files fetched into a node-local cache, safely under concurrency and failure.

Several trials start on one node at once and all need the same dataset. Under a file lock, the first
fetches it and the others wait and then find it there. A file is written under a temporary name and
renamed into place, so no reader ever sees a partial one. A file already in place is checked against
its SHA-256 first, so a partial or corrupt file left by anything else is replaced.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from hiqc.errors import fail

HASH_CHUNK_BYTES = 1 << 22


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while chunk := file.read(HASH_CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


def unwritable_reason(directory: Path) -> str | None:
    """Why files cannot be created in `directory` (created when missing), or None."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as err:
        return err.strerror or str(err)
    return None


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Held by one process of the node at a time (and released with its process, however that ends).
    The lock file stays: removing it would let a waiter and a newcomer lock two different files."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def lock_path_for(path: Path) -> Path:
    return path.with_name(f".{path.name}.lock")


def fetch_verified(destination: Path, sha256: str, copy: Callable[[Path], None]) -> bool:
    """Make `destination` a file whose SHA-256 is `sha256`: kept if it already is, else written by
    `copy(temporary_path)` and renamed into place. Returns whether it was fetched. A fetched copy with
    another checksum is a one-line error, and leaves nothing behind."""
    with file_lock(lock_path_for(destination)):
        if destination.is_file() and sha256_of(destination) == sha256:
            return False
        temporary = destination.with_name(f".{destination.name}.{os.getpid()}.part")
        try:
            copy(temporary)
            fetched = sha256_of(temporary)
            if fetched != sha256:
                fail(
                    f"{destination.name}: the fetched copy has SHA-256 {fetched}, not the {sha256} recorded with "
                    f"the stored file; the stored file is damaged or was replaced"
                )
            os.replace(temporary, destination)
        finally:
            temporary.unlink(missing_ok=True)
    return True
