"""DQC: decoupled Q-chunking.

A chunk critic Q^h_e(s, g, a_{i:i+h}) learns the h-step 0/1 target by BCE; the partial-chunk critic
`critic` = Q^a_e(s, g, a_{i:i+h_a}) distils it member by member with a κ_d-expectile BCE, so that with
κ_d > 0.5 it is optimistic over the unseen tail a_{i+h_a:i+h}. The value backup, the flow policy over
h_a actions and best-of-N acting are `QChunking`'s.
"""

import jax
import optax

from hiqc.agents.chunking import QChunking, expectile_bce
from hiqc.config_keys import COUNT, FRACTION, AtMost, Key, keys_of
from hiqc.nets import value_ensemble

KEYS = (
    *keys_of("chunking"),
    Key("critic_horizon", 25, COUNT, "h: the chunk critic's actions and the TD window"),
    Key("policy_horizon", 5, COUNT, "h_a: the actions the policy generates and executes, scored by `critic`"),
    AtMost("policy_horizon", "critic_horizon", "the policy's chunk is a prefix of the critic's"),
    Key("distill_expectile", 0.5, FRACTION, "κ_d: the expectile with which `critic` distils the chunk critic"),
)


class DQC(QChunking):
    name = "dqc"

    @property
    def critic_horizon(self):
        return self.config["critic_horizon"]

    @property
    def policy_horizon(self):
        return self.config["policy_horizon"]

    def critic_networks(self):
        return {"chunk_critic": value_ensemble(self.hidden_dims)}

    def critic_loss(self, params, target_params, batch, td_targets):
        s, g = batch["observations"], batch["value_goals"]
        chunk_logits = self.apply(params, "chunk_critic", s, g, batch["action_chunks"])
        chunk_loss = optax.sigmoid_binary_cross_entropy(chunk_logits, td_targets[None]).mean()
        distill_targets = jax.lax.stop_gradient(jax.nn.sigmoid(chunk_logits))
        partial_logits = self.apply(params, "critic", s, g, self.policy_chunks(batch))
        valid = batch["chunk_valids"][:, self.policy_horizon - 1]
        distill_loss = (expectile_bce(partial_logits, distill_targets, self.config["distill_expectile"]) * valid).mean()
        return chunk_loss + distill_loss, {
            "chunk_critic_loss": chunk_loss,
            "distill_loss": distill_loss,
            "chunk_q_mean": chunk_logits.mean(),
            "q_mean": partial_logits.mean(),
        }
