"""QC, DQC, HGCBC, HGCBCAC and HiQC: batches, losses against numpy on hand-made batches, acting,
evaluation with chunks, and one-line bad input.

The loss checks take the networks' outputs as given (random initial parameters, with targets
perturbed so that using the online network where the target belongs, or the reverse, shows) and
recompute every loss in numpy from the formulas (with the readings of docs/decisions.md).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import POINTMAZE

from hiqc.agents.chunking import PROBABILITY_CLIP, probability_logit, quantile_logit_loss
from hiqc.cli import main
from hiqc.data.dataset import to_device, trajectory_ends
from hiqc.data.sampler import sample_batch
from hiqc.evaluate import Evaluator
from hiqc.registry import resolve
from hiqc.train import init_state, make_agent

B = 6
OBS, ACT = 2, 2
SMALL = {"hidden_dims": [16, 16], "batch_size": 512}


def agent_for(method, **overrides):
    return make_agent(resolve(method, POINTMAZE, {**SMALL, **overrides}), OBS, ACT)


def perturbed_targets(agent, params):
    """Targets that differ from the online networks, so the two cannot be mixed up unnoticed."""
    return {name: jax.tree_util.tree_map(lambda x: 0.8 * x + 0.05, params[name]) for name in agent.target_networks}


def out(agent, params, name, *inputs):
    return np.asarray(agent.nets[name].apply(params[name], *inputs), np.float64)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def bce(logits, targets):
    return np.logaddexp(0.0, logits) - targets * logits


def gaussian_logp(mean, x):
    return -0.5 * np.sum((x - mean) ** 2, -1) - 0.5 * mean.shape[-1] * np.log(2 * np.pi)


def flow_errors(agent, params, name, key, s, cond, chunks):
    """The conditional flow-matching error, recomputed from the key as flow_matching_errors draws it."""
    key_noise, key_time = jax.random.split(key)
    noise = np.asarray(jax.random.normal(key_noise, chunks.shape))
    t = np.asarray(jax.random.uniform(key_time, chunks.shape[:1]))
    x_t = (1 - t[:, None]) * noise + t[:, None] * np.asarray(chunks)
    velocity = out(agent, params, name, s, cond, jnp.asarray(x_t, jnp.float32), jnp.asarray(t, jnp.float32))
    return np.mean((velocity - (np.asarray(chunks) - noise)) ** 2, -1)


def hand_batch(chunk_dim, seed=0):
    """States and goals at random; windows chosen to cover every case (goal inside, goal at the current
    row, full window, window cut by the trajectory end)."""
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.uniform(-1, 1, shape), jnp.float32)
    successes = jnp.array([0, 0, 1, 0, 0, 1], jnp.float32)  # goal row == current row
    return {
        "observations": f(B, OBS),
        "value_goals": f(B, OBS),
        "next_observations": f(B, OBS),
        "successes": successes,
        "rewards": successes - 1.0,
        "masks": 1.0 - successes,
        # c-window: full (c = 4), goal at offset 2, goal at the row itself, cut at e(i) after 3 steps, ...
        "window_steps": jnp.array([4, 2, 0, 3, 4, 0], jnp.float32),
        "window_successes": jnp.array([0, 1, 1, 0, 0, 1], jnp.float32),
        "window_observations": f(B, OBS),
        # k-window (k = 3): full chunk, goal at offset 1, goal at the row itself, ...
        "chunk_steps": jnp.array([3, 1, 0, 3, 3, 0], jnp.float32),
        "chunk_successes": jnp.array([0, 1, 1, 0, 0, 1], jnp.float32),
        "chunk_observations": f(B, OBS),
        "action_chunks": f(B, chunk_dim),
        "chunk_valids": jnp.ones((B, chunk_dim // ACT), jnp.float32),
        "low_actor_goals": f(B, OBS),
        "high_actor_goals": f(B, OBS),
        "high_actor_targets": f(B, OBS),
        "actions": f(B, ACT),
    }


# ----- batches -----


def tiny_arrays(lengths=(9, 12)):
    """Episodes of `lengths` rows; observation = (row index, episode), action = (row / 100, 0)."""
    rows = np.arange(sum(lengths))
    episode = np.repeat(np.arange(len(lengths)), lengths)
    terminals = np.zeros(len(rows), bool)
    terminals[np.cumsum(lengths) - 1] = True
    return {
        "observations": np.stack([rows, episode], 1).astype(np.float32),
        "actions": np.stack([rows / 100, 0 * rows], 1).astype(np.float32),
        "terminals": terminals,
    }


def test_hiqc_batches_keep_chunks_inside_trajectories_with_the_window_rules():
    c, k = 4, 3
    agent = agent_for("hiqc", subgoal_steps=c, chunk_size=k)
    arrays = tiny_arrays()
    data = to_device(arrays, agent.start_horizon, agent.narrow_goal_rows)
    batch = jax.tree_util.tree_map(np.asarray, sample_batch(jax.random.PRNGKey(0), data, agent.sampler_config()))
    e = trajectory_ends(arrays["terminals"])
    i = batch["observations"][:, 0].astype(int)
    j = batch["value_goals"][:, 0].astype(int)
    assert np.all(i + k <= e[i])
    # The chunk is a_i .. a_{i+k-1} of the same trajectory, and the k-step next state is s_{i+k}.
    chunk_rows = np.rint(batch["action_chunks"].reshape(-1, k, ACT)[:, :, 0] * 100).astype(int)
    np.testing.assert_array_equal(chunk_rows, i[:, None] + np.arange(k))
    np.testing.assert_array_equal(batch["chunk_observations"][:, 0], i + k)
    np.testing.assert_array_equal(batch["chunk_observations"][:, 1], batch["observations"][:, 1])
    # One-step reward and mask: success only at the goal row itself.
    np.testing.assert_array_equal(batch["successes"], (j == i).astype(np.float32))
    np.testing.assert_array_equal(batch["masks"], 1.0 - batch["successes"])
    # k-window: success iff the goal is among the chunk's k rows; then n = j - i, else n = k.
    d = j - i
    inside = (d >= 0) & (d < k)
    np.testing.assert_array_equal(batch["chunk_successes"], inside.astype(np.float32))
    np.testing.assert_array_equal(batch["chunk_steps"], np.where(inside, d, k))
    # c-window: clipped at the goal (success) and at e(i) (no success), bootstrap row i + n.
    n0 = np.minimum(c, e[i] - i)
    n = np.where((d >= 0) & (d < n0), d, n0)
    np.testing.assert_array_equal(batch["window_steps"], n)
    np.testing.assert_array_equal(batch["window_successes"], ((d == n) & (n < c)).astype(np.float32))
    np.testing.assert_array_equal(batch["window_observations"][:, 0], i + n)
    # The batch covers each case the rules distinguish.
    assert inside.any() and (~inside).any() and (n < c).any() and ((n < c) & (d != n)).any()


def test_dqc_starts_and_random_goals_come_from_the_narrowed_rows():
    h = 4
    agent = agent_for("dqc", critic_horizon=h, policy_horizon=2)
    arrays = tiny_arrays()
    data = to_device(arrays, agent.start_horizon, agent.narrow_goal_rows)
    e = trajectory_ends(arrays["terminals"])
    for rows in (np.asarray(data.start_rows), np.asarray(data.goal_rows)):
        assert np.all(rows + h <= e[rows])
    np.testing.assert_array_equal(np.asarray(data.goal_rows), np.asarray(data.start_rows))
    assert agent.sampler_config().value_goals.geometric is False  # decisions: QC/DQC uniform value goals


# ----- losses -----


def test_probability_logit_is_clipped_so_saturated_sigmoids_stay_finite():
    # σ(20) is exactly 1 in float32 (decisions: clipped logit).
    assert float(jax.nn.sigmoid(jnp.float32(20.0))) == 1.0
    limit = np.log((1 - PROBABILITY_CLIP) / PROBABILITY_CLIP)
    np.testing.assert_allclose(
        np.asarray(probability_logit(jnp.array([1.0, 0.0, 0.5]))), [limit, -limit, 0.0], rtol=1e-3
    )  # float32 rounds 1 - 1e-5
    # |logit V - logit q̂| weighted by κ_b where q̂ >= σ(V), else 1 - κ_b.
    v, q = jnp.array([0.0, 2.0]), jnp.array([1.0, 0.5])
    np.testing.assert_allclose(np.asarray(quantile_logit_loss(v, q, 0.9)), [0.9 * limit, 0.1 * 2.0], rtol=1e-3)


def qc_reference(agent, params, targets, batch, key, value_critic="critic"):
    """(td targets, value loss, actor loss) of QC/DQC in numpy."""
    cfg = agent.config
    s, g, h_a = batch["observations"], batch["value_goals"], agent.policy_horizon
    n, success = np.asarray(batch["window_steps"]), np.asarray(batch["window_successes"])
    gamma_n = cfg["discount"] ** n
    y = np.clip(
        gamma_n * success
        + gamma_n * (1 - success) * sigmoid(out(agent, params, "value", batch["window_observations"], g)),
        0,
        1,
    )
    chunks = batch["action_chunks"][:, : h_a * ACT]
    q_hat = sigmoid(out(agent, targets, value_critic, s, g, chunks)).mean(0)
    v = out(agent, params, "value", s, g)
    logit_q = np.log(np.clip(q_hat, 1e-5, 1 - 1e-5)) - np.log1p(-np.clip(q_hat, 1e-5, 1 - 1e-5))
    kb = cfg["backup_quantile"]
    value_loss = np.mean(np.where(q_hat >= sigmoid(v), kb, 1 - kb) * np.abs(v - logit_q))
    actor_loss = flow_errors(agent, params, "actor", key, s, None, chunks).mean()
    return y, value_loss, actor_loss


def test_qc_losses_match_numpy():
    agent = agent_for("qc", chunk_size=3, critic_expectile=0.7, discount=0.9)
    params = init_state(agent, 0).params
    targets = perturbed_targets(agent, params)
    batch, key = hand_batch(3 * ACT), jax.random.PRNGKey(5)
    _, metrics = agent.loss(params, targets, batch, key)

    y, value_loss, actor_loss = qc_reference(agent, params, targets, batch, key)
    # With the 0/1 reward, a goal at offset n gives y = γ^n; the current row gives 1 (batch row 2).
    np.testing.assert_allclose(y[[1, 2]], [0.9**2, 1.0], rtol=1e-6)
    logits = out(agent, params, "critic", batch["observations"], batch["value_goals"], batch["action_chunks"])
    critic_loss = np.mean(np.where(y >= sigmoid(logits), 0.7, 0.3) * bce(logits, y))
    np.testing.assert_allclose(float(metrics["critic_loss"]), critic_loss, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["value_loss"]), value_loss, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["actor_loss"]), actor_loss, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["td_target_mean"]), y.mean(), rtol=1e-5)


def test_dqc_losses_match_numpy():
    agent = agent_for("dqc", critic_horizon=3, policy_horizon=2, distill_expectile=0.8, discount=0.9)
    params = init_state(agent, 0).params
    targets = perturbed_targets(agent, params)
    batch, key = hand_batch(3 * ACT), jax.random.PRNGKey(6)
    _, metrics = agent.loss(params, targets, batch, key)

    y, value_loss, actor_loss = qc_reference(agent, params, targets, batch, key)
    s, g = batch["observations"], batch["value_goals"]
    chunk_logits = out(agent, params, "chunk_critic", s, g, batch["action_chunks"])
    np.testing.assert_allclose(float(metrics["chunk_critic_loss"]), np.mean(bce(chunk_logits, y)), rtol=1e-5)
    # Member e of the partial critic distils member e of the chunk critic.
    partial_logits = out(agent, params, "critic", s, g, batch["action_chunks"][:, : 2 * ACT])
    distill_targets = sigmoid(chunk_logits)
    weights = np.where(distill_targets >= sigmoid(partial_logits), 0.8, 0.2)
    np.testing.assert_allclose(
        float(metrics["distill_loss"]), np.mean(weights * bce(partial_logits, distill_targets)), rtol=1e-5
    )
    np.testing.assert_allclose(float(metrics["value_loss"]), value_loss, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["actor_loss"]), actor_loss, rtol=1e-5)


def high_level_reference(agent, params, targets, batch):
    """(L1, L2) of the shared high level in numpy."""
    cfg = agent.config
    goal_only = cfg["goal_rep_input"] == "goal"
    phi = lambda s, g: out(agent, params, "phi", s[:, :0] if goal_only else s, g)
    v_h = lambda p, s, g: out(agent, p, "high_value", s, jnp.asarray(phi(s, g), jnp.float32))
    s, g, gamma = batch["observations"], batch["value_goals"], cfg["discount"]
    n, success = np.asarray(batch["window_steps"]), np.asarray(batch["window_successes"])
    returns = np.asarray(batch["rewards"]) if cfg["window_reward"] == "single" else -(1 - gamma**n) / (1 - gamma)
    bootstrap = gamma**n * (1 - success)
    target_next = v_h(targets, batch["window_observations"], g)
    advantage = returns + bootstrap * target_next.min(0) - v_h(targets, s, g).mean(0)
    residual = returns + bootstrap * target_next - v_h(params, s, g)
    tau = cfg["high_expectile"]
    high_value_loss = (np.where(advantage < 0, 1 - tau, tau) * residual**2).mean(1).sum()

    g_h, s_t = batch["high_actor_goals"], batch["high_actor_targets"]
    adv_h = v_h(params, s_t, g_h).mean(0) - v_h(params, s, g_h).mean(0)
    logp = gaussian_logp(out(agent, params, "high_actor", s, g_h), phi(s, s_t))
    scaled = adv_h / cfg["high_alpha"] if cfg["awr_form"] == "divide" else adv_h * cfg["high_alpha"]
    high_actor_loss = -np.mean(np.minimum(np.exp(scaled), 100.0) * logp)
    return high_value_loss, high_actor_loss, phi


HIQC_VARIANTS = [
    {},
    {"window_reward": "single"},
    {"low_critic_goal": "raw"},
    {"low_value_goals": "subgoal"},
    {"goal_rep_input": "goal", "awr_form": "divide"},
    {"policy": "gaussian", "high_expectile": 0.7},
]


@pytest.mark.parametrize(
    "variant", HIQC_VARIANTS, ids=lambda v: ",".join(f"{k}={x}" for k, x in v.items()) or "default"
)
def test_hiqc_losses_match_numpy(variant):
    k, gamma = 3, 0.9
    agent = agent_for(
        "hiqc",
        **{
            "subgoal_steps": 4,
            "chunk_size": k,
            "discount": gamma,
            "low_expectile": 0.8,
            "high_expectile": 0.6,
            **variant,
        },
    )
    cfg = agent.config
    params = init_state(agent, 1).params
    targets = perturbed_targets(agent, params)
    batch, key = hand_batch(k * ACT), jax.random.PRNGKey(7)
    total, metrics = agent.loss(params, targets, batch, key)

    high_value_loss, high_actor_loss, phi = high_level_reference(agent, params, targets, batch)
    np.testing.assert_allclose(float(metrics["high_value_loss"]), high_value_loss, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["high_actor_loss"]), high_actor_loss, rtol=1e-5)

    s, s_k, s_w, a = (
        batch["observations"],
        batch["chunk_observations"],
        batch["low_actor_goals"],
        batch["action_chunks"],
    )
    raw = cfg["low_critic_goal"] == "raw"
    critic_goal = lambda s_, g_: np.asarray(g_) if raw else phi(s_, g_)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    if cfg["low_value_goals"] == "subgoal":  # w is never among the chunk's rows: n = k, reward -1, mask 1
        goals, n, success, rewards = s_w, np.full(B, k), np.zeros(B), -np.ones(B)
    else:
        goals, n = batch["value_goals"], np.asarray(batch["chunk_steps"])
        success, rewards = np.asarray(batch["chunk_successes"]), np.asarray(batch["rewards"])
    z_v, z_next = f32(critic_goal(s, goals)), f32(critic_goal(s_k, goals))

    # L3: expectile of the target critics' min over V_L.
    u = out(agent, targets, "low_critic", s, z_v, a).min(0) - out(agent, params, "low_value", s, z_v)
    low_value_loss = np.mean(np.where(u < 0, 1 - 0.8, 0.8) * u**2)
    np.testing.assert_allclose(float(metrics["low_value_loss"]), low_value_loss, rtol=1e-5)

    # L4: γ^n with n = k for a full chunk, the k-step window reward, mask 0 when the goal is in the chunk.
    returns = rewards if cfg["window_reward"] == "single" else -(1 - gamma**n) / (1 - gamma)
    q_target = returns + gamma**n * (1 - success) * out(agent, params, "low_value", s_k, z_next)
    q = out(agent, params, "low_critic", s, z_v, a)
    low_critic_loss = ((q_target - q) ** 2).mean(1).sum()
    np.testing.assert_allclose(float(metrics["low_critic_loss"]), low_critic_loss, rtol=1e-5)
    # The same loss with a one-step γ in place of γ^k would be a different number.
    one_step = returns + gamma * (1 - success) * out(agent, params, "low_value", s_k, z_next)
    assert abs(((one_step - q) ** 2).mean(1).sum() - low_critic_loss) > 1e-3 * low_critic_loss

    # L5: weights min(exp(α A_L), 100) at the subgoal latent, times the policy's per-sample error.
    z_w = f32(phi(s, s_w))
    z_w_critic = f32(critic_goal(s, s_w))
    adv = out(agent, params, "low_critic", s, z_w_critic, a).min(0) - out(agent, params, "low_value", s, z_w_critic)
    scaled = adv / cfg["low_alpha"] if cfg["awr_form"] == "divide" else adv * cfg["low_alpha"]
    if cfg["policy"] == "flow":
        errors = flow_errors(agent, params, "low_actor", key, s, z_w, a)
    else:
        errors = -gaussian_logp(out(agent, params, "low_actor", s, z_w), np.asarray(a))
    low_actor_loss = np.mean(np.minimum(np.exp(scaled), 100.0) * errors)
    np.testing.assert_allclose(float(metrics["low_actor_loss"]), low_actor_loss, rtol=1e-5)

    parts = high_value_loss + high_actor_loss + low_value_loss + low_critic_loss + low_actor_loss
    np.testing.assert_allclose(float(total), parts, rtol=1e-5)


@pytest.mark.parametrize("method,reading", [("hgcbc", "B"), ("hgcbcac", "B"), ("hgcbcac", "A")])
def test_hgcbc_losses_match_numpy(method, reading):
    k = 3 if method == "hgcbcac" else 1
    agent = agent_for(
        method,
        subgoal_steps=4,
        hierarchy_reading=reading,
        discount=0.9,
        **({"chunk_size": k} if method == "hgcbcac" else {}),
    )
    params = init_state(agent, 2).params
    targets = perturbed_targets(agent, params)
    batch = hand_batch(k * ACT)
    total, metrics = agent.loss(params, targets, batch, jax.random.PRNGKey(8))
    s, s_w = batch["observations"], batch["low_actor_goals"]
    chunks = np.asarray(batch["action_chunks"])
    if reading == "A":  # pure BC on raw subgoal states at both levels
        high = -np.mean(
            gaussian_logp(
                out(agent, params, "high_actor", s, batch["high_actor_goals"]), np.asarray(batch["high_actor_targets"])
            )
        )
        low_goal = s_w
        np.testing.assert_allclose(float(metrics["high_actor_loss"]), high, rtol=1e-5)
        assert agent.target_networks == () and "high_value" not in params
    else:
        high_value_loss, high_actor_loss, phi = high_level_reference(agent, params, targets, batch)
        high = high_value_loss + high_actor_loss
        low_goal = jnp.asarray(phi(s, s_w), jnp.float32)
        np.testing.assert_allclose(float(metrics["high_value_loss"]), high_value_loss, rtol=1e-5)
    # The low level is unweighted BC over the k-action chunk.
    low = -np.mean(gaussian_logp(out(agent, params, "low_actor", s, low_goal), chunks))
    np.testing.assert_allclose(float(metrics["low_actor_loss"]), low, rtol=1e-5)
    np.testing.assert_allclose(float(total), high + low, rtol=1e-5)


@pytest.mark.parametrize("method", ["hgcbc", "hgcbcac"])
def test_the_hierarchy_reading_picks_the_agent_class(method):
    from hiqc.agents.hgcbc import HGCBC
    from hiqc.agents.hgcbc_raw import RawSubgoalHGCBC

    k = 3 if method == "hgcbcac" else 1
    chunk = {"chunk_size": k} if method == "hgcbcac" else {}
    latent, raw = agent_for(method, hierarchy_reading="B", **chunk), agent_for(method, hierarchy_reading="A", **chunk)
    assert isinstance(latent, HGCBC) and not isinstance(latent, RawSubgoalHGCBC)
    assert type(raw) is RawSubgoalHGCBC and raw.chunk_len == latent.chunk_len == k
    assert sorted(raw.nets) == ["high_actor", "low_actor"] and "phi" in latent.nets


# ----- acting -----


@pytest.mark.parametrize("method,horizon", [("qc", 3), ("dqc", 2), ("hgcbc", 1), ("hgcbcac", 3), ("hiqc", 3)])
def test_act_returns_chunks_of_the_executed_length_in_bounds(method, horizon):
    overrides = {
        "qc": {"chunk_size": 3},
        "dqc": {"critic_horizon": 4, "policy_horizon": 2},
        "hgcbc": {},
        "hgcbcac": {"chunk_size": 3},
        "hiqc": {"chunk_size": 3},
    }[method]
    agent = agent_for(method, **overrides)
    params = init_state(agent, 0).params
    actions = np.asarray(agent.act(params, jnp.ones((4, OBS)), jnp.zeros((4, OBS)), jax.random.PRNGKey(0)))
    assert agent.action_horizon == horizon
    assert actions.shape == (4, horizon, ACT) and np.all(np.abs(actions) <= 1.0)


def test_qc_acts_with_the_best_of_n_flow_samples():
    agent = agent_for("qc", chunk_size=3, best_of_n=8)
    params = init_state(agent, 0).params
    s, g, key = jnp.ones((2, OBS)), jnp.zeros((2, OBS)), jax.random.PRNGKey(3)
    chosen = np.asarray(agent.act(params, s, g, key)).reshape(2, -1)
    candidates = np.asarray(agent.policy.sample(agent.nets["actor"], params["actor"], key, jnp.repeat(s, 8, 0), None))
    scores = out(agent, params, "critic", jnp.repeat(s, 8, 0), jnp.repeat(g, 8, 0), jnp.asarray(candidates)).mean(0)
    for row in range(2):
        block = slice(8 * row, 8 * row + 8)
        np.testing.assert_allclose(chosen[row], candidates[block][np.argmax(scores[block])], rtol=1e-6)
        assert len(np.unique(candidates[block].round(4), axis=0)) == 8  # the candidates are distinct samples


def recording_evaluator(agent, episodes_per_task=1):
    """An evaluator on task 1 that records each policy call's chunks and each action an env executes."""
    evaluator = Evaluator(agent, POINTMAZE, episodes_per_task=episodes_per_task, tasks=(1,))
    chunks, executed, held = [], [], []
    policy, hold_goals = evaluator.policy, evaluator.hold_goals

    def recording_policy(params, observations, goals, keys):
        actions = policy(params, observations, goals, keys)
        chunks.append((np.asarray(goals), np.asarray(actions)))
        return actions

    def recording_hold(params, observations, goals, keys):
        latents = hold_goals(params, observations, goals, keys)
        held.append(np.asarray(latents))
        return latents

    evaluator.policy, evaluator.hold_goals = recording_policy, recording_hold
    for env in evaluator.environments().envs:
        step = env.step
        env.step = lambda action, step=step: (executed.append(np.array(action)), step(action))[1]
    return evaluator, chunks, executed, held


