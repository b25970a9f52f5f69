"""What every method provides: its networks, its sampler needs, its loss, and how it acts.

A method is one subclass in one file under `hiqc/agents/`. The training loop (`hiqc.train`) owns the
train state, the optimizer, Polyak targets and the `lax.scan`; an agent is a pure description that the
jitted functions close over (its config is static).
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from hiqc.data.sampler import GoalMix, SamplerConfig

Params = dict[str, Any]
Batch = dict[str, jax.Array]


class Agent(abc.ABC):
    """Base class of the methods. Subclasses set `name` and `target_networks` and implement
    `build_networks`, `example_inputs`, `sampler_config`, `loss` and `act`.

    Each subclass's module declares the config keys it reads beyond the shared ones in its `KEYS`
    (`hiqc.config_keys` says how, and holds the shared keys)."""

    name: ClassVar[str]
    # Networks with a Polyak-averaged copy in `target_params`.
    target_networks: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: dict, obs_dim: int, action_dim: int):
        self.config = config
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.nets: dict[str, nn.Module] = self.build_networks()

    # ----- what a method defines -----
    @abc.abstractmethod
    def build_networks(self) -> dict[str, nn.Module]:
        """The method's Flax modules by name; `params` and `target_params` use the same names."""

    @abc.abstractmethod
    def example_inputs(self) -> dict[str, tuple]:
        """For each network, arguments (batch of 1) that `init` is called with."""

    @abc.abstractmethod
    def sampler_config(self) -> SamplerConfig:
        """What the method's batches hold (goals, windows, chunks)."""

    @abc.abstractmethod
    def loss(self, params: Params, target_params: Params, batch: Batch, key: jax.Array) -> tuple[jax.Array, dict]:
        """The total loss to minimize and a dict of scalar metrics."""

    @abc.abstractmethod
    def act(self, params: Params, observations: jax.Array, goals: jax.Array, key: jax.Array) -> jax.Array:
        """Actions for a batch of states and goals, shape [batch, action_horizon, action_dim], in [-1, 1].

        The evaluator executes the `action_horizon` actions open-loop before calling again.
        """

    @property
    def action_horizon(self) -> int:
        """How many actions one `act` call returns (1 for single-step policies, k for chunks)."""
        return 1

    @property
    def start_horizon(self) -> int:
        """K such that batches start only at rows with i + K <= e(i) (the longest chunk a loss uses);
        0 for one-step methods, which start from every valid row (e(i) included: s_{e(i)+1} is real)."""
        return 0

    @property
    def narrow_goal_rows(self) -> bool:
        """Whether random goals come from the narrowed start rows (DQC) rather than all valid rows."""
        return False

    @property
    def goal_hold_calls(self) -> int | None:
        """When set, the evaluator calls `hold_goals` every this many `act` calls and passes what it
        returned to `act` in place of the task goals (a plan held across several chunks)."""
        return None

    def hold_goals(self, params: Params, observations: jax.Array, goals: jax.Array, key: jax.Array) -> jax.Array:
        """What `act` receives as its goals while they are held (see `goal_hold_calls`)."""
        return goals

    # ----- shared helpers -----
    def init_params(self, key: jax.Array) -> Params:
        inputs = self.example_inputs()
        keys = jax.random.split(key, len(self.nets))
        return {name: self.nets[name].init(k, *inputs[name]) for k, name in zip(keys, sorted(self.nets))}

    def apply(self, params: Params, name: str, *inputs):
        return self.nets[name].apply(params[name], *inputs)

    def zeros(self, *dims: int) -> jax.Array:
        return jnp.zeros((1, sum(dims)), jnp.float32)

    def goal_mix(self, prefix: str) -> GoalMix:
        """The goal mixture of config keys `<prefix>_p_cur`, `_p_traj`, `_p_rand` and `_geom_sample`."""
        c = self.config
        return GoalMix(c[f"{prefix}_p_cur"], c[f"{prefix}_p_traj"], c[f"{prefix}_p_rand"], c[f"{prefix}_geom_sample"])

    @property
    def hidden_dims(self) -> tuple[int, ...]:
        return tuple(self.config["hidden_dims"])
