"""An S3-compatible object store, where a sweep's storage may be (`orchestration.storage.ObjectStorage`):
its locations `s3://BUCKET/KEY` (a `StoreLocation`, which offers the few `Path` operations a sweep uses:
`/`, `parent`, `name`, `is_file`, `read_text`, `write_text`), the copies between them and local files,
and the pyarrow filesystems that reach it. The store is the one `AWS_ENDPOINT_URL_S3` or
`AWS_ENDPOINT_URL` names (AWS itself when neither is set), with the credentials of the standard AWS chain
(environment, shared credentials file, instance role), which this module never reads, prints or records.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import uuid
from pathlib import Path

from hiqc.errors import fail

OBJECT_STORE_SCHEME = "s3"
ENDPOINT_VARIABLES = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")
CONNECT_TIMEOUT_S = 10.0
REQUEST_TIMEOUT_S = 60.0
STORE_ATTEMPTS = 3
# Ray Tune's checkpoints and experiment state (in the trials and the driver) are read and written with this
# many attempts, under AWS's standard backoff (random pauses, doubling up to 20 s): enough to ride out a
# store restarted under a running sweep. With pyarrow's three, every retried trial's restore failed at once
# while the store was down, each costing the trial one of its `max_failures` retries.
TUNE_STORE_ATTEMPTS = 10


def endpoint() -> str | None:
    return next((os.environ[name] for name in ENDPOINT_VARIABLES if os.environ.get(name)), None)


def store_options(endpoint_url: str | None, attempts: int) -> dict:
    """pyarrow's S3 filesystem options for the store at `endpoint_url` (AWS itself when None)."""
    from pyarrow import fs

    return {
        "endpoint_override": endpoint_url,
        "connect_timeout": CONNECT_TIMEOUT_S,
        "request_timeout": REQUEST_TIMEOUT_S,
        "retry_strategy": fs.AwsStandardS3RetryStrategy(max_attempts=attempts),
    }


@functools.lru_cache(maxsize=None)
def filesystem_for(endpoint_url: str | None):
    from pyarrow import fs

    return fs.S3FileSystem(**store_options(endpoint_url, STORE_ATTEMPTS))


def store_filesystem():
    """The pyarrow filesystem of the object store this process's environment names."""
    return filesystem_for(endpoint())


@functools.lru_cache(maxsize=None)
def tune_filesystem_for(endpoint_url: str | None):
    """The object store as Ray Tune's storage filesystem: patient (`TUNE_STORE_ATTEMPTS`), and pickled (to
    the trials) as this call, because pyarrow's own pickle of an S3 filesystem drops its retry strategy
    (pyarrow 26.0; apache/arrow issue 47348).
    It carries the endpoint but no credentials: each node uses its own AWS chain."""
    from pyarrow import fs

    class TuneObjectStore(fs.S3FileSystem):
        def __reduce__(self):
            return tune_filesystem_for, (endpoint_url,)

    return TuneObjectStore(**store_options(endpoint_url, TUNE_STORE_ATTEMPTS))


def tune_filesystem():
    """`tune_filesystem_for` the object store this process's environment names."""
    return tune_filesystem_for(endpoint())


@dataclasses.dataclass(frozen=True)
class StoreLocation:
    """A key (or key prefix) in the object store: `s3://BUCKET/KEY`."""

    uri: str

    def __str__(self) -> str:
        return self.uri

    def __truediv__(self, name: str) -> "StoreLocation":
        return StoreLocation(f"{self.uri}/{name}")

    @property
    def path(self) -> str:
        """`BUCKET/KEY`, the path pyarrow's S3 filesystem takes."""
        return self.uri.removeprefix(f"{OBJECT_STORE_SCHEME}://")

    @property
    def bucket(self) -> str:
        return self.path.split("/", 1)[0]

    @property
    def name(self) -> str:
        return self.uri.rsplit("/", 1)[-1]

    @property
    def parent(self) -> "StoreLocation":
        return StoreLocation(self.uri.rsplit("/", 1)[0]) if "/" in self.path else self

    def is_file(self) -> bool:
        from pyarrow import fs

        return store_filesystem().get_file_info(self.path).type == fs.FileType.File

    def read_bytes(self) -> bytes:
        with store_filesystem().open_input_stream(self.path) as stream:
            return stream.read()

    def read_text(self, encoding: str = "utf-8") -> str:
        return self.read_bytes().decode(encoding)

    def write_text(self, text: str, encoding: str = "utf-8") -> None:
        """Written whole: an object becomes visible only when its upload completes."""
        with store_filesystem().open_output_stream(self.path) as stream:
            stream.write(text.encode(encoding))

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing to do: an object store has no directories, only keys."""

    def upload(self, local: Path) -> None:
        """Copy the local file `local` to this key."""
        from pyarrow import fs

        fs.copy_files(
            str(local), self.path, source_filesystem=fs.LocalFileSystem(), destination_filesystem=store_filesystem()
        )

    def download(self, local: Path) -> None:
        """Copy this key's object to the local file `local`."""
        from pyarrow import fs

        fs.copy_files(
            self.path, str(local), source_filesystem=store_filesystem(), destination_filesystem=fs.LocalFileSystem()
        )


def check_reachable(root: StoreLocation, write: bool) -> None:
    """Before anything starts: the store answers, the bucket exists, and (with `write`) this machine may
    write under `root` (a probe object, written and deleted). Else one line saying which and what to
    check."""
    from pyarrow import fs

    store = store_filesystem()
    where = f"storage {root}" + (f" (endpoint {endpoint()})" if endpoint() else "")
    remedy = (
        "check the bucket name, AWS_ENDPOINT_URL (or AWS_ENDPOINT_URL_S3) for an S3-compatible store, "
        "and the AWS credentials (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, ~/.aws/credentials)"
    )
    try:
        if store.get_file_info(root.bucket).type == fs.FileType.NotFound:
            fail(f"{where}: the bucket {root.bucket!r} does not exist; create it, or {remedy}")
        if write:
            probe = root / f".hiqc-probe-{uuid.uuid4().hex}"
            probe.write_text("")
            store.delete_file(probe.path)
    except OSError as err:
        fail(f"{where} cannot be reached: {err}; {remedy}")