def test_hiqc_evaluation_executes_exactly_k_actions_per_policy_call():
    k = 5
    agent = agent_for("hiqc", chunk_size=k)
    evaluator, chunks, executed, held = recording_evaluator(agent)
    evaluator.evaluate(init_state(agent, 0).params)
    steps = len(executed)
    assert evaluator.policy_calls == len(chunks) == -(-steps // k)
    # The executed actions are the chunks' actions in order, k per call (the last one cut by the episode's end).
    np.testing.assert_allclose(np.concatenate([a[0] for _, a in chunks])[:steps], np.stack(executed), rtol=1e-6)
    assert held == []  # the high level is re-queried inside every call by default


def test_hiqc_subgoal_requery_holds_the_latent_for_c_over_k_calls():
    c, k = 10, 5
    agent = agent_for("hiqc", subgoal_steps=c, chunk_size=k, high_requery="subgoal")
    evaluator, chunks, executed, held = recording_evaluator(agent)
    evaluator.evaluate(init_state(agent, 0).params)
    calls = evaluator.policy_calls
    assert len(held) == -(-calls // (c // k))
    # act receives the held latent (norm √rep_dim), the same for the c // k calls it is held.
    goals = np.stack([g[0] for g, _ in chunks])
    assert goals.shape[1] == agent.config["rep_dim"]
    np.testing.assert_allclose(np.linalg.norm(goals, axis=1), np.sqrt(agent.config["rep_dim"]), rtol=1e-4)
    np.testing.assert_array_equal(goals[0::2], np.stack([h[0] for h in held]))
    np.testing.assert_array_equal(goals[1::2], goals[0::2][: len(goals[1::2])])


# ----- bad input -----


@pytest.mark.parametrize(
    "method,sets,named",
    [
        ("hiqc", ["chunk_size=30"], "chunk_size"),  # k > c = 25
        ("hgcbcac", ["chunk_size=26"], "chunk_size"),
        ("dqc", ["policy_horizon=30"], "policy_horizon"),  # h_a > h = 25
        ("hiqc", ["policy=diffusion"], "policy"),
        ("hiqc", ["high_requery=never"], "high_requery"),
        ("qc", ["backup_quantile=1.5"], "backup_quantile"),
    ],
)
def test_bad_config_is_one_line_naming_the_key_and_exit_2(capsys, method, sets, named):
    argv = ["config", "--method", method, "--env", POINTMAZE]
    for pair in sets:
        argv += ["--set", pair]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and named in err


def test_a_chunk_longer_than_the_shortest_trajectory_is_a_one_line_error(capsys, pointmaze_dir, tmp_path):
    # The fixture's episodes are 501 rows, so at most 499 actions fit after a start row.
    argv = [
        "train",
        "--method",
        "dqc",
        "--env",
        POINTMAZE,
        "--dataset-dir",
        str(pointmaze_dir),
        "--set",
        "critic_horizon=600",
        "--out",
        str(tmp_path / "run"),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "chunk" in err and "shortest trajectory" in err


# ----- which networks each term trains (decisions: φ trained by V_H only) -----

TRAINS = {
    "qc": {"critic_loss": {"critic"}, "value_loss": {"value"}, "actor_loss": {"actor"}},
    "dqc": {
        "chunk_critic_loss": {"chunk_critic"},
        "distill_loss": {"critic"},
        "value_loss": {"value"},
        "actor_loss": {"actor"},
    },
    "hgcbcac": {
        "high_value_loss": {"phi", "high_value"},
        "high_actor_loss": {"high_actor"},
        "low_actor_loss": {"low_actor"},
    },
    "hiqc": {
        "high_value_loss": {"phi", "high_value"},
        "high_actor_loss": {"high_actor"},
        "low_value_loss": {"low_value"},
        "low_critic_loss": {"low_critic"},
        "low_actor_loss": {"low_actor"},
    },
}
CHUNK_OVERRIDES = {
    "qc": {"chunk_size": 3},
    "dqc": {"critic_horizon": 3, "policy_horizon": 2},
    "hgcbcac": {"subgoal_steps": 4, "chunk_size": 3},
    "hiqc": {"subgoal_steps": 4, "chunk_size": 3},
}


@pytest.mark.parametrize("method", list(TRAINS))
def test_each_chunked_term_trains_only_its_networks(method):
    from test_losses_core import largest, term_gradients

    agent = agent_for(method, **CHUNK_OVERRIDES[method])
    params = init_state(agent, 0).params
    batch = hand_batch(3 * ACT)
    grads = term_gradients(agent, params, perturbed_targets(agent, params), batch, list(TRAINS[method]))
    for term, trained in TRAINS[method].items():
        reached = {n for n in agent.nets if largest(grads[term][n]) > 0}
        assert reached == trained, f"{term} sends gradient into {reached}, expected {trained}"


# ----- the paper's per-domain values -----

DOMAIN_IDS = (
    "pointmaze-large-navigate-v0",
    "antmaze-large-navigate-v0",
    "humanoidmaze-giant-navigate-v0",
    "cube-triple-play-v0",
    "scene-play-v0",
    "puzzle-4x6-play-v0",
)
PAPER = {
    "qc": {
        "chunk_size": (5,) * 6,
        "backup_quantile": (0.9, 0.9, 0.5, 0.93, 0.9, 0.7),
        "q_agg": ("mean", "mean", "mean", "min", "mean", "mean"),
        "discount": (0.999,) * 6,
    },
    "dqc": {
        "critic_horizon": (25,) * 6,
        "policy_horizon": (5, 5, 1, 5, 5, 5),
        "backup_quantile": (0.9, 0.9, 0.5, 0.93, 0.9, 0.7),
        "distill_expectile": (0.5, 0.5, 0.8, 0.8, 0.5, 0.5),
        "q_agg": ("mean", "mean", "mean", "min", "mean", "mean"),
        "discount": (0.999,) * 6,
    },
    "hgcbc": {"subgoal_steps": (25, 25, 100, 10, 10, 10), "hierarchy_reading": ("B",) * 6},
    "hgcbcac": {"subgoal_steps": (25, 25, 100, 10, 10, 10), "chunk_size": (5, 2, 5, 5, 5, 5)},
    "hiqc": {
        "subgoal_steps": (25, 25, 100, 10, 10, 10),
        "chunk_size": (5, 2, 5, 5, 5, 5),
        "high_expectile": (0.5, 0.5, 0.5, 0.93, 0.9, 0.9),
        "low_expectile": (0.5, 0.5, 0.5, 0.93, 0.9, 0.9),
        "low_alpha": (3.0, 3.0, 3.0, 3.0, 1.0, 3.0),
        "lr": (3e-4, 3e-4, 3e-4, 3e-4, 1e-6, 3e-4),
        "target_rate": (0.005, 0.005, 0.005, 0.005, 1e-5, 0.005),
        "high_alpha": (3.0,) * 6,
        "rep_dim": (10,) * 6,
        "discount": (0.99,) * 6,
    },
}


@pytest.mark.parametrize("method", list(PAPER))
def test_registry_has_the_papers_chunked_values_per_domain(method):
    for index, dataset_id in enumerate(DOMAIN_IDS):
        config = resolve(method, dataset_id)
        assert {k: config[k] for k in PAPER[method]} == {k: v[index] for k, v in PAPER[method].items()}, dataset_id
    config = resolve(method, POINTMAZE)
    if method in ("qc", "dqc"):
        assert (config["best_of_n"], config["flow_steps"], config["value_geom_sample"]) == (32, 10, False)
    if method == "hiqc":
        assert (config["policy"], config["flow_steps"], config["high_requery"], config["value_geom_sample"]) == (
            "flow",
            10,
            "chunk",
            True,
        )
