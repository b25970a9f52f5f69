"""HIQL: hierarchical implicit Q-learning, as in OGBench's implementation.

A goal representation phi([s; g]) feeds an ensemble of two values trained by one-step implicit
V-learning (IVL); a high-level Gaussian actor predicts the latent phi([s; s_{t+c}]) of the subgoal
c steps ahead, a low-level Gaussian actor the action toward that latent, both by AWR on value
differences. phi is trained by the value loss only.
"""

import jax
import jax.numpy as jnp

from hiqc.agents.base import Agent
from hiqc.config_keys import COUNT, FRACTION, NON_NEGATIVE, Key
from hiqc.data.sampler import SamplerConfig
from hiqc.nets import GaussianActor, GoalRep, awr_weights, gaussian_log_prob, length_normalize, value_ensemble

# The `value` goal mixture is the value's goals, the `actor` one the high actor's goals.
KEYS = (
    Key("subgoal_steps", 25, COUNT, "c: how far ahead the high actor's subgoal (the low actor's goal) lies"),
    Key("rep_dim", 10, COUNT, "the width of the goal representation φ and of the high actor's latent"),
    Key("expectile", 0.7, FRACTION, "the IVL expectile of the value"),
    Key("high_alpha", 3.0, NON_NEGATIVE, "the high actor's AWR temperature"),
    Key("low_alpha", 3.0, NON_NEGATIVE, "the low actor's AWR temperature"),
    Key(
        "awr_form",
        "multiply",
        ("multiply", "divide"),
        "AWR weights exp(alpha·A) or exp(A/alpha) (decisions: AWR multiplies the advantage)",
    ),
)


class HIQL(Agent):
    name = "hiql"
    target_networks = ("value",)

    def build_networks(self):
        rep = self.config["rep_dim"]
        return {
            "phi": GoalRep(self.hidden_dims, rep),
            "value": value_ensemble(self.hidden_dims),
            "high_actor": GaussianActor(self.hidden_dims, rep),
            "low_actor": GaussianActor(self.hidden_dims, self.action_dim),
        }

    def example_inputs(self):
        s, z = self.zeros(self.obs_dim), self.zeros(self.config["rep_dim"])
        return {"phi": (s, s), "value": (s, z), "high_actor": (s, s), "low_actor": (s, z)}

    def sampler_config(self):
        c = self.config
        return SamplerConfig(
            c["batch_size"],
            c["discount"],
            value_goals=self.goal_mix("value"),
            actor_goals=self.goal_mix("actor"),
            subgoal_steps=c["subgoal_steps"],
        )

    def values(self, params, observations, goals, value_params=None):
        """V_e(s, g) = MLP_e([s, phi([s; g])]), shape [2, batch]; phi always online."""
        z = self.apply(params, "phi", observations, goals)
        return self.nets["value"].apply(value_params or params["value"], observations, z)

    def awr(self, advantages, alpha):
        return awr_weights(advantages, alpha, self.config["awr_form"] == "divide")

    def loss(self, params, target_params, batch, key):
        c = self.config
        s, s_next, g = batch["observations"], batch["next_observations"], batch["value_goals"]
        rewards, masks = batch["rewards"], batch["masks"]
        frozen = jax.lax.stop_gradient(params)

        # IVL: each member regresses on its own target head; the expectile weight's sign comes from
        # the min of the target heads at s' minus their mean at s.
        z = self.apply(params, "phi", s, g)
        target_next = self.values(frozen, s_next, g, target_params["value"])
        target_cur = self.nets["value"].apply(target_params["value"], s, jax.lax.stop_gradient(z))
        advantage = rewards + c["discount"] * masks * target_next.min(0) - target_cur.mean(0)
        targets = rewards + c["discount"] * masks * target_next
        residual = targets - self.nets["value"].apply(params["value"], s, z)
        weight = jnp.where(advantage < 0, 1.0 - c["expectile"], c["expectile"])
        value_loss = (weight * jnp.square(residual)).mean(1).sum()

        # Low actor: toward the subgoal w = min(i + c, e(i)), advantage of one step.
        s_w = batch["low_actor_goals"]
        z_w = self.apply(frozen, "phi", s, s_w)
        low_adv = self.values(frozen, s_next, s_w).mean(0) - self.nets["value"].apply(frozen["value"], s, z_w).mean(0)
        low_log_prob = gaussian_log_prob(self.apply(params, "low_actor", s, z_w), batch["actions"])
        low_actor_loss = -(self.awr(low_adv, c["low_alpha"]) * low_log_prob).mean()

        # High actor: predicts phi([s; s_target]) of the state c steps ahead toward the goal.
        g_h, s_target = batch["high_actor_goals"], batch["high_actor_targets"]
        high_adv = self.values(frozen, s_target, g_h).mean(0) - self.values(frozen, s, g_h).mean(0)
        z_target = self.apply(frozen, "phi", s, s_target)
        high_log_prob = gaussian_log_prob(self.apply(params, "high_actor", s, g_h), z_target)
        high_actor_loss = -(self.awr(high_adv, c["high_alpha"]) * high_log_prob).mean()

        total = value_loss + low_actor_loss + high_actor_loss
        return total, {
            "value_loss": value_loss,
            "low_actor_loss": low_actor_loss,
            "high_actor_loss": high_actor_loss,
            "value_mean": target_cur.mean(),
            "low_advantage": low_adv.mean(),
            "high_advantage": high_adv.mean(),
        }

    def act(self, params, observations, goals, key):
        z = length_normalize(self.apply(params, "high_actor", observations, goals))
        return jnp.clip(self.apply(params, "low_actor", observations, z), -1.0, 1.0)[:, None, :]
