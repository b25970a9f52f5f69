"""A sweep expanded from its spec: its trials and runs, their keys and names.

Expanding a spec (`orchestration.spec.SweepSpec`) gives one `RunSpec` (one run: one MLflow run) per
(method, environment, grid point, seed), and groups the seeds of each (method, environment, grid
point) into `Trial`s of up to `seeds_per_trial`: one Ray Tune trial each, training its runs together.
Every run's config is resolved through `hiqc.registry.resolve` here, so an unknown override key or a
bad value fails before anything starts, as one `HiqcError` line naming the spec field that sets it.

Overrides are applied in this order, later ones winning: `training`, `overrides`,
`method_overrides.<method>`, `environments[i].overrides`, then the run's grid values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from pathlib import Path
from typing import Any

from hiqc.errors import HiqcError, fail
from hiqc.schema import axis_value_label, run_name, variant_label
from orchestration.object_store import StoreLocation
from orchestration.spec import Environment, SweepSpec, validate_spec
from orchestration.storage import DirectoryStorage, ObjectStorage, storage_for

# Keys a spec sets through its own fields, never through overrides.
RESERVED_KEYS = {
    "method": "methods",
    "env": "environments",
    "seed": "seeds",
    "dataset_dir": "environments[].source",
}
RUN_KEY_LENGTH = 16


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: one seed of a trial, tracked as one MLflow run. Its identity, its resolved
    config and its MLflow names, the same whatever `seeds_per_trial` is."""

    sweep: str
    method: str
    env: str
    seed: int
    overrides: dict[str, Any]  # everything applied on top of the registry defaults (seed excluded)
    axes: dict[str, Any]  # the grid values of this run, a subset of `overrides`
    config: dict[str, Any]  # fully resolved
    key: str

    @property
    def variant(self) -> str:
        """A short label of what distinguishes this run from its sweep's other runs of the same
        method, env and seed: its grid values (the sweep-wide overrides are the same for all)."""
        return variant_label({key: axis_value_label(value) for key, value in self.axes.items()})

    @property
    def name(self) -> str:
        """Its MLflow run name."""
        return run_name(self.method, self.env, [self.seed], self.variant)


@dataclasses.dataclass(frozen=True)
class Trial:
    """One Ray Tune trial: the runs one process trains together, seeds of one method, env and set of
    overrides, which differ in nothing but their seed."""

    runs: tuple[RunSpec, ...]

    @property
    def key(self) -> str:
        """The trial key: its first run's key, unique among the sweep's trials since every run is in one
        trial."""
        return self.runs[0].key

    @property
    def seeds(self) -> list[int]:
        return [run.seed for run in self.runs]

    @property
    def name(self) -> str:
        """Its name in Tune (its seeds comma-separated in the run name)."""
        first = self.runs[0]
        return run_name(first.method, first.env, self.seeds, first.variant)


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A validated spec with everything derived from it."""

    spec: SweepSpec
    text: str  # the YAML as written, logged with every run
    storage: DirectoryStorage | ObjectStorage  # where its directory is
    directory: Path | StoreLocation  # <storage>/<name>: an absolute directory, or an object-store prefix
    trials: tuple[Trial, ...]  # the Tune trials

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def runs(self) -> tuple[RunSpec, ...]:
        """Every run (one seed, one MLflow run), trial by trial."""
        return tuple(run for trial in self.trials for run in trial.runs)

    @property
    def experiment(self) -> str:
        return self.spec.mlflow.experiment or self.spec.name

    @property
    def data_directory(self) -> Path | StoreLocation:
        return self.directory / "data"

    def dataset_dir(self, env: Environment) -> Path | StoreLocation | None:
        """Where the runs read `env`'s files (None: each node's OGBench cache): generated and staged
        datasets in the sweep's storage."""
        if env.source == "generate":
            episodes, episode_steps = generation_size(env)
            return self.data_directory / f"{env.id}-{episodes}x{episode_steps}-seed{env.data_seed}"
        if self.spec.stage_datasets:
            return self.data_directory / env.id
        if env.source == "directory":
            return Path(env.directory).expanduser().absolute()
        return None


