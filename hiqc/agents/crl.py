"""CRL: contrastive reinforcement learning.

Each of two critic members has its own encoders phi(s, a) and psi(g); the logit f(s, a, g) =
phi . psi / sqrt(d) is trained by binary cross-entropy to tell each row's own future goal from the other
rows' goals. No reward, no mask, no target network. The Gaussian actor is trained by DDPG+BC on the
min of the two logits. Acts with the mean.
"""

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from hiqc.agents.base import Agent
from hiqc.config_keys import COUNT, NON_NEGATIVE, Default, Key
from hiqc.data.sampler import SamplerConfig
from hiqc.nets import MLP, GaussianActor, ddpgbc_actor_loss, ensemble, gaussian_log_prob

# The `value` goal mixture is the contrastive positives, the `actor` one the goals the actor is trained toward.
KEYS = (
    Key("latent_dim", 512, COUNT, "d: the width of the encoders' outputs φ and ψ"),
    Key("alpha", 0.1, NON_NEGATIVE, "the weight of the BC term in DDPG+BC"),
    # Positives are future states of the row's own trajectory (decisions: CRL future-state positives).
    Default("value_p_cur", 0.0),
    Default("value_p_traj", 1.0),
    Default("value_p_rand", 0.0),
)


class ContrastiveEncoders(nn.Module):
    """One critic member's pair: phi([s, a]) and psi(g), each an MLP to `latent_dim`."""

    hidden_dims: Sequence[int]
    latent_dim: int

    @nn.compact
    def __call__(self, observations, actions, goals):
        phi = MLP(self.hidden_dims, self.latent_dim, layer_norm=True)(jnp.concatenate([observations, actions], -1))
        psi = MLP(self.hidden_dims, self.latent_dim, layer_norm=True)(goals)
        return phi, psi


class CRL(Agent):
    name = "crl"

    def build_networks(self):
        c = self.config
        encoders = ensemble(ContrastiveEncoders, 2)(self.hidden_dims, c["latent_dim"])
        return {"critic": encoders, "actor": GaussianActor(self.hidden_dims, self.action_dim)}

    def example_inputs(self):
        s, a = self.zeros(self.obs_dim), self.zeros(self.action_dim)
        return {"critic": (s, a, s), "actor": (s, s)}

    def sampler_config(self):
        c = self.config
        return SamplerConfig(
            c["batch_size"], c["discount"], value_goals=self.goal_mix("value"), actor_goals=self.goal_mix("actor")
        )

    def critic_logits(self, params, observations, actions, goals):
        """f_e(s_i, a_i, g_i) for matching rows, shape [2, batch]."""
        phi, psi = self.apply(params, "critic", observations, actions, goals)
        return (phi * psi).sum(-1) / math.sqrt(self.config["latent_dim"])

    def loss(self, params, target_params, batch, key):
        c = self.config
        s, a = batch["observations"], batch["actions"]

        # logits[e, i, k] = f_e(s_i, a_i, g_k): row i's own goal is the positive, the others negatives.
        phi, psi = self.apply(params, "critic", s, a, batch["value_goals"])
        logits = jnp.einsum("eid,ekd->eik", phi, psi) / math.sqrt(c["latent_dim"])
        labels = jnp.eye(s.shape[0])
        contrastive_loss = optax.sigmoid_binary_cross_entropy(logits, labels).mean()

        g_a = batch["actor_goals"]
        mean = self.apply(params, "actor", s, g_a)
        log_prob = gaussian_log_prob(mean, a)
        q_pi = self.critic_logits(jax.lax.stop_gradient(params), s, jnp.clip(mean, -1.0, 1.0), g_a).min(0)
        actor_loss, q_term, bc_term = ddpgbc_actor_loss(q_pi, log_prob, c["alpha"])

        positives = jnp.diagonal(logits, axis1=1, axis2=2)
        negatives_mean = (logits.sum((1, 2)) - positives.sum(1)) / (labels.size - labels.shape[0])
        return contrastive_loss + actor_loss, {
            "contrastive_loss": contrastive_loss,
            "actor_loss": actor_loss,
            "actor_q_term": q_term,
            "actor_bc_term": bc_term,
            "actor_q": q_pi.mean(),
            "bc_log_prob": log_prob.mean(),
            "logits_pos": positives.mean(),
            "logits_neg": negatives_mean.mean(),
            "categorical_accuracy": (logits.argmax(-1) == jnp.arange(s.shape[0])).mean(),
        }

    def act(self, params, observations, goals, key):
        return jnp.clip(self.apply(params, "actor", observations, goals), -1.0, 1.0)[:, None, :]
