"""The one table of methods: each one's agent class and the paper's per-domain values.

A key's default, the values it allows and its meaning are declared once, in its agent's module (or in
`hiqc.config_keys` for the keys every run has); the tables here hold only what the paper sets per domain.
`resolve(method, dataset_id, *layers)` gives the full config of one run: the declared defaults, then the
method's values for the dataset's domain, then the layers of overrides in order, each named by where it
was written (a spec field, or None for `--set` and a caller's dict), so an unknown key or a bad value is
one line naming that place and what is allowed. An agent's module (and with it JAX) is imported only when
a run builds the agent.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import json
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any, NamedTuple

from hiqc.config_keys import SHARED_KEYS, AtMost, Declaration, Default, Key, check_shared_relations, keys_of
from hiqc.data import DOMAINS, domain_of, validate_dataset_id
from hiqc.errors import HiqcError, fail

if TYPE_CHECKING:
    from hiqc.agents.base import Agent

# What a run's `method` and `env` are chosen by; no override sets them.
CHOSEN_BY_ARGUMENTS = {"method": "--method", "env": "--env"}


@dataclasses.dataclass(frozen=True)
class Method:
    paper_name: str  # as the paper's tables and the reports write it
    agent: str  # "<module>.<class>" under hiqc/agents/
    domains: dict[str, dict[str, Any]]  # domain -> values of the paper's per-domain tables
    # The class of each other `hierarchy_reading` (decisions: HGCBC reading B), as `agent` names one.
    readings: dict[str, str] = dataclasses.field(default_factory=dict)

    def agent_class(self, config: dict[str, Any] | None = None) -> type[Agent]:
        """The class a run of `config` builds (without one, the method's own), imported on first use:
        resolving and checking configs (the sweep driver, `hiqc sweep validate|status`) never imports JAX."""
        path = self.readings.get((config or {}).get("hierarchy_reading"), self.agent)
        module, name = path.split(".")
        return getattr(importlib.import_module(f"hiqc.agents.{module}"), name)

    @functools.cached_property
    def declared(self) -> Declared:
        """The shared keys and the agent module's `KEYS`, read without importing the module."""
        return Declared.of(SHARED_KEYS + keys_of(self.agent.split(".")[0]))


@dataclasses.dataclass(frozen=True)
class Declared:
    """A method's keys by name, their defaults with where each was set, and the orders between keys."""

    keys: dict[str, Key]
    defaults: dict[str, tuple[Any, str]]  # key -> (value, source)
    orders: tuple[AtMost, ...]

    @classmethod
    def of(cls, declarations: Iterable[Declaration]) -> Declared:
        keys, defaults, orders = {}, {}, []
        for item in declarations:
            if isinstance(item, Key):
                if item.name in keys:
                    raise ValueError(f"config key {item.name!r} is declared twice")
                keys[item.name] = item
                defaults[item.name] = (item.default, "default")
            elif isinstance(item, Default):
                defaults[item.name] = (keys[item.name].check(item.value), "method default")
            else:
                orders.append(item)
        return cls(keys, defaults, tuple(orders))


def per_domain(**columns: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Transpose {key: {domain: value}} into {domain: {key: value}}, so tables read like the paper's."""
    table: dict[str, dict[str, Any]] = {d: {} for d in DOMAINS}
    for key, values in columns.items():
        for domain, value in values.items():
            table[domain][key] = value
    return table


def by_domain(pointmaze, antmaze, humanoidmaze, cube, scene, puzzle) -> dict[str, Any]:
    return dict(pointmaze=pointmaze, antmaze=antmaze, humanoidmaze=humanoidmaze, cube=cube, scene=scene, puzzle=puzzle)


# QC and DQC (the paper's baseline tables; DQC repo).
BACKUP_QUANTILE = by_domain(0.9, 0.9, 0.5, 0.93, 0.9, 0.7)
Q_AGG = by_domain("mean", "mean", "mean", "min", "mean", "mean")  # decisions: q_agg mean where unscripted

# HiQC's high level, shared by HGCBC/HGCBCAC (the paper's HiQC tables; decisions: HGCBC reading B).
HIQC_SUBGOAL_STEPS = by_domain(25, 25, 100, 10, 10, 10)
HIQC_CHUNK_SIZE = by_domain(5, 2, 5, 5, 5, 5)
HIQC_EXPECTILE = by_domain(0.5, 0.5, 0.5, 0.93, 0.9, 0.9)
RAW_SUBGOALS = {"A": "hgcbc_raw.RawSubgoalHGCBC"}  # BC at both levels, toward raw subgoal states

# In the order of the paper's tables, which the reports keep.
METHODS: dict[str, Method] = {
    "gcbc": Method("GCBC", "gcbc.GCBC", {}),
    "qc": Method(
        "QC",
        "qc.QC",
        per_domain(backup_quantile=BACKUP_QUANTILE, q_agg=Q_AGG),
    ),
    "hgcbc": Method(
        "HGCBC",
        "hgcbc.HGCBC",
        per_domain(subgoal_steps=HIQC_SUBGOAL_STEPS, high_expectile=HIQC_EXPECTILE),
        readings=RAW_SUBGOALS,
    ),
    "hgcbcac": Method(
        "HGCBCAC",
        "hgcbcac.HGCBCAC",
        per_domain(subgoal_steps=HIQC_SUBGOAL_STEPS, chunk_size=HIQC_CHUNK_SIZE, high_expectile=HIQC_EXPECTILE),
        readings=RAW_SUBGOALS,
    ),
    "dqc": Method(
        "DQC",
        "dqc.DQC",
        per_domain(
            policy_horizon=by_domain(5, 5, 1, 5, 5, 5),
            backup_quantile=BACKUP_QUANTILE,
            distill_expectile=by_domain(0.5, 0.5, 0.8, 0.8, 0.5, 0.5),
            q_agg=Q_AGG,
        ),
    ),
    "crl": Method(
        "CRL",
        "crl.CRL",
        per_domain(alpha=by_domain(0.03, 0.1, 0.1, 3.0, 3.0, 3.0)),
    ),
    "gciql": Method(
        "GCIQL",
        "gciql.GCIQL",
        per_domain(alpha=by_domain(0.003, 0.3, 0.1, 1.0, 1.0, 1.0)),
    ),
    "hiql": Method(
        "HIQL",
        "hiql.HIQL",
        per_domain(subgoal_steps=by_domain(25, 25, 100, 10, 10, 10)),
    ),
    "hiqc": Method(
        "HiQC",
        "hiqc.HiQC",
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


class Layer(NamedTuple):
    """Overrides written in one place: `name` is the spec field that holds them (an error about one of
    its keys starts `<name>.<key>:`), or None for values given directly (`--set`, a caller's dict)."""

    name: str | None
    values: Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class Resolution:
    """A run's config, where each value was set (a default, the paper's table of a domain, a layer),
    and the declared keys (their meanings)."""

    config: dict[str, Any]
    sources: dict[str, str]
    keys: dict[str, Key]


def resolve(
    method: str, dataset_id: str, *layers: Layer | Mapping[str, Any] | None, reserved: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """The fully resolved, validated config of one run; see `resolution`."""
    return resolution(method, dataset_id, *layers, reserved=reserved).config


def resolution(
    method: str, dataset_id: str, *layers: Layer | Mapping[str, Any] | None, reserved: Mapping[str, str] | None = None
) -> Resolution:
    """The config of `method` on `dataset_id` with `layers` applied in order (a plain mapping is an
    unnamed layer). `reserved` maps keys no layer may set to what sets them instead; `method` and `env`
    are always reserved."""
    if method not in METHODS:
        fail(f"unknown method {method!r}; allowed: {', '.join(METHODS)}")
    validate_dataset_id(dataset_id)
    entry = METHODS[method]
    declared = entry.declared
    domain = domain_of(dataset_id)
    config = {key: value for key, (value, _) in declared.defaults.items()}
    sources = {key: source for key, (_, source) in declared.defaults.items()}
    for key, value in entry.domains.get(domain, {}).items():
        config[key], sources[key] = declared.keys[key].check(value), f"paper, {domain}"
    config.update(method=method, env=dataset_id)
    sources.update(CHOSEN_BY_ARGUMENTS)
    reserved = {**CHOSEN_BY_ARGUMENTS, **(reserved or {})}
    named = False
    for layer in layers:
        name, values = layer if isinstance(layer, Layer) else Layer(None, layer or {})
        named = named or name is not None
        for key, value in values.items():
            config[key] = check_override(method, declared.keys, reserved, name, key, value)
            sources[key] = name or "override"
    try:
        for order in declared.orders:
            order.check(config)
        check_shared_relations(config)
    except HiqcError as err:
        # No one field breaks an order between keys: name the run whose overrides do.
        fail(f"the overrides of {method} on {dataset_id}: {err}" if named else str(err))
    return Resolution(config, sources, declared.keys)


def check_override(
    method: str, keys: dict[str, Key], reserved: Mapping[str, str], layer: str | None, key: str, value: Any
) -> Any:
    """`value` checked against the declaration of `key`, or one line naming `<layer>.<key>` (or the key)."""
    where = f"{layer}.{key}" if layer else f"config key {key!r}"
    if key in reserved:
        fail(f"{where}: set through {reserved[key]}, not as an override")
    if key not in keys:
        allowed = ", ".join(sorted(name for name in keys if name not in reserved))
        unknown = f"{where}: unknown config key" if layer else f"unknown config key {key!r}"
        fail(f"{unknown} for method {method!r}; allowed: {allowed}")
    try:
        return keys[key].check(value)
    except HiqcError as err:
        if layer is None:
            raise
        fail(f"{where}: {err}")


def explain(resolved: Resolution) -> str:
    """One line per key, sorted: its value (as JSON), where it was set, and its meaning."""
    rows = [
        (key, json.dumps(value), resolved.sources[key], resolved.keys[key].meaning)
        for key, value in resolved.config.items()
    ]
    rows = [("key", "value", "set by", "meaning"), *sorted(rows)]
    widths = [max(len(row[column]) for row in rows) for column in range(3)]
    return "\n".join("  ".join(cell.ljust(width) for cell, width in zip(row, widths)) + "  " + row[3] for row in rows)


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
