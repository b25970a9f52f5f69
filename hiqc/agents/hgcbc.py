"""HGCBC: hierarchical goal-conditioned BC (decisions: HGCBC reading B).

HiQC's high level (φ, V_H with c-step IVL, π_H by AWR toward the latent subgoal), and a Gaussian low
level trained by unweighted BC on π_L(a_i | s_i, sg φ([s_i; s_w])), w = min(i + c, e(i)). Reading A
(`hierarchy_reading: A`) is `hgcbc_raw.RawSubgoalHGCBC`.

The low level predicts `chunk_len` actions (one here; HGCBCAC's k), executed open-loop, with the high
level re-queried before every chunk (every step for HGCBC).
"""

import jax
import jax.numpy as jnp

from hiqc.agents.hierarchy import Hierarchical
from hiqc.config_keys import Key, keys_of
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

    def build_networks(self):
        return {**self.high_networks(), "low_actor": self.low_actor_network()}

    def example_inputs(self):
        s, z = self.zeros(self.obs_dim), self.zeros(self.config["rep_dim"])
        return {**self.high_example_inputs(), "low_actor": (s, z)}

    def sampler_config(self):
        return self.hierarchical_sampler(chunk_size=self.chunk_len)

    def low_actor_network(self):
        return GaussianActor(self.hidden_dims, self.chunk_len * self.action_dim)

    def low_actor_loss(self, params, batch, goals):
        """Unweighted BC of π_L(a_{i:i+k} | s_i, goals)."""
        means = self.apply(params, "low_actor", batch["observations"], goals)
        return -gaussian_log_prob(means, batch["action_chunks"]).mean()

    def loss(self, params, target_params, batch, key):
        s = batch["observations"]
        value_loss, value_metrics = self.high_value_loss(
            params, target_params, batch, self.encode(params, s, batch["value_goals"])
        )
        actor_loss, actor_metrics = self.high_actor_loss(params, batch)
        low_goals = self.encode(jax.lax.stop_gradient(params), s, batch["low_actor_goals"])
        low_loss = self.low_actor_loss(params, batch, low_goals)
        total = value_loss + actor_loss + low_loss
        return total, {**value_metrics, **actor_metrics, "low_actor_loss": low_loss}

    def act(self, params, observations, goals, key):
        subgoals = self.subgoal(params, observations, goals)
        chunks = jnp.clip(self.apply(params, "low_actor", observations, subgoals), -1.0, 1.0)
        return chunks.reshape(observations.shape[0], self.chunk_len, self.action_dim)
