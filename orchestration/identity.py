"""What a run computes, as one hash: its identity (docs/tracking.md, "Identity").

A run's identity hashes its method and dataset id, the dataset's content, its fully resolved config
(registry defaults, domain values, every override and grid value, training length, batch, evaluation
episodes and interval), its seed and the source of the `hiqc/` package. The sweep's name is not in it,
nor where the dataset's files are: two sweeps asking for the same computation give the same identity.
A change to orchestration, dashboards, tests or docs keeps every identity; a change to the library
changes all of them. `reuse: any-code` matches runs on the identity without the source hash.

The run key (`orchestration.sweep.run_key`) stays what it was: it finds a run again within its sweep,
so runs recorded before identities existed still resume under it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import hiqc
from hiqc.schema import ANY_CODE_IDENTITY_TAG, RUN_IDENTITY_TAG
from orchestration.spec import Environment
from orchestration.sweep import RunSpec, Sweep, generation_size

LIBRARY_DIRECTORY = Path(hiqc.__file__).resolve().parent
# Keys of a run's config that say where things are, not what is computed.
LOCATION_KEYS = ("dataset_dir",)


def library_source_hash(directory: Path = LIBRARY_DIRECTORY) -> str:
    """The SHA-256 of the library's source: every file of the package directory (compiled bytecode
    aside), by its path inside it and its bytes."""
    digest = hashlib.sha256()
    files = sorted(
        path
        for path in directory.rglob("*")
        if path.is_file() and "__pycache__" not in path.parts and path.suffix != ".pyc"
    )
    for path in files:
        digest.update(path.relative_to(directory).as_posix().encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()


def dataset_content(sweep: Sweep, env: Environment) -> dict[str, Any]:
    """What identifies the content of `env`'s dataset: a generated one's generation parameters and seed;
    files in a directory, their SHA-256s; an OGBench one, its published dataset id, which names one file
    (decisions: dataset content in an identity)."""
    if env.source == "generate":
        episodes, episode_steps = generation_size(env)
        return {"generated": {"episodes": episodes, "episode_steps": episode_steps, "seed": env.data_seed}}
    if env.source == "directory":
        from orchestration.datasets import checksums

        return {"files": checksums(sweep, env)[1]}
    return {"ogbench": env.id}


def run_identity(run: RunSpec, dataset: dict[str, Any], library: str | None) -> str:
    """The identity of `run` on a dataset of content `dataset`; `library` is the library's source hash
    (None: the identity without it, which `reuse: any-code` matches on)."""
    computed = {
        "method": run.method,
        "dataset": run.env,
        "content": dataset,
        "config": {key: value for key, value in run.config.items() if key not in LOCATION_KEYS},
        "seed": run.seed,
    }
    if library is not None:
        computed["library"] = library
    return hashlib.sha256(json.dumps(computed, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


@dataclasses.dataclass(frozen=True)
class Identity:
    """A run's identity, with and without the library's source hash."""

    library: str
    any_code: str

    def tags(self) -> dict[str, str]:
        return {RUN_IDENTITY_TAG: self.library, ANY_CODE_IDENTITY_TAG: self.any_code}

    def under(self, policy: str) -> tuple[str, str]:
        """The tag and value that say the same computation under reuse `policy` (`never` compares
        as `library` does: a run continued by other code would mix two computations)."""
        if policy == "any-code":
            return ANY_CODE_IDENTITY_TAG, self.any_code
        return RUN_IDENTITY_TAG, self.library


def sweep_identities(sweep: Sweep, library_directory: Path = LIBRARY_DIRECTORY) -> dict[str, Identity]:
    """Every run's identity, by run key."""
    library = library_source_hash(library_directory)
    contents = {env.id: dataset_content(sweep, env) for env in sweep.spec.environments}
    return {
        run.key: Identity(run_identity(run, contents[run.env], library), run_identity(run, contents[run.env], None))
        for run in sweep.runs
    }
