"""GCIQL: goal-conditioned implicit Q-learning.

A value V(s, g) regresses by expectile on the min of two *target* critics; the critics Q_e(s, g, a)
regress on the one-step backup through the *online* value. The Gaussian actor is trained by DDPG+BC
on the min of the online critics (default) or by AWR on Q - V. Acts with the mean.
"""

import jax
import jax.numpy as jnp

from hiqc.agents.base import Agent
from hiqc.config_keys import FRACTION, NON_NEGATIVE, Key
from hiqc.data.sampler import SamplerConfig
from hiqc.nets import (
    GaussianActor,
    ValueHead,
    awr_weights,
    ddpgbc_actor_loss,
    expectile_loss,
    gaussian_log_prob,
    value_ensemble,
)

# The `value` goal mixture is the goals of V and Q, the `actor` one the actor's goals.
KEYS = (
    Key("expectile", 0.9, FRACTION, "the expectile of min_e Q̄ that V regresses on"),
    Key("actor_loss", "ddpgbc", ("ddpgbc", "awr"), "how the actor is trained: DDPG+BC, or AWR on Q - V"),
    Key("alpha", 0.3, NON_NEGATIVE, "the BC weight of DDPG+BC, or the AWR temperature (exp(alpha·A))"),
)


class GCIQL(Agent):
    name = "gciql"
    # V has no target copy: only the critics are Polyak-averaged.
    target_networks = ("critic",)

    def build_networks(self):
        return {
            "value": ValueHead(self.hidden_dims),
            "critic": value_ensemble(self.hidden_dims),
            "actor": GaussianActor(self.hidden_dims, self.action_dim),
        }

    def example_inputs(self):
        s, a = self.zeros(self.obs_dim), self.zeros(self.action_dim)
        return {"value": (s, s), "critic": (s, s, a), "actor": (s, s)}

    def sampler_config(self):
        c = self.config
        return SamplerConfig(
            c["batch_size"], c["discount"], value_goals=self.goal_mix("value"), actor_goals=self.goal_mix("actor")
        )

    def loss(self, params, target_params, batch, key):
        c = self.config
        s, a, g = batch["observations"], batch["actions"], batch["value_goals"]
        frozen = jax.lax.stop_gradient(params)

        target_q = self.apply(target_params, "critic", s, g, a).min(0)
        v = self.apply(params, "value", s, g)
        value_loss = expectile_loss(target_q - v, c["expectile"]).mean()

        next_v = self.apply(frozen, "value", batch["next_observations"], g)
        backup = batch["rewards"] + c["discount"] * batch["masks"] * next_v
        q = self.apply(params, "critic", s, g, a)
        critic_loss = jnp.square(backup - q).mean(1).sum()

        g_a = batch["actor_goals"]
        mean = self.apply(params, "actor", s, g_a)
        log_prob = gaussian_log_prob(mean, a)
        if c["actor_loss"] == "ddpgbc":
            q_pi = self.apply(frozen, "critic", s, g_a, jnp.clip(mean, -1.0, 1.0)).min(0)
            actor_loss, q_term, bc_term = ddpgbc_actor_loss(q_pi, log_prob, c["alpha"])
            actor_metrics = {"actor_q_term": q_term, "actor_bc_term": bc_term, "actor_q": q_pi.mean()}
        else:
            advantage = self.apply(frozen, "critic", s, g_a, a).min(0) - self.apply(frozen, "value", s, g_a)
            actor_loss = -(awr_weights(advantage, c["alpha"]) * log_prob).mean()
            actor_metrics = {"actor_advantage": advantage.mean()}

        total = value_loss + critic_loss + actor_loss
        return total, {
            "value_loss": value_loss,
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "v_mean": v.mean(),
            "q_mean": q.mean(),
            "bc_log_prob": log_prob.mean(),
            **actor_metrics,
        }

    def act(self, params, observations, goals, key):
        return jnp.clip(self.apply(params, "actor", observations, goals), -1.0, 1.0)[:, None, :]
