"""Where a sweep keeps its files: a directory (local, or a shared filesystem mounted on every node), or
a prefix in an S3-compatible object store, `s3://BUCKET/PREFIX`, that every node reaches.

`storage_for` is the one place that tells the two apart. It gives a `DirectoryStorage` or an
`ObjectStorage`, and everything else asks that object: the checks before a sweep reads or writes there,
Ray Tune's storage, where the driver's lock is, whether every node must see it, whether its sweeps may
track to an embedded server, how a sweep's files are written there, and the sweeps it holds. A sweep's
locations are a `pathlib.Path` in a directory and an `orchestration.object_store.StoreLocation` in an
object store, which offers the few `Path` operations a sweep uses.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
from pathlib import Path
from urllib.parse import urlsplit

from hiqc.errors import fail
from orchestration.embedded_tracking import EmbeddedTracking
from orchestration.object_store import OBJECT_STORE_SCHEME, StoreLocation, check_reachable, tune_filesystem

# Drivers of object-store sweeps keep their lock here (the store has no file locks).
DRIVER_LOCKS = Path("~/.cache/hiqc/driver-locks").expanduser()


def storage_problem(text: str) -> str | None:
    """Why `text` is neither a directory path nor an object-store URI, or None."""
    parts = urlsplit(text)
    if not parts.scheme:
        return None
    if parts.scheme != OBJECT_STORE_SCHEME:
        return f"expected a directory path or an object-store URI s3://BUCKET/PREFIX, got the scheme {parts.scheme!r}"
    if "@" in parts.netloc:
        return (
            "holds credentials, and the spec is logged with every run; the AWS credentials come from the "
            "standard chain (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, ~/.aws/credentials, an instance role)"
        )
    if not parts.netloc or parts.query or parts.fragment:
        return "expected s3://BUCKET/PREFIX (a bucket name, then an optional key prefix)"
    return None


def is_object_store(text: str | Path) -> bool:
    return urlsplit(str(text)).scheme == OBJECT_STORE_SCHEME


def storage_for(text: str | Path) -> DirectoryStorage | ObjectStorage:
    """The storage `text` names (a directory path, made absolute, or an object-store URI)."""
    if is_object_store(text):
        return ObjectStorage(StoreLocation(str(text).rstrip("/")))
    return DirectoryStorage(Path(text).expanduser().absolute())


def depends_on_working_directory(text: str) -> bool:
    """Whether `text` is a relative directory path, which names another directory from another cwd."""
    return not (is_object_store(text) or text.startswith("~") or Path(text).is_absolute())


def write_text_atomically(path: Path, text: str) -> None:
    """`text` in the local file `path`, replacing what was there; a reader sees the old text or the new,
    whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(text)
    temporary.replace(path)


@dataclasses.dataclass(frozen=True)
class Storage:
    """What both kinds of storage have: the root their sweeps' directories are in, which names them."""

    root: Path | StoreLocation

    def __str__(self) -> str:
        return str(self.root)


