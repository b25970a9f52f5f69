"""The high level shared by HiQC, HGCBC and HGCBCAC (HiQC's L1-L2; decisions: HGCBC reading B).

HIQL's goal representation φ([s; g]) feeds an ensemble V_H(s, g) = MLP_e([s, φ]) trained by implicit
V-learning on **c-step** windows (clipped at the goal, a success, and at the trajectory end, not a
success; decisions: window clipped at goal and trajectory end). The high actor π_H(z | s, g) is a
constant-std Gaussian over the latent, trained by AWR toward sg(φ([s; s_ĩ])) of the state c steps ahead. φ
is trained by the value loss only; everything else sees it under stop-gradient.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hiqc.agents.base import Agent
from hiqc.config_keys import COUNT, FRACTION, Key, keys_of
from hiqc.data.sampler import SamplerConfig
from hiqc.nets import GaussianActor, GoalRep, awr_weights, gaussian_log_prob, length_normalize, value_ensemble

# `Hierarchical`'s, besides its subclass's. The `value` goal mixture is V_H's goals, the `actor` one π_H's.
KEYS = (
    *keys_of("hiql", "rep_dim", "high_alpha", "awr_form"),  # HIQL's φ and high actor
    Key("subgoal_steps", 25, COUNT, "c: the length of V_H's windows and how far ahead π_H's subgoal lies"),
    Key("high_expectile", 0.5, FRACTION, "the IVL expectile of V_H (decisions: two expectiles)"),
    Key("window_reward", "discounted_sum", ("discounted_sum", "single"), "(decisions: summed window reward)"),
    Key("goal_rep_input", "state_goal", ("state_goal", "goal"), "φ's input (decisions: φ reads state and goal)"),
)


def window_returns(steps, successes, one_step_rewards, discount: float, form: str):
    """(R, γ^n·m) of a window of n real steps toward the goal; the target is R + γ^n·m·V(s_{i+n}).

    "discounted_sum" (decisions: summed window reward): R = -(1 - γ^n)/(1 - γ), the n rewards of -1 before
    the goal or the window's end. "single": the literal one reward r(s_i, g) = 1[j = i] - 1 per window.
    """
    discount_n = discount**steps
    returns = one_step_rewards if form == "single" else -(1.0 - discount_n) / (1.0 - discount)
    return returns, discount_n * (1.0 - successes)


class Hierarchical(Agent):
    """φ, V_H (with a target copy of its MLPs) and π_H, their losses, and the subgoal a policy acts toward."""

    target_networks = ("high_value",)

    @property
    def chunk_len(self) -> int:
        """Actions per low-level query, executed open-loop: the method's `chunk_size` (HiQC's and
        HGCBCAC's k), or 1 where it has none."""
        return self.config.get("chunk_size", 1)

    @property
    def action_horizon(self):
        return self.chunk_len

    @property
    def start_horizon(self):
        return self.chunk_len

    def high_networks(self):
        rep = self.config["rep_dim"]
        return {
            "phi": GoalRep(self.hidden_dims, rep),
            "high_value": value_ensemble(self.hidden_dims),
            "high_actor": GaussianActor(self.hidden_dims, rep),
        }

    def high_example_inputs(self):
        s, z = self.zeros(self.obs_dim), self.zeros(self.config["rep_dim"])
        return {"phi": self.rep_inputs(s, s), "high_value": (s, z), "high_actor": (s, s)}

    def hierarchical_sampler(self, **low_level) -> SamplerConfig:
        """Value goals with c-step windows, HIQL's subgoals w and high-level goals/targets, plus `low_level`."""
        c = self.config
        return SamplerConfig(
            c["batch_size"],
            c["discount"],
            value_goals=self.goal_mix("value"),
            actor_goals=self.goal_mix("actor"),
            subgoal_steps=c["subgoal_steps"],
            value_window=c["subgoal_steps"],
            **low_level,
        )

    def rep_inputs(self, observations, goals):
        """φ's inputs: [s; g] (decisions: φ reads state and goal), or the goal alone
        (`goal_rep_input: goal`, as a zero-width s)."""
        if self.config["goal_rep_input"] == "goal":
            return observations[:, :0], goals
        return observations, goals

    def encode(self, params, observations, goals):
        return self.apply(params, "phi", *self.rep_inputs(observations, goals))

    def high_values(self, params, observations, goals, value_params=None):
        """V_H,e(s, g), shape [2, batch]; φ always online."""
        z = self.encode(params, observations, goals)
        return self.nets["high_value"].apply(value_params or params["high_value"], observations, z)

    def awr(self, advantages, alpha):
        return awr_weights(advantages, alpha, self.config["awr_form"] == "divide")

    def subgoal(self, params, observations, goals):
        """The latent the low level acts toward: π_H's mean, length-normalized to √rep_dim
        (decisions: subgoal is π_H's mean)."""
        return length_normalize(self.apply(params, "high_actor", observations, goals))

    def high_value_loss(self, params, target_params, batch, z):
        """L1: c-step IVL. Each member regresses on its own target head at s_{i+n}; the expectile weight's
        sign is the target heads' min at s_{i+n} minus their mean at s_i.

        `z` is φ([s; g]) of the value goals with online parameters (L1 is what trains φ); the caller
        computes it so that a low level reading sg(z) does not evaluate φ a second time.
        """
        c = self.config
        s, g = batch["observations"], batch["value_goals"]
        returns, bootstrap = window_returns(
            batch["window_steps"], batch["window_successes"], batch["rewards"], c["discount"], c["window_reward"]
        )
        target_next = self.high_values(
            jax.lax.stop_gradient(params), batch["window_observations"], g, target_params["high_value"]
        )
        target_cur = self.nets["high_value"].apply(target_params["high_value"], s, jax.lax.stop_gradient(z))
        advantage = returns + bootstrap * target_next.min(0) - target_cur.mean(0)
        residual = returns + bootstrap * target_next - self.nets["high_value"].apply(params["high_value"], s, z)
        weight = jnp.where(advantage < 0, 1.0 - c["high_expectile"], c["high_expectile"])
        loss = (weight * jnp.square(residual)).mean(1).sum()
        return loss, {"high_value_loss": loss, "high_value_mean": target_cur.mean()}

    def high_actor_loss(self, params, batch):
        """L2: AWR on log π_H(sg φ([s; s_ĩ]) | s, g_h) with A_H = mean V_H(s_ĩ, g_h) - mean V_H(s, g_h)."""
        s, g_h, s_target = batch["observations"], batch["high_actor_goals"], batch["high_actor_targets"]
        frozen = jax.lax.stop_gradient(params)
        advantage = self.high_values(frozen, s_target, g_h).mean(0) - self.high_values(frozen, s, g_h).mean(0)
        log_prob = gaussian_log_prob(self.apply(params, "high_actor", s, g_h), self.encode(frozen, s, s_target))
        loss = -(self.awr(advantage, self.config["high_alpha"]) * log_prob).mean()
        return loss, {"high_actor_loss": loss, "high_advantage": advantage.mean()}
