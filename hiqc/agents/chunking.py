"""Action-chunk policies and what QC and DQC share.

`ChunkPolicy` is the one policy over flattened chunks a_{i:i+K} (K·|A| numbers, time order): a
flow-matching vector field sampled with Euler steps (QC, DQC, HiQC's low level), or a constant-std
Gaussian (HiQC's `policy: gaussian` ablation). Its per-sample training error is what a method weights.

`QChunking` is the part of QC and DQC that is the same: the 0/1 goal reward over an h-step window, a
sigmoid value V(s, g) backed up in logit space as a κ_b-quantile of the target critic `critic` over
the policy's chunk, a goal-free flow policy on that chunk trained by BC, and best-of-N acting scored by
the online `critic`. Subclasses say how `critic` is trained.
"""

from __future__ import annotations

import abc
import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from hiqc.agents.base import Agent
from hiqc.config_keys import COUNT, FRACTION, Default, Key
from hiqc.data.sampler import SamplerConfig
from hiqc.nets import (
    FlowField,
    GaussianActor,
    ValueHead,
    flow_matching_errors,
    flow_sample,
    gaussian_log_prob,
    value_ensemble,
)

# QChunking's, besides its subclass's. The `value` goal mixture is the goals of V and the critics.
KEYS = (
    Key("backup_quantile", 0.9, FRACTION, "κ_b: V learns this quantile of the target critic over the policy's chunk"),
    Key("q_agg", "mean", ("mean", "min"), "how the critic's members combine (decisions: q_agg mean where unscripted)"),
    Key("best_of_n", 32, COUNT, "flow samples scored by the critic per action choice"),
    Key("flow_steps", 10, COUNT, "Euler steps of a flow sample (decisions: flow steps)"),
    # The paper's baseline tables (the DQC repo): γ = 0.999 and uniform future value goals (decisions:
    # QC/DQC uniform value goals).
    Default("discount", 0.999),
    Default("value_geom_sample", False),
)

# q̂ is clipped before its logit (decisions: clipped logit): sigmoid outputs round to exactly 0 or 1 in
# float32.
PROBABILITY_CLIP = 1e-5


@dataclasses.dataclass(frozen=True)
class ChunkPolicy:
    """A policy over flattened chunks of `chunk_dim` numbers, conditioned on [s, (goal or latent)].

    kind "flow": v(s, cond, x_t, t) with LayerNorm; the error is the per-sample mean squared velocity
    error of conditional flow matching, and samples are `flow_steps` Euler steps from N(0, I) noise.
    kind "gaussian": a constant-std Gaussian mean; the error is the negative log-likelihood and the
    sample is the mean (temperature 0).
    """

    kind: str
    hidden_dims: tuple[int, ...]
    chunk_dim: int
    flow_steps: int = 10

    def network(self) -> nn.Module:
        if self.kind == "flow":
            return FlowField(self.hidden_dims, self.chunk_dim, layer_norm=True)
        return GaussianActor(self.hidden_dims, self.chunk_dim)

    def example_inputs(self, observations, conditions) -> tuple:
        if self.kind == "flow":
            return observations, conditions, jnp.zeros((1, self.chunk_dim)), jnp.zeros((1,))
        return self.gaussian_inputs(observations, conditions)

    @staticmethod
    def gaussian_inputs(observations, conditions) -> tuple:
        return (observations,) if conditions is None else (observations, conditions)

    def errors(self, module, params, key, observations, conditions, chunks):
        """Per-sample training error toward the dataset `chunks`, shape [batch]."""
        if self.kind == "flow":
            field = lambda x, t: module.apply(params, observations, conditions, x, t)
            return flow_matching_errors(field, key, chunks)
        mean = module.apply(params, *self.gaussian_inputs(observations, conditions))
        return -gaussian_log_prob(mean, chunks)

    def sample(self, module, params, key, observations, conditions):
        """Chunks in [-1, 1], shape [batch, chunk_dim]."""
        if self.kind == "flow":
            field = lambda x, t: module.apply(params, observations, conditions, x, t)
            return flow_sample(field, key, (observations.shape[0], self.chunk_dim), self.flow_steps)
        return jnp.clip(module.apply(params, *self.gaussian_inputs(observations, conditions)), -1.0, 1.0)


def probability_logit(p):
    p = jnp.clip(p, PROBABILITY_CLIP, 1.0 - PROBABILITY_CLIP)
    return jnp.log(p) - jnp.log1p(-p)


def expectile_bce(logits, targets, expectile: float):
    """|κ - 1[y < σ(ℓ)]| · BCE(ℓ, y): an expectile of the target in probability space (κ = 0.5: BCE / 2)."""
    weight = jnp.where(targets >= jax.nn.sigmoid(logits), expectile, 1.0 - expectile)
    return weight * optax.sigmoid_binary_cross_entropy(logits, targets)


def quantile_logit_loss(value_logits, q_hat, quantile: float):
    """|κ_b - 1[q̂ < σ(V)]| · |logit V - logit q̂|: V becomes the κ_b-quantile of q̂ (in logit space)."""
    weight = jnp.where(q_hat >= jax.nn.sigmoid(value_logits), quantile, 1.0 - quantile)
    return weight * jnp.abs(value_logits - probability_logit(q_hat))


