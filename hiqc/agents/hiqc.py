"""HiQC: hierarchical implicit Q-chunking, with the readings of docs/decisions.md.

High level (`Hierarchical`): φ, V_H by c-step IVL (L1) and π_H by AWR toward the latent subgoal (L2).
Low level over k-action chunks, goals encoded by φ under stop-gradient:

- L3: V_L(s, z_v) is the `low_expectile` expectile of min_e Q̄_L(s, z_v, a_{i:i+k});
- L4: Q_L,e(s, z_v, a_{i:i+k}) regresses on R_L + γ^n·m_L·V_L(s_{i+k}, z_v'), with the k-step window of
  the same trajectory (n = k unless the goal is among the chunk's rows) and z_v' = φ([s_{i+k}; s_j])
  re-encoded at the bootstrap state (decisions: re-encoded bootstrap latent);
- L5: π_L(a_{i:i+k} | s, z_w) by advantage-weighted flow matching, A_L = min_e Q_L(s, z_w, a) - V_L(s, z_w)
  at the c-step subgoal z_w = φ([s; s_w]).

Acting: z = normalized mean of π_H, a chunk from π_L (10 Euler steps from sampled noise), k actions
open-loop. The high level is re-queried before every chunk, or (`high_requery: subgoal`) held for the
c // k whole chunks that fit in c steps, through the evaluator's held goals.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from hiqc.agents.chunking import ChunkPolicy
from hiqc.agents.hierarchy import Hierarchical, window_returns
from hiqc.config_keys import COUNT, FRACTION, NON_NEGATIVE, AtMost, Key, keys_of
from hiqc.nets import ValueHead, expectile_loss, value_ensemble

KEYS = (
    *keys_of("hierarchy"),
    *keys_of("chunking", "flow_steps"),
    Key("chunk_size", 5, COUNT, "k: the actions of a chunk, Q_L's input and its k-step window"),
    AtMost("chunk_size", "subgoal_steps", "a chunk must not run past the subgoal it heads for"),
    Key("low_expectile", 0.5, FRACTION, "V_L's expectile of min_e Q̄_L (decisions: two expectiles)"),
    Key("low_alpha", 3.0, NON_NEGATIVE, "π_L's AWR temperature"),
    Key("policy", "flow", ("flow", "gaussian"), "π_L's kind (decisions: advantage-weighted flow matching)"),
    Key(
        "high_requery",
        "chunk",
        ("chunk", "subgoal"),
        "query π_H before every chunk, or hold its subgoal for c // k chunks (decisions: re-query per chunk)",
    ),
    Key(
        "low_value_goals",
        "value_mixture",
        ("value_mixture", "subgoal"),
        "the goals Q_L and V_L learn toward (decisions: low-level value goals)",
    ),
    Key(
        "low_critic_goal",
        "latent",
        ("latent", "raw"),
        "Q_L and V_L read the goal's latent or the raw goal state (decisions: latent low-level goals)",
    ),
)


class LowGoals(NamedTuple):
    """What the low-level terms read toward their goals (`HiQC.low_goals`)."""

    critic: jax.Array  # Q_L and V_L's goal input at s (L3, L4)
    bootstrap: jax.Array  # V_L's goal input at s_{i+k} (L4)
    window: tuple[jax.Array, jax.Array, jax.Array]  # L4's k-step window: n, success, one-step reward
    actor: jax.Array  # π_L's, z_w (L5)
    advantage: jax.Array | None  # A_L's critics' goal input (L5); None: `critic`, whose outputs L5 reuses


class HiQC(Hierarchical):
    name = "hiqc"
    target_networks = ("high_value", "low_critic")

    @property
    def policy(self) -> ChunkPolicy:
        c = self.config
        return ChunkPolicy(c["policy"], self.hidden_dims, self.chunk_len * self.action_dim, c["flow_steps"])

    @property
    def raw_critic_goals(self) -> bool:
        """Q_L and V_L on the raw goal state instead of its latent (decisions: latent low-level goals)."""
        return self.config["low_critic_goal"] == "raw"

    def build_networks(self):
        return {
            **self.high_networks(),
            "low_critic": value_ensemble(self.hidden_dims),
            "low_value": ValueHead(self.hidden_dims),
            "low_actor": self.policy.network(),
        }

    def example_inputs(self):
        s, z = self.zeros(self.obs_dim), self.zeros(self.config["rep_dim"])
        critic_goal = s if self.raw_critic_goals else z
        return {
            **self.high_example_inputs(),
            "low_critic": (s, critic_goal, self.zeros(self.chunk_len * self.action_dim)),
            "low_value": (s, critic_goal),
            "low_actor": self.policy.example_inputs(s, z),
        }

    def sampler_config(self):
        return self.hierarchical_sampler(chunk_size=self.chunk_len, clip_actions=True)

    def critic_goals(self, frozen, observations, goals):
        """The goal input of Q_L and V_L: sg φ([s; g]), or the raw goal state."""
        return goals if self.raw_critic_goals else self.encode(frozen, observations, goals)

    def low_goals(self, frozen, batch, z_value) -> LowGoals:
        """The goals of L3-L5, with each φ evaluated once.

        Q_L and V_L's goal rows (decisions: low-level value goals) are "value_mixture", the shared value
        goal j, whose sg φ at s is L1's `z_value`, with success iff j is among the chunk's k rows; or
        "subgoal", the c-step subgoal w = min(i + c, e(i)), which lies at least k rows ahead (k <= c and
        i + k <= e(i)), so a chunk never reaches it: n = k, no success, reward -1. They read the rows'
        latent, or the rows themselves (`critic_goals`). π_L reads z_w = sg φ([s; s_w]), and A_L's critics
        read w: with subgoal rows that is L3/L4's own input, so L5 reuses their outputs.
        """
        s, s_w = batch["observations"], batch["low_actor_goals"]
        z_w = self.encode(frozen, s, s_w)
        if self.config["low_value_goals"] == "subgoal":
            ones = jnp.ones_like(batch["rewards"])
            rows, latent, window = s_w, z_w, (self.chunk_len * ones, jnp.zeros_like(ones), -ones)
            advantage = None
        else:
            rows, latent = batch["value_goals"], jax.lax.stop_gradient(z_value)
            window = (batch["chunk_steps"], batch["chunk_successes"], batch["rewards"])
            advantage = s_w if self.raw_critic_goals else z_w
        critic = rows if self.raw_critic_goals else latent
        return LowGoals(critic, self.critic_goals(frozen, batch["chunk_observations"], rows), window, z_w, advantage)

    def low_advantage(self, params, observations, goals, chunks):
        """A_L = min_e Q_L(s, g, a) - V_L(s, g)."""
        q = self.apply(params, "low_critic", observations, goals, chunks)
        return q.min(0) - self.apply(params, "low_value", observations, goals)

    def loss(self, params, target_params, batch, key):
        c = self.config
        s, s_k, chunks = batch["observations"], batch["chunk_observations"], batch["action_chunks"]
        frozen = jax.lax.stop_gradient(params)
        z_value = self.encode(params, s, batch["value_goals"])
        high_value_loss, high_value_metrics = self.high_value_loss(params, target_params, batch, z_value)
        high_actor_loss, high_actor_metrics = self.high_actor_loss(params, batch)
        goals = self.low_goals(frozen, batch, z_value)

        # L3: V_L toward the target critics' min (GCIQL pattern).
        q_target = self.nets["low_critic"].apply(target_params["low_critic"], s, goals.critic, chunks).min(0)
        v = self.apply(params, "low_value", s, goals.critic)
        low_value_loss = expectile_loss(q_target - v, c["low_expectile"]).mean()

        # L4: k-step regression on the online V_L at s_{i+k} (no target for V_L).
        returns, bootstrap = window_returns(*goals.window, c["discount"], c["window_reward"])
        q_targets = returns + bootstrap * self.apply(frozen, "low_value", s_k, goals.bootstrap)
        q = self.apply(params, "low_critic", s, goals.critic, chunks)
        low_critic_loss = jnp.square(q_targets - q).mean(1).sum()

        # L5: advantage-weighted chunk policy toward the c-step subgoal.
        if goals.advantage is None:
            low_advantage = jax.lax.stop_gradient(q.min(0) - v)
        else:
            low_advantage = self.low_advantage(frozen, s, goals.advantage, chunks)
        errors = self.policy.errors(self.nets["low_actor"], params["low_actor"], key, s, goals.actor, chunks)
        low_actor_loss = (self.awr(low_advantage, c["low_alpha"]) * errors).mean()

        total = high_value_loss + high_actor_loss + low_value_loss + low_critic_loss + low_actor_loss
        return total, {
            **high_value_metrics,
            **high_actor_metrics,
            "low_value_loss": low_value_loss,
            "low_critic_loss": low_critic_loss,
            "low_actor_loss": low_actor_loss,
            "low_value_mean": v.mean(),
            "low_advantage": low_advantage.mean(),
        }

    @property
    def goal_hold_calls(self):
        return self.config["subgoal_steps"] // self.chunk_len if self.config["high_requery"] == "subgoal" else None

    def hold_goals(self, params, observations, goals, key):
        return self.subgoal(params, observations, goals)

    def act(self, params, observations, goals, key):
        """`goals` are the task goals, or the held latent subgoals under `high_requery: subgoal`."""
        held = self.config["high_requery"] == "subgoal"
        z = goals if held else self.subgoal(params, observations, goals)
        chunks = self.policy.sample(self.nets["low_actor"], params["low_actor"], key, observations, z)
        return chunks.reshape(observations.shape[0], self.chunk_len, self.action_dim)
