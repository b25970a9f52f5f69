"""OGBench datasets: ids, where their files are found, and reading them (`hiqc.data.dataset` puts them
on the device; it imports JAX, so this module does not)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hiqc.data.cache import file_lock
from hiqc.errors import fail

DOMAINS = ("pointmaze", "antmaze", "humanoidmaze", "cube", "scene", "puzzle")
DATASET_TYPES = ("navigate", "stitch", "explore", "play", "noisy")
DEFAULT_DATASET_DIR = Path("~/.ogbench/data").expanduser()


def ogbench_cache() -> Path:
    """OGBench's dataset cache: $OGBENCH_DATA_DIR, else ~/.ogbench/data."""
    return Path(os.environ.get("OGBENCH_DATA_DIR", DEFAULT_DATASET_DIR)).expanduser()


def domain_of(dataset_id: str) -> str:
    """The hyperparameter domain of a dataset id: the prefix before the first '-'."""
    return dataset_id.split("-", 1)[0]


def env_name_of(dataset_id: str) -> str:
    """The evaluation env of a dataset id: the id without its dataset type (OGBench's rule)."""
    parts = dataset_id.split("-")
    return "-".join(parts[:-2] + parts[-1:])


def is_ogbench_id(dataset_id: str) -> bool:
    """An OGBench-style id (<env>-<type>-v0) whose environment the installed package registers, of any
    domain (visual and expert-collected ones too)."""
    import gymnasium
    import ogbench  # noqa: F401  (registers the OGBench envs with gymnasium)

    parts = dataset_id.split("-")
    return (
        len(parts) >= 3
        and parts[-2] in DATASET_TYPES
        and parts[-1] == "v0"
        and env_name_of(dataset_id) in gymnasium.registry
    )


def validate_dataset_id(dataset_id: str) -> str:
    """A state-based, goal-conditioned OGBench dataset id of one of the six domains, or a one-line error."""
    if not (domain_of(dataset_id) in DOMAINS and is_ogbench_id(dataset_id)):
        fail(
            f"unknown dataset id {dataset_id!r}; allowed: <env>-<type>-v0 with a domain in {list(DOMAINS)} "
            f"and a type in "
            f"{list(DATASET_TYPES)}, e.g. pointmaze-large-navigate-v0, antmaze-giant-navigate-v0, cube-triple-play-v0"
        )
    return dataset_id


def dataset_paths(dataset_id: str, dataset_dir: str | Path) -> tuple[Path, Path]:
    directory = Path(dataset_dir).expanduser()
    return directory / f"{dataset_id}.npz", directory / f"{dataset_id}-val.npz"


def find_dataset_files(
    dataset_id: str, dataset_dir: str | Path | None = None, download: bool = True
) -> tuple[Path, Path]:
    """The (train, val) files of a dataset.

    With `dataset_dir`, only that directory is looked in. Otherwise the OGBench cache
    (~/.ogbench/data, or $OGBENCH_DATA_DIR) is used, downloading the files when they are missing and the
    network allows. A dataset that cannot be found is a one-line error saying which file, where it was
    looked for, and the `hiqc data generate` command when the dataset can be generated offline.
    """
    from hiqc.data import generate

    validate_dataset_id(dataset_id)
    directory = Path(dataset_dir).expanduser() if dataset_dir else ogbench_cache()
    train, val = dataset_paths(dataset_id, directory)
    if not (train.exists() and val.exists()) and dataset_dir is None and download:
        # Trials starting together on one node download the dataset once: the others wait, then find it.
        with file_lock(directory.parent / f".{directory.name}-{dataset_id}.lock"):
            if not (train.exists() and val.exists()):
                try_download(dataset_id, directory)
    for path in (train, val):
        if not path.exists():
            command = f"hiqc data generate {dataset_id} --out {directory}"
            remedy = (
                f"; generate it offline with: {command}"
                if generate.can_generate(dataset_id)
                else (
                    "; this dataset needs the published OGBench data "
                    "(download it with network access, or pass --dataset-dir)"
                )
            )
            fail(f"dataset file {path.name} not found in {directory}{remedy}")
    return train, val


def try_download(dataset_id: str, directory: Path) -> None:
    """Fetch a dataset into the OGBench cache with the package's downloader. Without network this
    fails quietly, leaving nothing behind (no partial file, no new empty directory)."""
    import contextlib
    import io

    import ogbench

    created = not directory.exists()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            ogbench.download_datasets([dataset_id], str(directory))
    except Exception:  # no network, or the server refused: the caller reports the missing file
        for partial in directory.glob(f"{dataset_id}*.tmp"):
            partial.unlink()
        if created and directory.exists() and not any(directory.iterdir()):
            directory.rmdir()


def load_arrays(
    dataset_id: str, dataset_dir: str | Path | None = None
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Host arrays (train, val) of a dataset, validated."""
    from hiqc.data.dataset import read_npz

    train, val = find_dataset_files(dataset_id, dataset_dir)
    return read_npz(train), read_npz(val)


__all__ = [
    "DOMAINS",
    "domain_of",
    "env_name_of",
    "is_ogbench_id",
    "validate_dataset_id",
    "find_dataset_files",
    "load_arrays",
]
