"""QC: Q-chunking in the DQC repository's formulation (decisions: QC/DQC 0/1 reward).

One chunk critic Q_e(s, g, a_{i:i+h}) over the same h actions the policy executes (h = h_a =
`chunk_size`), trained by expectile-weighted BCE toward the h-step 0/1 target; everything else (the
κ_b-quantile value backup, the goal-free flow policy, best-of-N acting) is `QChunking`'s.
"""

from hiqc.agents.chunking import QChunking, expectile_bce
from hiqc.config_keys import COUNT, FRACTION, Key, keys_of

KEYS = (
    *keys_of("chunking"),
    Key("chunk_size", 5, COUNT, "h = h_a: the actions of the critic's chunk, the TD window and the executed chunk"),
    Key("critic_expectile", 0.5, FRACTION, "the expectile weight of the critic's BCE (decisions: QC critic expectile)"),
)


class QC(QChunking):
    name = "qc"

    @property
    def critic_horizon(self):
        return self.config["chunk_size"]

    @property
    def policy_horizon(self):
        return self.config["chunk_size"]

    def critic_loss(self, params, target_params, batch, td_targets):
        logits = self.apply(params, "critic", batch["observations"], batch["value_goals"], batch["action_chunks"])
        critic_loss = expectile_bce(logits, td_targets[None], self.config["critic_expectile"]).mean()
        return critic_loss, {"critic_loss": critic_loss, "q_mean": logits.mean()}
