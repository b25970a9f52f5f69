"""HGCBC and HGCBCAC in reading A (`hierarchy_reading: A`; decisions: HGCBC reading B): no value at all.

π_H is Gaussian BC on the raw state s_ĩ c steps ahead, and π_L(a_{i:i+k} | s_i, s_w) is Gaussian BC
toward the raw c-step subgoal w = min(i + c, e(i)). Acting, π_L heads for π_H's mean, with its
k = `chunk_len` actions open-loop and the high level re-queried before every chunk.
"""

from hiqc.agents.hgcbc import HGCBC
from hiqc.data.sampler import SamplerConfig
from hiqc.nets import GaussianActor, gaussian_log_prob


class RawSubgoalHGCBC(HGCBC):
    """Config keys: of `Hierarchical`'s only `subgoal_steps` and the `actor` goal mixture, and HGCBCAC's
    `chunk_size` where the method has it."""

    target_networks = ()

    def build_networks(self):
        return {"high_actor": GaussianActor(self.hidden_dims, self.obs_dim), "low_actor": self.low_actor_network()}

    def example_inputs(self):
        s = self.zeros(self.obs_dim)
        return {"high_actor": (s, s), "low_actor": (s, s)}

    def sampler_config(self):
        c = self.config
        return SamplerConfig(
            c["batch_size"],
            c["discount"],
            actor_goals=self.goal_mix("actor"),
            subgoal_steps=c["subgoal_steps"],
            chunk_size=self.chunk_len,
        )

    def subgoal(self, params, observations, goals):
        """The raw state π_L heads for: π_H's mean."""
        return self.apply(params, "high_actor", observations, goals)

    def loss(self, params, target_params, batch, key):
        high_means = self.subgoal(params, batch["observations"], batch["high_actor_goals"])
        high_loss = -gaussian_log_prob(high_means, batch["high_actor_targets"]).mean()
        low_loss = self.low_actor_loss(params, batch, batch["low_actor_goals"])
        return high_loss + low_loss, {"high_actor_loss": high_loss, "low_actor_loss": low_loss}
