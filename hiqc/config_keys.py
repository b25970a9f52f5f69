"""What a config key is: its default, the values it allows and its meaning, declared once.

The keys every run has (training length, evaluation, optimization, goal mixtures) are `SHARED_KEYS`
below. Each agent module under `hiqc/agents/` declares its own in a `KEYS` tuple after its imports:
`Key`s, `Default`s (the method's value of a key declared elsewhere) and `AtMost` orders between two
keys, optionally starting with `*keys_of(module)`, the keys of the agent it builds on. The registry
(`hiqc.registry`) adds only the paper's per-domain values and resolves a run's config from them.

`keys_of` reads a `KEYS` tuple from the module's source rather than importing the module: an agent
module imports JAX, and resolving a config (`hiqc config`, `hiqc sweep validate`, the sweep driver)
never does. So a `KEYS` tuple holds only literals and the names this module exports.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import importlib.util
import math
from typing import Any

from hiqc.errors import fail


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a numeric key allows; its type is its default's (an integer or a float)."""

    low: float
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False

    def __contains__(self, value: float) -> bool:
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below

    def __str__(self) -> str:
        if self.high == math.inf:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"


COUNT = Range(1)
NON_NEGATIVE = Range(0)  # AWR temperatures and the DDPG+BC / contrastive weights: 0 turns the term off
POSITIVE = Range(0, low_open=True)
PROBABILITY = Range(0, 1)
FRACTION = Range(0, 1, low_open=True, high_open=True)  # expectiles, quantiles, discounts
RATE = Range(0, 1, low_open=True)  # Polyak rates


@dataclasses.dataclass(frozen=True)
class Key:
    """One config key. `allowed` is a `Range` for a number (required), a tuple of strings for a choice,
    or a type for a key whose default is None (unset); booleans, strings and lists of widths need none."""

    name: str
    default: Any
    allowed: Range | tuple[str, ...] | type | None
    meaning: str

    def __post_init__(self):
        is_number = isinstance(self.default, (int, float)) and not isinstance(self.default, bool)
        if is_number != isinstance(self.allowed, Range):
            raise TypeError(f"config key {self.name!r}: every numeric key, and no other, declares a Range")
        if self.default is not None:
            self.check(self.default)

    def check(self, value: Any) -> Any:
        """`value` converted to the kind of the default, or a one-line error naming the key."""
        key, default = self.name, self.default
        if isinstance(self.allowed, tuple):
            if value not in self.allowed:
                fail(f"config key {key!r}: {value!r} is not allowed; choose one of {list(self.allowed)}")
            return value
        if default is None:
            if value is None or isinstance(value, self.allowed):
                return value
            fail(f"config key {key!r}: expected {self.allowed.__name__} or null, got {value!r}")
        if isinstance(default, bool):
            if not isinstance(value, bool):
                fail(f"config key {key!r}: expected true or false, got {value!r}")
            return value
        if isinstance(default, (int, float)):
            value = number(key, value, default)
            if value not in self.allowed:
                fail(f"config key {key!r} must be {self.allowed}, got {value!r}")
            return value
        if isinstance(default, list):
            if (
                not isinstance(value, (list, tuple))
                or not value
                or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
            ):
                fail(f"config key {key!r}: expected a non-empty list of positive integers, got {value!r}")
            return list(value)
        if not isinstance(value, str):
            fail(f"config key {key!r}: expected a string, got {value!r}")
        return value


@dataclasses.dataclass(frozen=True)
class Default:
    """A method's own default for a key declared elsewhere (a shared key, or one of the agent it
    builds on)."""

    name: str
    value: Any


@dataclasses.dataclass(frozen=True)
class AtMost:
    """Key `small` must not exceed key `large`, for `why`."""

    small: str
    large: str
    why: str

    def check(self, config: dict[str, Any]) -> None:
        small, large = self.small, self.large
        if config[small] > config[large]:
            fail(f"config key {small!r} ({config[small]}) must be <= {large!r} ({config[large]}): {self.why}")


Declaration = Key | Default | AtMost


