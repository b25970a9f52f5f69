"""Sweep specs: the YAML schema (pydantic models) and its validation.

A spec names methods, environments (OGBench dataset ids with where their data comes from), seeds,
overrides (global, per method, per environment), grid axes, training length, resources, tracking and
storage. `validate_spec` reads the YAML into a `SweepSpec`; `orchestration.sweep` expands it into the
sweep's trials and runs. Every problem is one `HiqcError` line naming the field path
(`environments[1].episodes`) and what is allowed.
"""

from __future__ import annotations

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
from hiqc.errors import fail
from hiqc.schema import axis_value_label
from orchestration.storage import storage_problem

DEFAULT_STORAGE = "~/hiqc-sweeps"
# Which earlier FINISHED runs a sweep takes instead of training (orchestration/identity.py): those of
# the same identity, the `hiqc/` source included; of the same identity whatever the source; none.
REUSE_POLICIES = ("library", "any-code", "never")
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


class TrainingSchedule(StrictModel):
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
    training: TrainingSchedule = TrainingSchedule()
    resources: Resources = Resources()
    max_concurrent_trials: PositiveInt | None = None
    max_failures: NonNegativeInt = 2  # retries of a trial that errored (a run that diverged is not retried)
    # A trial told to stop (SIGTERM: a preemptible machine's warning, 30-120 s ahead) finishes its gradient
    # interval, checkpoints and is retried from there, not counted as a failure; past this many seconds it
    # exits at once, and its retry starts from its last periodic checkpoint.
    preemption_grace_s: float = Field(25.0, ge=0)
    mlflow: Tracking = Tracking()
    # A directory every node sees (local on one machine, or a shared filesystem), or s3://BUCKET/PREFIX.
    storage: str = Field(DEFAULT_STORAGE, min_length=1)
    # Copy every dataset into the sweep's storage through the driver, for workers without internet access
    # (generated datasets are always there).
    stage_datasets: bool = False
    reuse: Literal[REUSE_POLICIES] = "library"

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


def repeated(items: list) -> Any:
    """The first item listed more than once, or None."""
    seen = set()
    for item in items:
        if item in seen:
            return item
        seen.add(item)
    return None


def validate_spec(text: str, source: str) -> SweepSpec:
    """The spec of YAML `text` (`source` names it in messages), validated field by field."""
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
        return SweepSpec.model_validate(raw)
    except ValidationError as err:
        fail(f"{source}: {describe_validation_error(err)}")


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