def aggregate(member_values, how: str):
    """Combine an ensemble's members (axis 0) by "mean" or "min"."""
    return member_values.min(0) if how == "min" else member_values.mean(0)


class QChunking(Agent):
    """QC and DQC: the sampler, V's implicit backup, the flow policy and best-of-N acting.

    Networks: `value` V(s, g), `critic` Q_e(s, g, a_{i:i+h_a}) with a target copy, `actor` the goal-free
    flow over h_a actions, plus `critic_networks()` of the subclass.
    """

    target_networks = ("critic",)

    @property
    @abc.abstractmethod
    def critic_horizon(self) -> int:
        """h: the chunk the TD target is computed over (window and bootstrap state)."""

    @property
    @abc.abstractmethod
    def policy_horizon(self) -> int:
        """h_a: the chunk the policy generates and `critic` scores."""

    def critic_networks(self) -> dict[str, nn.Module]:
        """Critics over the h-chunk besides `critic` (DQC's chunk critic)."""
        return {}

    @abc.abstractmethod
    def critic_loss(self, params, target_params, batch, td_targets) -> tuple[jax.Array, dict]:
        """The loss that trains `critic` (and the subclass's own critics) toward `td_targets`."""

    @property
    def policy(self) -> ChunkPolicy:
        return ChunkPolicy("flow", self.hidden_dims, self.policy_horizon * self.action_dim, self.config["flow_steps"])

    @property
    def action_horizon(self):
        return self.policy_horizon

    @property
    def start_horizon(self):
        return self.critic_horizon

    @property
    def narrow_goal_rows(self):
        return True

    def build_networks(self):
        return {
            "value": ValueHead(self.hidden_dims),
            "critic": value_ensemble(self.hidden_dims),
            "actor": self.policy.network(),
            **self.critic_networks(),
        }

    def example_inputs(self):
        s = self.zeros(self.obs_dim)
        inputs = {
            "value": (s, s),
            "critic": (s, s, self.zeros(self.policy_horizon * self.action_dim)),
            "actor": self.policy.example_inputs(s, None),
        }
        for name in self.critic_networks():
            inputs[name] = (s, s, self.zeros(self.critic_horizon * self.action_dim))
        return inputs

    def sampler_config(self):
        c, h = self.config, self.critic_horizon
        return SamplerConfig(
            c["batch_size"],
            c["discount"],
            value_goals=self.goal_mix("value"),
            value_window=h,
            chunk_size=h,
            clip_actions=True,
        )

    def policy_chunks(self, batch):
        """a_{i:i+h_a}: the first h_a actions of the batch's h-chunk."""
        return batch["action_chunks"][:, : self.policy_horizon * self.action_dim]

    def td_targets(self, params, batch):
        """y = clip(R + γ^n·m·σ(V(s_{i+n}, g)), 0, 1) with the 0/1 reward R = γ^n·success
        (decisions: QC/DQC 0/1 reward); V online under stop-gradient."""
        discount_n = self.config["discount"] ** batch["window_steps"]
        success = batch["window_successes"]
        next_value = jax.nn.sigmoid(
            self.apply(jax.lax.stop_gradient(params), "value", batch["window_observations"], batch["value_goals"])
        )
        return jnp.clip(discount_n * success + discount_n * (1.0 - success) * next_value, 0.0, 1.0)

    def loss(self, params, target_params, batch, key):
        c = self.config
        s, g = batch["observations"], batch["value_goals"]
        chunks = self.policy_chunks(batch)
        # Every row is valid under the narrowed starts (decisions: chunk starts inside the trajectory); the
        # mask is a safety net (index h_a - 1).
        valid = batch["chunk_valids"][:, self.policy_horizon - 1]
        td_targets = self.td_targets(params, batch)
        critic_loss, metrics = self.critic_loss(params, target_params, batch, td_targets)

        q_hat = aggregate(jax.nn.sigmoid(self.nets["critic"].apply(target_params["critic"], s, g, chunks)), c["q_agg"])
        value_logits = self.apply(params, "value", s, g)
        value_loss = (quantile_logit_loss(value_logits, q_hat, c["backup_quantile"]) * valid).mean()

        actor_errors = self.policy.errors(self.nets["actor"], params["actor"], key, s, None, chunks)
        actor_loss = (actor_errors * valid).mean()
        total = critic_loss + value_loss + actor_loss
        return total, {
            **metrics,
            "value_loss": value_loss,
            "actor_loss": actor_loss,
            "value_mean": jax.nn.sigmoid(value_logits).mean(),
            "td_target_mean": td_targets.mean(),
        }

    def act(self, params, observations, goals, key):
        """Best of N flow samples by the online critic (aggregated logits); h_a actions open-loop."""
        n, B = self.config["best_of_n"], observations.shape[0]
        s = jnp.repeat(observations, n, axis=0)
        g = jnp.repeat(goals, n, axis=0)
        candidates = self.policy.sample(self.nets["actor"], params["actor"], key, s, None)
        scores = aggregate(self.apply(params, "critic", s, g, candidates), self.config["q_agg"]).reshape(B, n)
        best = candidates.reshape(B, n, -1)[jnp.arange(B), scores.argmax(1)]
        return best.reshape(B, self.policy_horizon, self.action_dim)