def number(key: str, value: Any, default: int | float) -> int | float:
    """`value` as the kind of number `default` is; NaN and infinity are refused."""
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            fail(f"config key {key!r}: expected an integer, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        fail(f"config key {key!r}: expected a number, got {value!r}")
    if not math.isfinite(value):
        fail(f"config key {key!r}: expected a finite number, got {value!r}")
    return float(value)


def goal_mixture(prefix: str, goals: str, p_cur: float, p_traj: float, p_rand: float, geometric: bool):
    """The four keys of a goal mixture `<prefix>`: where `goals` come from, and how far ahead."""
    return (
        Key(f"{prefix}_p_cur", p_cur, PROBABILITY, f"{goals}: the probability of the current state"),
        Key(f"{prefix}_p_traj", p_traj, PROBABILITY, f"{goals}: the probability of a future state of the trajectory"),
        Key(f"{prefix}_p_rand", p_rand, PROBABILITY, f"{goals}: the probability of a random dataset state"),
        Key(f"{prefix}_geom_sample", geometric, None, f"{goals}: future offsets geometric (rate 1 - γ), not uniform"),
    )


# The keys of every run (the paper's shared table). Every agent reads `hidden_dims`, `batch_size` and
# `discount`; the training loop reads `lr` and `target_rate`; the `value` and `actor` mixtures are read
# by the agents whose losses have those goals.
SHARED_KEYS: tuple[Key, ...] = (
    Key("method", "", None, "the method's registry name (--method, or a sweep's methods)"),
    Key("env", "", None, "the OGBench dataset id (--env, or a sweep's environments)"),
    Key("dataset_dir", None, str, "the directory of the dataset's files; null: OGBench's cache"),
    Key("seed", 0, NON_NEGATIVE, "the seed of the parameters, the batches and the evaluation"),
    Key("steps", 1_000_000, COUNT, "gradient steps of the run"),
    Key("log_every", 5_000, COUNT, "gradient steps per jitted call; metrics are fetched once per call"),
    Key("eval_every", 100_000, COUNT, "gradient steps between evaluations, a multiple of log_every"),
    Key("eval_episodes", 50, COUNT, "evaluation episodes per task"),
    Key("eval_at_start", False, None, "evaluate once before the first gradient step"),
    Key("checkpoint_every", 50_000, COUNT, "gradient steps between checkpoints, a multiple of log_every"),
    Key("batch_size", 1024, COUNT, "transitions per gradient step"),
    Key("lr", 3e-4, POSITIVE, "Adam's learning rate"),
    Key("target_rate", 0.005, RATE, "the Polyak rate of the target networks"),
    Key("discount", 0.99, FRACTION, "γ, also the rate of the geometric goal offsets"),
    Key("hidden_dims", [512, 512, 512], None, "the hidden widths of every MLP"),
    *goal_mixture("value", "value goals", 0.2, 0.5, 0.3, True),
    *goal_mixture("actor", "actor goals", 0.0, 1.0, 0.0, False),
)


def check_shared_relations(config: dict[str, Any]) -> None:
    """The orders between shared keys: intervals in whole jitted calls, mixtures that sum to 1."""
    for key in ("eval_every", "checkpoint_every"):
        if config[key] % config["log_every"]:
            fail(f"config key {key!r} ({config[key]}) must be a multiple of 'log_every' ({config['log_every']})")
    for prefix in ("value", "actor"):
        probs = [config[f"{prefix}_p_{p}"] for p in ("cur", "traj", "rand")]
        if abs(sum(probs) - 1.0) > 1e-6:
            fail(f"config keys {prefix}_p_cur/_p_traj/_p_rand must sum to 1, got {probs}")


def keys_of(module: str, *names: str) -> tuple[Declaration, ...]:
    """The `KEYS` of `hiqc/agents/<module>.py`, read from its source (see the module docstring); with
    `names`, only the `Key`s of those names."""
    declared = declarations(module)
    if not names:
        return declared
    chosen = tuple(item for item in declared if isinstance(item, Key) and item.name in names)
    if len(chosen) != len(names):
        raise LookupError(f"hiqc.agents.{module} declares no key among {sorted(set(names) - {k.name for k in chosen})}")
    return chosen


@functools.cache
def declarations(module: str) -> tuple[Declaration, ...]:
    path = importlib.util.find_spec(f"hiqc.agents.{module}").origin
    with open(path, encoding="utf-8") as file:
        tree = ast.parse(file.read(), path)
    for node in tree.body:
        if isinstance(node, ast.Assign) and [getattr(target, "id", None) for target in node.targets] == ["KEYS"]:
            expression = compile(ast.Expression(node.value), path, "eval")
            # The package's own source, as trusted as importing it; nothing but DECLARATION_NAMES is in scope.
            return eval(expression, {"__builtins__": {}, **DECLARATION_NAMES})
    raise LookupError(f"{path} declares no KEYS")


# What a `KEYS` tuple may name.
DECLARATION_NAMES = {
    "Key": Key,
    "Default": Default,
    "AtMost": AtMost,
    "keys_of": keys_of,
    "COUNT": COUNT,
    "NON_NEGATIVE": NON_NEGATIVE,
    "POSITIVE": POSITIVE,
    "PROBABILITY": PROBABILITY,
    "FRACTION": FRACTION,
    "RATE": RATE,
}
