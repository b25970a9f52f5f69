"""Environment variables set for a while: for the processes spawned meanwhile (they copy `os.environ`
when they start), or for a library that reads them at each call."""

from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def environment(values: dict[str, str]):
    """`os.environ` with `values` set, restored after."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
