"""Sweep specs: the YAML schema, its validation, and its expansion into trials and runs.

A spec names methods, environments (OGBench dataset ids with where their data comes from), seeds,
overrides (global, per method, per environment) and grid axes. Expanding it gives one `RunSpec` (one
run: one MLflow run) per (method, environment, grid point, seed), and groups the seeds of each (method,
environment, grid point) into `Trial`s of up to `seeds_per_trial`: one Ray Tune trial each, training
its runs together. Every run's config is resolved through
`hiqc.registry.resolve` here, so an unknown override key or a bad value fails before anything starts.
Every problem is one `HiqcError` line naming the field path (`environments[1].episodes`) and what is
allowed.

Overrides are applied in this order, later ones winning: `training`, `overrides`,
`method_overrides.<method>`, `environments[i].overrides`, then the run's grid values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from pathlib import Path
from typing import Any, Literal, get_args
from urllib.parse import urlsplit

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeInt,
    PositiveInt,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from hiqc import yaml_safe
from hiqc.errors import HiqcError, fail
from hiqc.schema import axis_value_label, run_name, variant_label
from orchestration.storage import StoreLocation, storage_problem, storage_root

DEFAULT_STORAGE = "~/hiqc-sweeps"
# Keys a spec sets through its own fields, never through overrides.
RESERVED_KEYS = {
    "method": "methods",
    "env": "environments",
    "seed": "seeds",
    "dataset_dir": "environments[].source",
}
RUN_KEY_LENGTH = 16
RAY_BUILTIN_RESOURCES = ("cpu", "gpu", "memory", "object_store_memory")


class StrictModel(BaseModel):
    # Strict: a YAML string "3" is not silently an integer; forbid: a misspelt field is an error.
    model_config = ConfigDict(strict=True, extra="forbid")


class Environment(StrictModel):
    """One OGBench dataset id and where its files come from."""

    id: str
    # ogbench: the OGBench cache (~/.ogbench/data), downloaded when missing; directory: files already
    # in `directory`; generate: generated offline into the sweep's data directory by the driver.
    source: Literal["ogbench", "directory", "generate"] = "ogbench"
    directory: str | None = None
    episodes: PositiveInt | None = None  # generate only; default: the published size
    episode_steps: PositiveInt | None = None  # generate only; default: the published size
    data_seed: NonNegativeInt = 0  # generate only
    overrides: dict[str, Any] = {}

    @model_validator(mode="after")
    def check_source_fields(self) -> "Environment":
        if self.source == "directory" and not self.directory:
            raise ValueError("source 'directory' needs a 'directory' field")
        if self.source != "directory" and self.directory is not None:
            raise ValueError(f"'directory' is only used with source 'directory', not {self.source!r}")
        if self.source != "generate":
            for name in ("episodes", "episode_steps"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{name!r} is only used with source 'generate', not {self.source!r}")
        return self


class Training(StrictModel):
    """Training length and bookkeeping; unset fields keep the registry's values."""

    steps: PositiveInt | None = None
    log_every: PositiveInt | None = None
    eval_every: PositiveInt | None = None
    eval_episodes: PositiveInt | None = None  # per task
    checkpoint_every: PositiveInt | None = None

    def as_overrides(self) -> dict[str, Any]:
        return {key: value for key, value in self.model_dump().items() if value is not None}


class Resources(StrictModel):
    """What one trial holds: CPUs and a fraction of one GPU (fractions pack trials onto a GPU), and how
    its evaluation uses them (the results are the same either way: evaluation is seeded)."""

    cpu: float = Field(1.0, gt=0)
    gpu: float = Field(0.0, ge=0, le=1)
    # Env worker processes stepping the evaluation's physics, and whether it runs in a thread beside
    # training. "auto": one worker per CPU of the trial but the trainer's (so a 1-CPU trial steps its
    # envs in-process); in the background when the trial trains on a GPU, whose CPUs are then free for
    # the envs, and between updates on a CPU-only trial, whose cores are the ones training.
    eval_workers: NonNegativeInt | Literal["auto"] = "auto"
    eval_in_background: bool | Literal["auto"] = "auto"
    # Ray custom resources a trial holds, e.g. {a100: 1}: nodes offer them with `ray start --resources`,
    # so trials run only on the nodes that have them.
    custom: dict[str, float] = {}

    @field_validator("eval_workers", mode="before")
    @classmethod
    def check_eval_workers(cls, value: Any) -> Any:
        if value != "auto" and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise ValueError(f"expected a number of env worker processes (0 or more) or 'auto', got {value!r}")
        return value

    @field_validator("eval_in_background", mode="before")
    @classmethod
    def check_eval_in_background(cls, value: Any) -> Any:
        if value != "auto" and not isinstance(value, bool):
            raise ValueError(f"expected true, false or 'auto', got {value!r}")
        return value

    @field_validator("custom")
    @classmethod
    def check_custom(cls, custom: dict[str, float]) -> dict[str, float]:
        for name, amount in custom.items():
            if name.lower() in RAY_BUILTIN_RESOURCES:
                raise ValueError(
                    f"{name!r} is one of Ray's own resources; set it through its own field "
                    f"(cpu, gpu) or leave it to Ray"
                )
            if not amount > 0:
                raise ValueError(f"{name!r} needs a positive amount, got {amount!r}")
        return custom

    def evaluation(self) -> tuple[int, bool]:
        """(env worker processes, background) with "auto" resolved."""
        return (
            max(0, int(self.cpu) - 1) if self.eval_workers == "auto" else self.eval_workers,
            self.gpu > 0 if self.eval_in_background == "auto" else self.eval_in_background,
        )


