"""GCBC: goal-conditioned behavioural cloning.

A constant-std Gaussian pi(a | s, g) maximizes the likelihood of dataset actions toward actor goals
(uniform future states of the same trajectory). Acts with the mean.
"""

import jax.numpy as jnp

from hiqc.agents.base import Agent
from hiqc.data.sampler import SamplerConfig
from hiqc.nets import GaussianActor, gaussian_log_prob

# Only shared keys: the `actor` goal mixture is the goals the actor imitates toward.
KEYS = ()


class GCBC(Agent):
    name = "gcbc"

    def build_networks(self):
        return {"actor": GaussianActor(self.hidden_dims, self.action_dim)}

    def example_inputs(self):
        return {"actor": (self.zeros(self.obs_dim), self.zeros(self.obs_dim))}

    def sampler_config(self):
        c = self.config
        return SamplerConfig(c["batch_size"], c["discount"], actor_goals=self.goal_mix("actor"))

    def loss(self, params, target_params, batch, key):
        mean = self.apply(params, "actor", batch["observations"], batch["actor_goals"])
        log_prob = gaussian_log_prob(mean, batch["actions"])
        actor_loss = -log_prob.mean()
        return actor_loss, {"actor_loss": actor_loss, "bc_log_prob": log_prob.mean()}

    def act(self, params, observations, goals, key):
        return jnp.clip(self.apply(params, "actor", observations, goals), -1.0, 1.0)[:, None, :]
