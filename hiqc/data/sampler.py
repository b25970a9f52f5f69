"""The one batch sampler of every method, jitted and on the device.

A method asks for what it needs through a static :class:`SamplerConfig`; `sample_batch` draws start
rows, relabels goals, and gathers observations, actions, action chunks and multi-step windows, all
inside the trajectory of the start row. Goals are dataset rows, and "success" is row identity
(goal row == row), never state equality.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from hiqc.data.dataset import Dataset
from hiqc.errors import fail


@dataclasses.dataclass(frozen=True)
class GoalMix:
    """Probabilities of relabelling with the current row, a future row of the trajectory, or a random
    row, and how future rows are drawn: geometric offsets at the discount, or uniform."""

    p_cur: float
    p_traj: float
    p_rand: float
    geometric: bool

    def __post_init__(self):
        probs = (self.p_cur, self.p_traj, self.p_rand)
        if min(probs) < 0 or abs(sum(probs) - 1.0) > 1e-6:
            fail(f"goal probabilities (p_cur, p_traj, p_rand) must be >= 0 and sum to 1; got {probs}")


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """What a method's batches hold. Every field other than the batch size adds entries to a batch.

    value_goals:   relabelled value goals with one-step success/reward/mask.
    actor_goals:   flat actor goals; with `subgoal_steps` they instead drive the high-level actor goal.
    subgoal_steps: c, HIQL's hierarchical goals: low subgoal min(i+c, e), high goal and target.
    value_window:  H, multi-step value targets toward the value goal
                   (decisions: window clipped at goal and trajectory end).
    chunk_size:    K, action chunks a_{i:i+K}, the K-step next state s_{i+K} and a K-step window.
                   The dataset's start rows must be narrowed to i + K <= e(i) (`to_device`).
    clip_actions:  clip dataset actions to +-(1 - 1e-5) (flow and chunk policies).
    """

    batch_size: int
    discount: float
    value_goals: GoalMix | None = None
    actor_goals: GoalMix | None = None
    subgoal_steps: int | None = None
    value_window: int | None = None
    chunk_size: int | None = None
    clip_actions: bool = False


def uniform_rows(key: jax.Array, rows: jax.Array, shape) -> jax.Array:
    return rows[jax.random.randint(key, shape, 0, rows.shape[0])]


def geometric_offsets(u: jax.Array, discount: float) -> jax.Array:
    """Offsets o ~ Geometric(1 - discount) on {1, 2, ...} from uniform draws u in [0, 1), as floats.

    Inverse-CDF on 1 - u, which lies in (0, 1]: u = 0 gives the offset 1, never log(0) = -inf, whose
    integer cast would be an arbitrary row.
    """
    return jnp.floor(jnp.log1p(-u) / jnp.log(discount)) + 1.0


def trajectory_goals(key, rows, traj_end, geometric: bool, discount: float) -> jax.Array:
    """A future row of the same trajectory, strictly after `rows` unless the row is its own end.

    Only offsets (at most a trajectory's length) pass through float32, never row indices, so the
    goals are exact however many rows the dataset has (float32 holds integers exactly up to 2^24).
    """
    u = jax.random.uniform(key, rows.shape)
    span = traj_end - rows
    if geometric:
        # Clipped at the trajectory end while still a float, then cast.
        return rows + jnp.minimum(geometric_offsets(u, discount), span.astype(jnp.float32)).astype(jnp.int32)
    # Uniform over {i+1, ..., e(i)}; rounding gives both endpoints half weight, as in OGBench.
    nearest = jnp.minimum(rows + 1, traj_end)
    return traj_end - jnp.round(u * (traj_end - nearest).astype(jnp.float32)).astype(jnp.int32)


def mixture_goals(key, data: Dataset, rows, traj_end, mix: GoalMix, discount: float) -> jax.Array:
    """Goal rows from the (p_cur, p_traj, p_rand) mixture; the marginals are exactly the three
    probabilities. Draw order: random goal, trajectory goal, trajectory-vs-random coin, current coin."""
    if mix.p_cur == 1.0:
        return rows
    key_rand, key_traj, key_pick, key_cur = jax.random.split(key, 4)
    random_goals = uniform_rows(key_rand, data.goal_rows, rows.shape)
    traj_goals = trajectory_goals(key_traj, rows, traj_end, mix.geometric, discount)
    pick_traj = jax.random.uniform(key_pick, rows.shape) < mix.p_traj / (1.0 - mix.p_cur)
    goals = jnp.where(pick_traj, traj_goals, random_goals)
    return jnp.where(jax.random.uniform(key_cur, rows.shape) < mix.p_cur, rows, goals)


def goal_window(rows, goals, traj_end, horizon: int) -> tuple[jax.Array, jax.Array]:
    """(n, success) of an H-step window from `rows` toward `goals`
    (decisions: window clipped at goal and trajectory end).

    n is the number of real steps the window covers: the steps to the goal when it lies inside the
    window, else H, cut short at the trajectory end. success is 1 only when the window ends on the
    goal itself; a window truncated by the trajectory end without the goal is not a success.
    """
    delta = goals - rows
    n_max = jnp.minimum(horizon, traj_end - rows)
    steps = jnp.where((delta >= 0) & (delta < n_max), delta, n_max)
    success = (delta == steps) & (steps < horizon)
    return steps, success.astype(jnp.float32)


def sample_batch(key: jax.Array, data: Dataset, config: SamplerConfig) -> dict[str, jax.Array]:
    """One batch of `config.batch_size` samples; call it inside jit (the config is static)."""
    B = config.batch_size
    key_start, key_value, key_actor = jax.random.split(key, 3)
    rows = uniform_rows(key_start, data.start_rows, (B,))
    traj_end = data.traj_end[rows]
    obs = data.observations
    actions = data.actions
    if config.clip_actions:
        actions = jnp.clip(actions, -1.0 + 1e-5, 1.0 - 1e-5)

    batch = {
        "observations": obs[rows],
        "next_observations": obs[rows + 1],
        "actions": actions[rows],
    }

    if config.value_goals is not None:
        goals = mixture_goals(key_value, data, rows, traj_end, config.value_goals, config.discount)
        successes = (goals == rows).astype(jnp.float32)
        batch.update(value_goals=obs[goals], successes=successes, rewards=successes - 1.0, masks=1.0 - successes)
        if config.value_window is not None:
            steps, window_success = goal_window(rows, goals, traj_end, config.value_window)
            batch.update(window_steps=steps, window_successes=window_success, window_observations=obs[rows + steps])
        if config.chunk_size is not None:
            steps, chunk_success = goal_window(rows, goals, traj_end, config.chunk_size)
            batch.update(chunk_steps=steps, chunk_successes=chunk_success)

    if config.subgoal_steps is not None:
        if config.actor_goals is None:
            fail("subgoal_steps needs actor_goals (the high-level actor's goal mixture)")
        c = config.subgoal_steps
        key_traj, key_rand, key_pick = jax.random.split(key_actor, 3)
        traj_goals = trajectory_goals(key_traj, rows, traj_end, config.actor_goals.geometric, config.discount)
        random_goals = uniform_rows(key_rand, data.goal_rows, (B,))
        pick_random = jax.random.uniform(key_pick, (B,)) < config.actor_goals.p_rand
        window_end = jnp.minimum(rows + c, traj_end)
        high_goals = jnp.where(pick_random, random_goals, traj_goals)
        # A trajectory goal clips the high-level target at the goal; a random goal only at e(i).
        high_targets = jnp.where(pick_random, window_end, jnp.minimum(rows + c, traj_goals))
        batch.update(
            low_actor_goals=obs[window_end],
            high_actor_goals=obs[high_goals],
            high_actor_targets=obs[high_targets],
        )
    elif config.actor_goals is not None:
        goals = mixture_goals(key_actor, data, rows, traj_end, config.actor_goals, config.discount)
        batch["actor_goals"] = obs[goals]

    if config.chunk_size is not None:
        K = config.chunk_size
        offsets = rows[:, None] + jnp.arange(K)[None, :]
        # Start rows satisfy i + K <= e(i), so the clip and the validity mask are a safety net only.
        chunk_rows = jnp.minimum(offsets, traj_end[:, None])
        batch.update(
            action_chunks=actions[chunk_rows].reshape(B, K * data.action_dim),
            chunk_valids=(offsets <= traj_end[:, None]).astype(jnp.float32),
            chunk_observations=obs[jnp.minimum(rows + K, traj_end + 1)],
        )
    return batch