def generation_size(env: Environment) -> tuple[int, int]:
    from hiqc.data.generate import default_size

    episodes, episode_steps = default_size(env.id)
    return env.episodes or episodes, env.episode_steps or episode_steps


def run_key(sweep: str, method: str, env: str, seed: int, overrides: dict[str, Any]) -> str:
    """A deterministic hash of a run's identity: the same spec always gives the same keys, so a
    retried or resumed run finds its MLflow run again."""
    identity = json.dumps(
        {"sweep": sweep, "method": method, "env": env, "seed": seed, "overrides": overrides},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(identity.encode()).hexdigest()[:RUN_KEY_LENGTH]


def load_spec(path: str | Path, storage: str | Path | None = None) -> Sweep:
    """Read and fully validate the spec file at `path`; `storage` replaces the spec's own (a sweep found
    again under a storage directory stays there, wherever its spec's relative path would point now)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        fail(f"spec file {path} not found")
    except (OSError, UnicodeDecodeError) as err:
        fail(f"spec file {path} cannot be read: {err}")
    return parse_spec(text, str(path), storage)


def parse_spec(text: str, source: str, storage: str | Path | None = None) -> Sweep:
    """Validate spec YAML `text` (`source` names it in messages) and expand it into trials and runs."""
    spec = validate_spec(text, source)
    try:
        return expand(spec, text, storage)
    except HiqcError as err:
        fail(f"{source}: {err}")


def expand(spec: SweepSpec, text: str, storage: str | Path | None = None) -> Sweep:
    """Check methods, dataset ids and overrides against the registry, then list the trials and runs."""
    from hiqc.data import validate_dataset_id
    from hiqc.data.generate import can_generate

    for index, method in enumerate(spec.methods):
        check_method(method, f"methods[{index}]")
    for index, env in enumerate(spec.environments):
        try:
            validate_dataset_id(env.id)
        except HiqcError as err:
            fail(f"environments[{index}].id: {err}")
        if env.source == "generate" and not can_generate(env.id):
            fail(
                f"environments[{index}].source: {env.id} cannot be generated offline; use source 'ogbench' "
                f"(the published files) or 'directory'"
            )
    from hiqc.registry import Layer, resolve

    layers_everywhere = [Layer("training", spec.training.as_overrides()), Layer("overrides", spec.overrides)]
    reserved = {key: f"the spec's {field!r}" for key, field in RESERVED_KEYS.items()}
    storage = storage_for(storage or spec.storage)
    sweep = Sweep(spec=spec, text=text, storage=storage, directory=storage.root / spec.name, trials=())
    grid_points = [dict(zip(spec.grid, values)) for values in itertools.product(*spec.grid.values())]
    trials = []
    for method in spec.methods:
        for env_index, env in enumerate(spec.environments):
            for point in grid_points:
                layers = [
                    *layers_everywhere,
                    Layer(f"method_overrides.{method}", spec.method_overrides.get(method, {})),
                    Layer(f"environments[{env_index}].overrides", env.overrides),
                    Layer("grid", point),
                ]
                config = resolve(method, env.id, *layers, reserved=reserved)
                # Keys and values as the registry normalized them (1 -> 1.0 for a float key), so two
                # spellings of the same config give the same run key.
                overrides = {key: config[key] for key in sorted({key for layer in layers for key in layer.values})}
                dataset_dir = sweep.dataset_dir(env)
                runs = [
                    RunSpec(
                        sweep=spec.name,
                        method=method,
                        env=env.id,
                        seed=seed,
                        overrides=overrides,
                        axes={key: config[key] for key in point},
                        config={**config, "seed": seed, "dataset_dir": str(dataset_dir) if dataset_dir else None},
                        key=run_key(spec.name, method, env.id, seed, overrides),
                    )
                    for seed in spec.seeds
                ]
                size = spec.seeds_per_trial
                trials.extend(Trial(tuple(runs[start : start + size])) for start in range(0, len(runs), size))
    return dataclasses.replace(sweep, trials=tuple(trials))


def check_method(method: str, path: str) -> None:
    from hiqc.registry import METHODS

    if method not in METHODS:
        fail(f"{path}: unknown method {method!r}; allowed: {', '.join(METHODS)}")
