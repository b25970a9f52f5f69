"""HGCBC: hierarchical goal-conditioned BC (decisions: HGCBC reading B).

Reading B (default, `hierarchy_reading: B`): HiQC's high level (φ, V_H with c-step IVL, π_H by AWR
toward the latent subgoal), and a Gaussian low level trained by unweighted BC on
π_L(a_i | s_i, sg φ([s_i; s_w])), w = min(i + c, e(i)). Reading A: no value at all; π_H is Gaussian BC
on the raw subgoal state s_ĩ and π_L is BC toward the raw s_w.

The low level predicts `chunk_len` actions (one here; HGCBCAC's k), executed open-loop, with the high
level re-queried before every chunk (every step for HGCBC).
"""

import jax
import jax.numpy as jnp

from hiqc.agents.hierarchy import Hierarchical
from hiqc.config_keys import Key, keys_of
from hiqc.data.sampler import SamplerConfig
from hiqc.nets import GaussianActor, gaussian_log_prob

KEYS = (
    *keys_of("hierarchy"),
    Key(
        "hierarchy_reading",
        "B",
        ("B", "A"),
        "B: HiQC's high level; A: BC at both levels toward raw subgoals, reading of the high-level keys "
        "only subgoal_steps and the actor goal mixture (decisions: HGCBC reading B)",
    ),
)


class HGCBC(Hierarchical):
    name = "hgcbc"

    @property
    def raw_subgoals(self) -> bool:
        return self.config["hierarchy_reading"] == "A"

    @property
    def target_networks(self):
        return () if self.raw_subgoals else ("high_value",)

    def build_networks(self):
        low_actor = GaussianActor(self.hidden_dims, self.chunk_len * self.action_dim)
        if self.raw_subgoals:
            return {"high_actor": GaussianActor(self.hidden_dims, self.obs_dim), "low_actor": low_actor}
        return {**self.high_networks(), "low_actor": low_actor}

    def example_inputs(self):
        s = self.zeros(self.obs_dim)
        if self.raw_subgoals:
            return {"high_actor": (s, s), "low_actor": (s, s)}
        return {**self.high_example_inputs(), "low_actor": (s, self.zeros(self.config["rep_dim"]))}

    def sampler_config(self):
        if not self.raw_subgoals:
            return self.hierarchical_sampler(chunk_size=self.chunk_len)
        c = self.config
        return SamplerConfig(
            c["batch_size"],
            c["discount"],
            actor_goals=self.goal_mix("actor"),
            subgoal_steps=c["subgoal_steps"],
            chunk_size=self.chunk_len,
        )

    def loss(self, params, target_params, batch, key):
        s, s_w = batch["observations"], batch["low_actor_goals"]
        if self.raw_subgoals:
            high_mean = self.apply(params, "high_actor", s, batch["high_actor_goals"])
            high_loss = -gaussian_log_prob(high_mean, batch["high_actor_targets"]).mean()
            metrics = {"high_actor_loss": high_loss}
            low_goals = s_w
        else:
            value_loss, value_metrics = self.high_value_loss(
                params, target_params, batch, self.encode(params, s, batch["value_goals"])
            )
            actor_loss, actor_metrics = self.high_actor_loss(params, batch)
            high_loss, metrics = value_loss + actor_loss, {**value_metrics, **actor_metrics}
            low_goals = self.encode(jax.lax.stop_gradient(params), s, s_w)
        low_log_prob = gaussian_log_prob(self.apply(params, "low_actor", s, low_goals), batch["action_chunks"])
        low_loss = -low_log_prob.mean()
        return high_loss + low_loss, {**metrics, "low_actor_loss": low_loss}

    def act(self, params, observations, goals, key):
        if self.raw_subgoals:
            subgoals = self.apply(params, "high_actor", observations, goals)
        else:
            subgoals = self.subgoal(params, observations, goals)
        chunks = jnp.clip(self.apply(params, "low_actor", observations, subgoals), -1.0, 1.0)
        return chunks.reshape(observations.shape[0], self.chunk_len, self.action_dim)
