"""The one table of methods: agent class, defaults, and the paper's per-domain hyperparameters.

`resolve(method, dataset_id, overrides)` gives the full config of one run: shared defaults, then the
method's defaults, then its values for the dataset's domain, then the caller's overrides. Every value is
type-checked against its default and range, choices are checked, and so are the orders between keys
(`AT_MOST`); any problem is a one-line error naming the key and what is allowed. An agent's module (and
with it JAX) is imported only when a run builds the agent.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from typing import TYPE_CHECKING, Any

from hiqc.data import DOMAINS, domain_of, validate_dataset_id
from hiqc.errors import fail

if TYPE_CHECKING:
    from hiqc.agents.base import Agent

# Settings of every run (the paper's shared table). None means "not set" (any value of the right kind).
SHARED: dict[str, Any] = {
    "method": "",
    "env": "",
    "dataset_dir": None,
    "seed": 0,
    # training length and bookkeeping
    "steps": 1_000_000,
    "log_every": 5_000,  # gradient steps per jitted call; metrics are fetched once per call
    "eval_every": 100_000,
    "eval_episodes": 50,  # per task
    "eval_at_start": False,
    "checkpoint_every": 50_000,
    # optimization
    "batch_size": 1024,
    "lr": 3e-4,
    "target_rate": 0.005,
    "discount": 0.99,
    "hidden_dims": [512, 512, 512],
    # value goals (p_cur, p_traj, p_rand), geometric; actor goals (0, 1, 0), uniform
    "value_p_cur": 0.2,
    "value_p_traj": 0.5,
    "value_p_rand": 0.3,
    "value_geom_sample": True,
    "actor_p_cur": 0.0,
    "actor_p_traj": 1.0,
    "actor_p_rand": 0.0,
    "actor_geom_sample": False,
}

# Keys whose value must be one of a few strings.
CHOICES: dict[str, tuple[str, ...]] = {
    "actor_loss": ("ddpgbc", "awr"),
    "q_agg": ("mean", "min"),
    "policy": ("flow", "gaussian"),
    "high_requery": ("chunk", "subgoal"),
    "goal_rep_input": ("state_goal", "goal"),
    "window_reward": ("discounted_sum", "single"),
    "low_value_goals": ("value_mixture", "subgoal"),
    "awr_form": ("multiply", "divide"),
    "low_critic_goal": ("latent", "raw"),
    "hierarchy_reading": ("B", "A"),
}

# Keys that may be None in SHARED but take a value of this type when set.
OPTIONAL_TYPES: dict[str, type] = {"dataset_dir": str}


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
NON_NEGATIVE = Range(0)
POSITIVE = Range(0, low_open=True)
PROBABILITY = Range(0, 1)
FRACTION = Range(0, 1, low_open=True, high_open=True)  # expectiles, quantiles, discounts
RATE = Range(0, 1, low_open=True)  # Polyak rates

# The range of every numeric key of every method, checked by `resolve` (so by the spec's validation,
# `--set` and `hiqc config` alike); a test checks that no numeric key of any method is left out.
RANGES: dict[str, Range] = {
    **dict.fromkeys(
        (
            "steps",
            "log_every",
            "eval_every",
            "eval_episodes",
            "checkpoint_every",
            "batch_size",
            "subgoal_steps",
            "rep_dim",
            "latent_dim",
            "chunk_size",
            "critic_horizon",
            "policy_horizon",
            "best_of_n",
            "flow_steps",
        ),
        COUNT,
    ),
    "seed": NON_NEGATIVE,
    "lr": POSITIVE,
    "target_rate": RATE,
    "discount": FRACTION,
    **dict.fromkeys(
        ("value_p_cur", "value_p_traj", "value_p_rand", "actor_p_cur", "actor_p_traj", "actor_p_rand"), PROBABILITY
    ),
    **dict.fromkeys(
        ("expectile", "high_expectile", "low_expectile", "critic_expectile", "distill_expectile", "backup_quantile"),
        FRACTION,
    ),
    # AWR temperatures and the DDPG+BC / contrastive weights: 0 turns the term off.
    **dict.fromkeys(("alpha", "high_alpha", "low_alpha"), NON_NEGATIVE),
}


# Keys that must not exceed another key, with the reason; checked for every method that has both.
AT_MOST: tuple[tuple[str, str, str], ...] = (
    ("chunk_size", "subgoal_steps", "a chunk must not run past the subgoal it heads for"),
    ("policy_horizon", "critic_horizon", "the policy's chunk is a prefix of the critic's"),
)


@dataclasses.dataclass(frozen=True)
class Method:
    agent: str  # "<module>.<class>" under hiqc/agents/
    defaults: dict[str, Any]
    domains: dict[str, dict[str, Any]]  # domain -> values of the paper's per-domain tables
    # The class of each other `hierarchy_reading` (decisions: HGCBC reading B), as `agent` names one.
    readings: dict[str, str] = dataclasses.field(default_factory=dict)

    def agent_class(self, config: dict[str, Any] | None = None) -> type[Agent]:
        """The class a run of `config` builds (without one, the method's own), imported on first use:
        resolving and checking configs (the sweep driver, `hiqc sweep validate|status`) never imports JAX."""
        path = self.readings.get((config or {}).get("hierarchy_reading"), self.agent)
        module, name = path.split(".")
        return getattr(importlib.import_module(f"hiqc.agents.{module}"), name)


def per_domain(**columns: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Transpose {key: {domain: value}} into {domain: {key: value}}, so tables read like the paper's."""
    table: dict[str, dict[str, Any]] = {d: {} for d in DOMAINS}
    for key, values in columns.items():
        for domain, value in values.items():
            table[domain][key] = value
    return table


def by_domain(pointmaze, antmaze, humanoidmaze, cube, scene, puzzle) -> dict[str, Any]:
    return dict(pointmaze=pointmaze, antmaze=antmaze, humanoidmaze=humanoidmaze, cube=cube, scene=scene, puzzle=puzzle)


HIGH_LEVEL = {"subgoal_steps": 25, "rep_dim": 10, "high_alpha": 3.0, "awr_form": "multiply"}

# QC and DQC (the paper's baseline tables; DQC repo): γ = 0.999 and uniform future value goals
# (decisions: QC/DQC uniform value goals); best-of-N acting over flow samples.
Q_CHUNKING = {
    "discount": 0.999,
    "value_geom_sample": False,
    "backup_quantile": 0.9,
    "q_agg": "mean",
    "best_of_n": 32,
    "flow_steps": 10,
}
BACKUP_QUANTILE = by_domain(0.9, 0.9, 0.5, 0.93, 0.9, 0.7)
Q_AGG = by_domain("mean", "mean", "mean", "min", "mean", "mean")  # decisions: q_agg mean where unscripted

# HiQC's high level, shared by HGCBC/HGCBCAC (the paper's HiQC tables; decisions: HGCBC reading B).
HIERARCHY = {**HIGH_LEVEL, "high_expectile": 0.5, "window_reward": "discounted_sum", "goal_rep_input": "state_goal"}
HIQC_SUBGOAL_STEPS = by_domain(25, 25, 100, 10, 10, 10)
HIQC_CHUNK_SIZE = by_domain(5, 2, 5, 5, 5, 5)
HIQC_EXPECTILE = by_domain(0.5, 0.5, 0.5, 0.93, 0.9, 0.9)
RAW_SUBGOALS = {"A": "hgcbc_raw.RawSubgoalHGCBC"}  # BC at both levels, toward raw subgoal states

METHODS: dict[str, Method] = {
    "gcbc": Method("gcbc.GCBC", {}, {}),
    "crl": Method(
        "crl.CRL",
        # decisions: CRL future-state positives.
        {"alpha": 0.1, "value_p_cur": 0.0, "value_p_traj": 1.0, "value_p_rand": 0.0, "latent_dim": 512},
        per_domain(alpha=by_domain(0.03, 0.1, 0.1, 3.0, 3.0, 3.0)),
    ),
    "gciql": Method(
        "gciql.GCIQL",
        {"expectile": 0.9, "alpha": 0.3, "actor_loss": "ddpgbc"},
        per_domain(alpha=by_domain(0.003, 0.3, 0.1, 1.0, 1.0, 1.0)),
    ),
    "hiql": Method(
        "hiql.HIQL",
        {**HIGH_LEVEL, "expectile": 0.7, "low_alpha": 3.0},
        per_domain(subgoal_steps=by_domain(25, 25, 100, 10, 10, 10)),
    ),
    "qc": Method(
        "qc.QC",
        # h = h_a = chunk_size (decisions: QC critic expectile).
        {**Q_CHUNKING, "chunk_size": 5, "critic_expectile": 0.5},
        per_domain(backup_quantile=BACKUP_QUANTILE, q_agg=Q_AGG),
    ),
    "dqc": Method(
        "dqc.DQC",
        {**Q_CHUNKING, "critic_horizon": 25, "policy_horizon": 5, "distill_expectile": 0.5},
        per_domain(
            policy_horizon=by_domain(5, 5, 1, 5, 5, 5),
            backup_quantile=BACKUP_QUANTILE,
            distill_expectile=by_domain(0.5, 0.5, 0.8, 0.8, 0.5, 0.5),
            q_agg=Q_AGG,
        ),
    ),
    "hgcbc": Method(
        "hgcbc.HGCBC",
        {**HIERARCHY, "hierarchy_reading": "B"},
        per_domain(subgoal_steps=HIQC_SUBGOAL_STEPS, high_expectile=HIQC_EXPECTILE),
        readings=RAW_SUBGOALS,
    ),
    "hgcbcac": Method(
        "hgcbcac.HGCBCAC",
        {**HIERARCHY, "hierarchy_reading": "B", "chunk_size": 5},
        per_domain(subgoal_steps=HIQC_SUBGOAL_STEPS, chunk_size=HIQC_CHUNK_SIZE, high_expectile=HIQC_EXPECTILE),
        readings=RAW_SUBGOALS,
    ),
    "hiqc": Method(
        "hiqc.HiQC",
        {
            **HIERARCHY,
            "chunk_size": 5,
            "low_expectile": 0.5,
            "low_alpha": 3.0,
            "policy": "flow",
            "flow_steps": 10,
            "high_requery": "chunk",
            "low_value_goals": "value_mixture",
            "low_critic_goal": "latent",
        },
        per_domain(
            subgoal_steps=HIQC_SUBGOAL_STEPS,
            chunk_size=HIQC_CHUNK_SIZE,
            # decisions: two expectiles.
            high_expectile=HIQC_EXPECTILE,
            low_expectile=HIQC_EXPECTILE,
            # decisions: scene stabilization everywhere.
            lr={"scene": 1e-6},
            target_rate={"scene": 1e-5},
            low_alpha={"scene": 1.0},
        ),
    ),
}


def method_names() -> list[str]:
    return list(METHODS)


def check_value(key: str, value: Any, default: Any) -> Any:
    """`value` converted to the kind of `default`, or a one-line error naming the key."""
    if key in CHOICES:
        if value not in CHOICES[key]:
            fail(f"config key {key!r}: {value!r} is not allowed; choose one of {list(CHOICES[key])}")
        return value
    if default is None:
        expected = OPTIONAL_TYPES.get(key)
        if value is None or expected is None or isinstance(value, expected):
            return value
        fail(f"config key {key!r}: expected {expected.__name__} or null, got {value!r}")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            fail(f"config key {key!r}: expected true or false, got {value!r}")
        return value
    if isinstance(default, (int, float)):
        return in_range(key, number(key, value, default))
    if isinstance(default, list):
        if (
            not isinstance(value, (list, tuple))
            or not value
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
        ):
            fail(f"config key {key!r}: expected a non-empty list of positive integers, got {value!r}")
        return list(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            fail(f"config key {key!r}: expected a string, got {value!r}")
        return value
    return value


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


def in_range(key: str, value: int | float) -> int | float:
    allowed = RANGES.get(key)
    if allowed is not None and value not in allowed:
        fail(f"config key {key!r} must be {allowed}, got {value!r}")
    return value


def defaults_for(method: str, dataset_id: str) -> dict[str, Any]:
    """Shared defaults, then the method's defaults, then its per-domain values (no overrides)."""
    if method not in METHODS:
        fail(f"unknown method {method!r}; allowed: {', '.join(METHODS)}")
    validate_dataset_id(dataset_id)
    entry = METHODS[method]
    config = {**SHARED, **entry.defaults, **entry.domains.get(domain_of(dataset_id), {})}
    config.update(method=method, env=dataset_id)
    return config


def resolve(method: str, dataset_id: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The fully resolved, validated config of one run."""
    config = defaults_for(method, dataset_id)
    for key, value in (overrides or {}).items():
        if key in ("method", "env"):
            fail(f"config key {key!r} is chosen by --method/--env (or the sweep's methods/envs), not by an override")
        if key not in config:
            fail(
                f"unknown config key {key!r} for method {method!r}; "
                f"allowed: {', '.join(sorted(k for k in config if k not in ('method', 'env')))}"
            )
        config[key] = check_value(key, value, config[key])
    check_common(config)
    return config


def check_common(config: dict[str, Any]) -> None:
    """The constraints between keys (each key's own range is in RANGES)."""
    for small, large, why in AT_MOST:
        if small in config and large in config and config[small] > config[large]:
            fail(f"config key {small!r} ({config[small]}) must be <= {large!r} ({config[large]}): {why}")
    for key in ("eval_every", "checkpoint_every"):
        if config[key] % config["log_every"]:
            fail(f"config key {key!r} ({config[key]}) must be a multiple of 'log_every' ({config['log_every']})")
    for prefix in ("value", "actor"):
        probs = [config[f"{prefix}_p_{p}"] for p in ("cur", "traj", "rand")]
        if abs(sum(probs) - 1.0) > 1e-6:
            fail(f"config keys {prefix}_p_cur/_p_traj/_p_rand must sum to 1, got {probs}")


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """`key=value` strings (values in YAML/JSON syntax: 3, 0.5, true, [256, 256], flow) into a dict."""
    import reprlib

    import yaml

    from hiqc import yaml_safe

    overrides = {}
    for pair in pairs:
        if "=" not in pair:
            fail(f"--set {pair!r}: expected key=value")
        key, text = pair.split("=", 1)
        try:
            overrides[key.strip()] = yaml_safe.load(text) if text.strip() else ""
        except yaml.YAMLError as err:
            # The value is shortened: one written thousands of characters long is refused too.
            fail(f"--set {key}: cannot read value {reprlib.repr(text)}: {getattr(err, 'problem', None) or err}")
    return overrides


def to_json(config: dict[str, Any]) -> str:
    return json.dumps(config, indent=2, sort_keys=True)