class Tracking(StrictModel):
    # None: the CLI starts an MLflow server for the sweep over an SQLite file in the sweep directory.
    tracking_uri: str | None = None
    experiment: str | None = Field(None, min_length=1)  # default: the sweep's name

    @field_validator("tracking_uri")
    @classmethod
    def check_tracking_uri(cls, uri: str | None) -> str | None:
        # The messages never repeat the URI: it may hold credentials.
        if uri is not None:
            problem = tracking_uri_problem(uri)
            if problem:
                raise ValueError(problem)
            if has_credentials(uri):
                raise ValueError(
                    "holds credentials, and the spec is logged with every run; pass them in "
                    "MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD instead"
                )
        return uri


def has_credentials(uri: str) -> bool:
    return "@" in urlsplit(uri).netloc


def tracking_uri_problem(uri: str) -> str | None:
    """Why `uri` is not an MLflow tracking server address, or None. Trials on many processes (and
    nodes) log at once, which a file or SQLite store opened by each of them cannot take."""
    parts = urlsplit(uri)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return (
            "expected an MLflow tracking server address http(s)://HOST:PORT (leave it unset and the sweep "
            "starts its own server)"
        )
    return None


class SweepSpec(StrictModel):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=100)
    methods: list[str] = Field(min_length=1)
    environments: list[Environment] = Field(min_length=1)
    seeds: list[NonNegativeInt] = Field(min_length=1)
    # Seeds trained together in one Tune trial (vmapped in one process), in the order of `seeds`.
    seeds_per_trial: int = Field(1, ge=1)
    overrides: dict[str, Any] = {}
    method_overrides: dict[str, dict[str, Any]] = {}
    grid: dict[str, list[Any]] = {}
    training: Training = Training()
    resources: Resources = Resources()
    max_concurrent_trials: PositiveInt | None = None
    max_failures: NonNegativeInt = 2  # retries of a trial that errored (a run that diverged is not retried)
    mlflow: Tracking = Tracking()
    # A directory every node sees (local on one machine, or a shared filesystem), or s3://BUCKET/PREFIX.
    storage: str = Field(DEFAULT_STORAGE, min_length=1)
    # Copy every dataset into the sweep's storage through the driver, for workers without internet access
    # (generated datasets are always there).
    stage_datasets: bool = False

    @field_validator("storage")
    @classmethod
    def check_storage(cls, storage: str) -> str:
        if (problem := storage_problem(storage)) is not None:  # never repeats the URI: it may hold credentials
            raise ValueError(problem)
        return storage

    @field_validator("environments", mode="before")
    @classmethod
    def expand_bare_ids(cls, value: Any) -> Any:
        # `- antmaze-large-navigate-v0` is short for `- {id: antmaze-large-navigate-v0}`.
        if isinstance(value, list):
            return [{"id": item} if isinstance(item, str) else item for item in value]
        return value

    @field_validator("methods", "seeds")
    @classmethod
    def check_unique(cls, values: list) -> list:
        if (twice := repeated(values)) is not None:
            raise ValueError(f"{twice!r} is listed twice")
        return values

    @field_validator("environments")
    @classmethod
    def check_unique_ids(cls, environments: list[Environment]) -> list[Environment]:
        if (twice := repeated([env.id for env in environments])) is not None:
            raise ValueError(f"{twice!r} is listed twice")
        return environments

    @field_validator("grid")
    @classmethod
    def check_grid_axes(cls, grid: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for key, values in grid.items():
            if not values:
                raise ValueError(f"axis {key!r} needs at least one value")
            if (twice := repeated([axis_value_label(value) for value in values])) is not None:
                raise ValueError(f"axis {key!r} lists {twice} twice")
        return grid

    @field_validator("method_overrides")
    @classmethod
    def check_method_overrides(cls, method_overrides: dict[str, dict[str, Any]], info: ValidationInfo) -> dict:
        methods = info.data.get("methods")  # absent when `methods` itself failed
        for method in method_overrides:
            if methods is not None and method not in methods:
                raise ValueError(f"names {method!r}, which is not in methods {methods}")
        return method_overrides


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


def repeated(items: list) -> Any:
    """The first item listed more than once, or None."""
    seen = set()
    for item in items:
        if item in seen:
            return item
        seen.add(item)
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
    try:
        raw = yaml_safe.load(text)
    except yaml.YAMLError as err:
        fail(f"{source}: {yaml_safe.describe(err)}")
    if not isinstance(raw, dict):
        fail(
            f"{source}: a spec is a YAML mapping of fields (name, methods, environments, seeds, ...), "
            f"got {type(raw).__name__}"
        )
    try:
        spec = SweepSpec.model_validate(raw)
    except ValidationError as err:
        fail(f"{source}: {describe_validation_error(err)}")
    try:
        return expand(spec, text, storage)
    except HiqcError as err:
        fail(f"{source}: {err}")


def describe_validation_error(err: ValidationError) -> str:
    """The first problem of a pydantic error as `field.path: what is wrong`."""
    problems = err.errors(include_url=False)
    first = problems[0]
    loc = tuple(first["loc"])
    path = field_path(loc) or "spec"
    kind = first["type"]
    if kind == "missing":
        message = "is required"
    elif kind == "extra_forbidden":
        message = f"is not a field here; allowed: {', '.join(allowed_fields(loc[:-1]))}"
    else:
        message = first["msg"].removeprefix("Value error, ")
        if "input" in first and kind not in ("value_error",) and not isinstance(first["input"], (dict, list)):
            message += f" (got {first['input']!r})"
    more = f" (and {len(problems) - 1} more problem{'s' if len(problems) > 2 else ''})" if len(problems) > 1 else ""
    return f"{path}: {message}{more}"


def field_path(loc: tuple) -> str:
    path = ""
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        else:
            path += f".{part}" if path else str(part)
    return path


def allowed_fields(loc: tuple) -> list[str]:
    """The field names of the model at `loc` (list indices and dict keys are walked through)."""
    model: type[BaseModel] = SweepSpec
    for part in loc:
        if isinstance(part, int):
            continue
        annotation = model.model_fields[part].annotation  # a model, a list of one, or a model | None
        candidates = [annotation, *get_args(annotation)]
        found = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
        if found is None:
            return []
        model = found
    return list(model.model_fields)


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
    layers_everywhere = [("training", spec.training.as_overrides()), ("overrides", spec.overrides)]
    override_fields = [
        *layers_everywhere,
        *((f"method_overrides.{method}", layer) for method, layer in spec.method_overrides.items()),
        *((f"environments[{index}].overrides", env.overrides) for index, env in enumerate(spec.environments)),
        ("grid", spec.grid),
    ]
    for path, layer in override_fields:
        for key in layer:
            if key in RESERVED_KEYS:
                fail(f"{path}.{key}: set through the spec's {RESERVED_KEYS[key]!r}, not as an override")

    directory = storage_root(storage or spec.storage) / spec.name
    sweep = Sweep(spec=spec, text=text, directory=directory, trials=())
    grid_points = [dict(zip(spec.grid, values)) for values in itertools.product(*spec.grid.values())]
    trials = []
    for method in spec.methods:
        for env_index, env in enumerate(spec.environments):
            for point in grid_points:
                layers = [
                    *layers_everywhere,
                    (f"method_overrides.{method}", spec.method_overrides.get(method, {})),
                    (f"environments[{env_index}].overrides", env.overrides),
                    ("grid", point),
                ]
                overrides = {key: value for _, layer in layers for key, value in layer.items()}
                config = resolve_layers(method, env.id, layers)
                # Keys and values as the registry normalized them (1 -> 1.0 for a float key), so two
                # spellings of the same config give the same run key.
                overrides = {key: config[key] for key in sorted(overrides)}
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


def resolve_layers(method: str, env: str, layers: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """The resolved config of `layers` merged in order. An unknown key or a bad value is reported at the
    spec field that sets it; a constraint between keys (which no single field breaks) names the run's
    method and env."""
    from hiqc.registry import check_value, defaults_for, resolve

    defaults = defaults_for(method, env)
    allowed = sorted(key for key in defaults if key not in RESERVED_KEYS)
    for path, layer in layers:
        for key, value in layer.items():
            if key not in defaults:
                fail(f"{path}.{key}: unknown config key for method {method!r}; allowed: {', '.join(allowed)}")
            try:
                check_value(key, value, defaults[key])
            except HiqcError as err:
                fail(f"{path}.{key}: {err}")
    try:
        return resolve(method, env, {key: value for _, layer in layers for key, value in layer.items()})
    except HiqcError as err:
        fail(f"the overrides of {method} on {env}: {err}")
