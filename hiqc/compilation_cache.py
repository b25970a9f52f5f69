"""JAX's persistent compilation cache, shared by the processes of a machine."""

from __future__ import annotations

import os
from pathlib import Path

import jax

DEFAULT_COMPILATION_CACHE = "~/.cache/hiqc/jax"


def enable_compilation_cache(directory: str | Path | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache, so that a process compiling what an earlier one
    compiled (trial 2 onward of a method on a sweep worker) loads the executables from disk.

    `directory` defaults to $HIQC_COMPILATION_CACHE, else ~/.cache/hiqc/jax (keep it node-local: the
    cache is trusted code). `HIQC_COMPILATION_CACHE=off` turns it off. Without `directory`, a cache
    directory the caller already configured in JAX is kept. Returns the directory in use, or None.
    """
    if directory is None:
        if jax.config.jax_compilation_cache_dir:
            return Path(jax.config.jax_compilation_cache_dir)
        directory = os.environ.get("HIQC_COMPILATION_CACHE", DEFAULT_COMPILATION_CACHE)
        if directory.strip().lower() in ("", "off", "0", "false", "none"):
            return None
    path = Path(directory).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Every executable, however quick to compile. JAX's default threshold (1 s) would skip the policy,
    # validation and sampler executables, and any threshold skips the ops that run eagerly one at a time:
    # initializing a HiQC train state compiles over a hundred of them, which the next trial on the node
    # then loads (docs/performance.md, "Compile once", has what they cost).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path