class DirectoryStorage(Storage):
    """Sweeps in the directory `root`: every node must see it at the same path (the driver checks), and
    the sweeps there may track to an embedded server over an SQLite file in their directory."""

    nodes_must_see = True
    embedded_tracking_allowed = True
    # The driver's lock is in the sweep directory: whoever sees the sweep sees whether a driver runs it.
    lock_with_sweep = True

    def check_readable(self) -> None:
        """Nothing to check: a sweep that is not there is said where its files are looked for."""

    def check_writable(self, directory: Path) -> None:
        """Before anything starts: the sweep directory `directory` can be created and written."""
        from hiqc.data.cache import unwritable_reason

        if (reason := unwritable_reason(directory)) is not None:
            fail(
                f"storage: cannot create or write the sweep directory {directory} ({reason}); "
                f"set storage (or --storage) to a writable directory"
            )

    def check_from_node(self, marker: str | None) -> str:
        """`hiqc doctor`'s check on one node: the directory is writable there, and (with `marker`, a file
        the driver's machine wrote in it) it is the directory the driver writes, not one of the node's
        own. Returns what was found."""
        if marker is not None and not Path(marker).is_file():
            fail(
                f"this node does not see the directory {self.root} that the driver's machine writes (a file written "
                f"there is not here); give storage an object-store URI s3://BUCKET/PREFIX, or a shared filesystem "
                f"mounted at the same path on every node"
            )
        from hiqc.data.cache import unwritable_reason

        if (reason := unwritable_reason(self.root)) is not None:
            fail(f"cannot create or write {self.root} ({reason}); give storage a writable directory")
        return "writable" + (", the directory the driver writes" if marker else "")

    def tune_storage(self, directory: Path) -> tuple[str, None]:
        """Ray Tune's (storage_path, storage_filesystem) for the sweep in `directory`."""
        return str(directory), None

    def driver_lock_path(self, directory: Path, name: str) -> Path:
        """The driver lock file `name` of the sweep in `directory`: in the directory itself."""
        return directory / name

    def local_directory(self, location: Path) -> Path:
        """`location` as a directory of this machine's filesystem: itself."""
        return location

    def write_text(self, location: Path, text: str) -> None:
        """`text` at `location`, replacing what was there; a reader sees the old text or the new, whole."""
        write_text_atomically(location, text)

    def put_file(self, local: Path, location: Path) -> None:
        """The local file `local` at `location` (nothing to do when it is there already), whole once
        it has its name."""
        if location == local:
            return
        location.parent.mkdir(parents=True, exist_ok=True)
        partial = location.with_name(f".{location.name}.part")
        shutil.copyfile(local, partial)
        partial.replace(location)

    def embedded_tracking(self, directory: Path, last_server: str | None = None) -> EmbeddedTracking:
        """The embedded tracking of the sweep in `directory` (`last_server`: see `EmbeddedTracking`)."""
        return EmbeddedTracking(directory, last_server)

    def embedded_stores(self) -> list[EmbeddedTracking]:
        """The embedded tracking of every sweep here that has recorded runs in one, by sweep name."""
        return EmbeddedTracking.every_one_under(self.root)


class ObjectStorage(Storage):
    """Sweeps under the object-store prefix `root`: every node reaches it itself, it has no file locks
    (the driver's lock is on its machine), and its sweeps track to a server every node reaches (an SQLite
    file on the driver would not be, and could not be read by `hiqc sweep status` from another machine)."""

    nodes_must_see = False
    embedded_tracking_allowed = False
    lock_with_sweep = False

    def check_readable(self) -> None:
        """Before a sweep is read: the store answers and its bucket exists, else one line."""
        check_reachable(self.root, write=False)

    def check_writable(self, directory: StoreLocation) -> None:
        """Before anything starts: the store answers and takes writes under the storage, else one line."""
        check_reachable(self.root, write=True)

    def check_from_node(self, marker: str | None) -> str:
        """`hiqc doctor`'s check on one node: the store answers it and takes its writes."""
        check_reachable(self.root, write=True)
        return "answers and takes writes"

    def tune_storage(self, directory: StoreLocation):
        """Ray Tune's (storage_path, storage_filesystem) for the sweep in `directory`: its path in the store,
        with the store's filesystem (whose endpoint every trial then uses)."""
        return directory.path, tune_filesystem()

    def driver_lock_path(self, directory: StoreLocation, name: str) -> Path:
        """The driver lock file `name` of the sweep in `directory`, on this machine: it keeps out a second
        driver of this machine only."""
        return DRIVER_LOCKS / f"{hashlib.sha256(directory.uri.encode()).hexdigest()[:16]}-{name}"

    def local_directory(self, location: StoreLocation) -> None:
        """None: no location in the store is a directory of this machine."""
        return None

    def write_text(self, location: StoreLocation, text: str) -> None:
        """`text` at `location`, whole: an object becomes visible only when its upload completes."""
        location.write_text(text)

    def put_file(self, local: Path, location: StoreLocation) -> None:
        """The local file `local` at `location`, whole once its upload completes."""
        location.upload(local)

    def embedded_tracking(self, directory: StoreLocation, last_server: str | None = None) -> None:
        """None: an object-store sweep tracks to a server."""
        return None

    def embedded_stores(self) -> list[EmbeddedTracking]:
        """None has one: the sweeps here track to servers."""
        return []
