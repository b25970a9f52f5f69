"""The losses of GCBC, GCIQL, CRL and HIQL against their formulas in numpy.

Each agent is built from the registry with tiny networks (hidden_dims [4]); its parameters are
replaced by random normal values (so LayerNorm scales, biases and actor heads are all non-trivial and
actor means leave [-1, 1]), and its target networks come from a different draw than the online ones,
so a loss that reads the wrong copy gives a different number. The networks' outputs come from the
agent's own modules; every formula on top of them (expectile weights, double-target IVL, AWR weights
and their cap, DDPG+BC normalization, CRL's BCE over the logit matrix) is recomputed in numpy below.
Each case also asserts that the branches it claims to cover (both expectile sides, the AWR cap,
clipped actions) actually occur in its batch.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import POINTMAZE

from hiqc.data.dataset import to_device
from hiqc.data.sampler import sample_batch
from hiqc.registry import resolve
from hiqc.train import make_agent

OBS_DIM = ACTION_DIM = 2
GAMMA = 0.99
RTOL = ATOL = 1e-5
# Seed of the random online parameters (the targets use SEED + 1); chosen so that every case below
# covers the branches it asserts on (see the coverage asserts).
SEED = 937

# A hand-made batch of 3 rows. Row 0's value goal is its own state (a success: reward 0, mask 0).
S = np.array([[0.5, -1.0], [1.5, 0.2], [-0.3, 0.8]])
S_NEXT = np.array([[0.6, -0.9], [1.4, 0.3], [-0.2, 0.9]])
ACTIONS = np.array([[0.3, -0.7], [-0.9, 0.1], [0.6, 0.6]])
SUCCESSES = np.array([1.0, 0.0, 0.0])
HAND_BATCH = {
    "observations": S,
    "next_observations": S_NEXT,
    "actions": ACTIONS,
    "value_goals": np.array([[0.5, -1.0], [3.0, 2.5], [-2.0, -1.5]]),
    "successes": SUCCESSES,
    "rewards": SUCCESSES - 1.0,
    "masks": 1.0 - SUCCESSES,
    "actor_goals": np.array([[2.0, 1.0], [-1.0, 3.0], [0.4, -2.2]]),
    "low_actor_goals": np.array([[1.0, -0.4], [2.0, 0.9], [-0.7, 1.6]]),
    "high_actor_goals": np.array([[3.1, 0.2], [-2.5, 1.1], [1.8, 2.9]]),
    "high_actor_targets": np.array([[1.6, -0.1], [0.2, 1.0], [0.5, 2.0]]),
}


# ----- the formulas, in numpy -----
def np_log_prob(mean, targets):
    """log N(targets; mean, I) summed over the last axis."""
    return -0.5 * ((targets - mean) ** 2).sum(-1) - 0.5 * mean.shape[-1] * np.log(2.0 * np.pi)


def np_expectile_weight(residual, tau):
    return np.abs(tau - (residual < 0).astype(np.float64))


def np_awr(advantage, alpha):
    return np.minimum(np.exp(alpha * advantage), 100.0)


def np_bce(logits, labels):
    """-[y log sigmoid(l) + (1 - y) log(1 - sigmoid(l))], with log sigmoid(l) = -log(1 + e^-l)."""
    return labels * np.logaddexp(0.0, -logits) + (1.0 - labels) * np.logaddexp(0.0, logits)


def np_ddpgbc(q, log_prob, alpha):
    q_term = -q.mean() / (np.abs(q).mean() + 1e-6)
    bc_term = -alpha * log_prob.mean()
    return q_term + bc_term, q_term, bc_term


# ----- set-up -----
def random_like(params, seed):
    """The same tree with standard-normal leaves."""
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), params)


def sampler_keys(agent):
    """The keys and shapes of a real batch of this agent's sampler (on a 2-episode toy dataset)."""
    rng = np.random.default_rng(0)
    terminals = np.zeros(20, bool)
    terminals[[9, 19]] = True
    arrays = {
        "observations": rng.normal(size=(20, OBS_DIM)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (20, ACTION_DIM)).astype(np.float32),
        "terminals": terminals,
    }
    config = agent.sampler_config()
    batch = jax.eval_shape(lambda key, data: sample_batch(key, data, config), jax.random.PRNGKey(0), to_device(arrays))
    return {k: v.shape for k, v in batch.items()}


@functools.cache
def build(method, seed=SEED, **overrides):
    """(agent, params, target_params, batch): random online params, targets from another draw, and the
    hand batch restricted to exactly the keys (and shapes) this agent's sampler produces."""
    config = resolve(method, POINTMAZE, {"hidden_dims": [4], "batch_size": 3, **overrides})
    agent = make_agent(config, OBS_DIM, ACTION_DIM)
    params = random_like(jax.jit(agent.init_params)(jax.random.PRNGKey(0)), seed)
    target_params = random_like({name: params[name] for name in agent.target_networks}, seed + 1)
    shapes = sampler_keys(agent)
    assert set(shapes) <= set(HAND_BATCH), (
        f"the sampler produces keys the hand batch lacks: {set(shapes) - set(HAND_BATCH)}"
    )
    batch = {k: jnp.asarray(HAND_BATCH[k], jnp.float32) for k in shapes}
    assert {k: v.shape for k, v in batch.items()} == shapes
    return agent, params, target_params, batch


@functools.cache
def compiled_loss(agent):
    return jax.jit(agent.loss)


def run_loss(agent, params, target_params, batch):
    total, metrics = compiled_loss(agent)(params, target_params, batch, jax.random.PRNGKey(3))
    return float(total), {k: float(v) for k, v in metrics.items()}


@functools.cache
def compiled_apply(agent, name):
    return jax.jit(lambda params, *inputs: agent.apply(params, name, *inputs))


def out(agent, params, name, *inputs):
    """A network's output as float64 numpy."""
    result = compiled_apply(agent, name)(params, *(jnp.asarray(x, jnp.float32) for x in inputs))
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), result)


def assert_metrics(total, metrics, expected, expected_total):
    for key, value in expected.items():
        assert metrics[key] == pytest.approx(value, rel=RTOL, abs=ATOL), key
    assert total == pytest.approx(expected_total, rel=RTOL, abs=ATOL)


def batch_array(batch, key):
    return np.asarray(batch[key], np.float64)


# ----- GCBC -----
def test_gcbc_loss_is_negative_log_likelihood_toward_actor_goals():
    agent, params, target_params, batch = build("gcbc")
    log_prob = np_log_prob(
        out(agent, params, "actor", batch_array(batch, "observations"), batch_array(batch, "actor_goals")), ACTIONS
    )
    total, metrics = run_loss(agent, params, target_params, batch)
    assert_metrics(total, metrics, {"actor_loss": -log_prob.mean(), "bc_log_prob": log_prob.mean()}, -log_prob.mean())


# ----- GCIQL -----
def gciql_reference(agent, params, target_params, batch):
    c = agent.config
    s, g, g_a = S, batch_array(batch, "value_goals"), batch_array(batch, "actor_goals")
    target_q = out(agent, target_params, "critic", s, g, ACTIONS).min(0)
    v = out(agent, params, "value", s, g)
    residual = target_q - v
    value_loss = (np_expectile_weight(residual, c["expectile"]) * residual**2).mean()
    backup = batch_array(batch, "rewards") + GAMMA * batch_array(batch, "masks") * out(
        agent, params, "value", S_NEXT, g
    )
    q = out(agent, params, "critic", s, g, ACTIONS)
    critic_loss = ((backup[None] - q) ** 2).mean(1).sum()
    mean = out(agent, params, "actor", s, g_a)
    log_prob = np_log_prob(mean, ACTIONS)
    expected = {
        "value_loss": value_loss,
        "critic_loss": critic_loss,
        "v_mean": v.mean(),
        "q_mean": q.mean(),
        "bc_log_prob": log_prob.mean(),
    }
    if c["actor_loss"] == "ddpgbc":
        q_pi = out(agent, params, "critic", s, g_a, np.clip(mean, -1.0, 1.0)).min(0)
        actor_loss, q_term, bc_term = np_ddpgbc(q_pi, log_prob, c["alpha"])
        expected.update(actor_q_term=q_term, actor_bc_term=bc_term, actor_q=q_pi.mean())
        covered = {"clipped": (np.abs(mean) > 1).any(), "unclipped": (np.abs(mean) < 1).any()}
    else:
        advantage = out(agent, params, "critic", s, g_a, ACTIONS).min(0) - out(agent, params, "value", s, g_a)
        weights = np_awr(advantage, c["alpha"])
        actor_loss = -(weights * log_prob).mean()
        expected.update(actor_advantage=advantage.mean())
        covered = {"capped": (weights == 100).any(), "uncapped": (weights < 100).any()}
    covered.update({"residual >= 0": (residual >= 0).any(), "residual < 0": (residual < 0).any()})
    expected["actor_loss"] = actor_loss
    return expected, value_loss + critic_loss + actor_loss, covered


@pytest.mark.parametrize("overrides", [{}, {"actor_loss": "awr", "alpha": 3.0}], ids=["ddpgbc", "awr"])
def test_gciql_losses_match_the_formulas(overrides):
    agent, params, target_params, batch = build("gciql", **overrides)
    expected, expected_total, covered = gciql_reference(agent, params, target_params, batch)
    assert all(covered.values()), covered
    total, metrics = run_loss(agent, params, target_params, batch)
    assert_metrics(total, metrics, expected, expected_total)


# ----- CRL -----
def crl_reference(agent, params, target_params, batch):
    c = agent.config
    d = c["latent_dim"]
    phi, psi = out(agent, params, "critic", S, ACTIONS, batch_array(batch, "value_goals"))
    logits = np.einsum("eid,ekd->eik", phi, psi) / np.sqrt(d)
    labels = np.eye(len(S))
    contrastive_loss = np_bce(logits, labels[None]).mean()
    g_a = batch_array(batch, "actor_goals")
    mean = out(agent, params, "actor", S, g_a)
    phi_pi, psi_pi = out(agent, params, "critic", S, np.clip(mean, -1.0, 1.0), g_a)
    q_pi = ((phi_pi * psi_pi).sum(-1) / np.sqrt(d)).min(0)
    log_prob = np_log_prob(mean, ACTIONS)
    actor_loss, q_term, bc_term = np_ddpgbc(q_pi, log_prob, c["alpha"])
    expected = {
        "contrastive_loss": contrastive_loss,
        "actor_loss": actor_loss,
        "actor_q_term": q_term,
        "actor_bc_term": bc_term,
        "actor_q": q_pi.mean(),
        "bc_log_prob": log_prob.mean(),
        "logits_pos": np.einsum("eii->ei", logits).mean(),
        "logits_neg": logits[:, labels == 0].mean(),
        "categorical_accuracy": (logits.argmax(-1) == np.arange(len(S))).mean(),
    }
    covered = {"clipped": (np.abs(mean) > 1).any(), "unclipped": (np.abs(mean) < 1).any()}
    return expected, contrastive_loss + actor_loss, covered


def test_crl_losses_match_the_formulas():
    agent, params, target_params, batch = build("crl", latent_dim=3)
    expected, expected_total, covered = crl_reference(agent, params, target_params, batch)
    assert all(covered.values()), covered
    total, metrics = run_loss(agent, params, target_params, batch)
    assert_metrics(total, metrics, expected, expected_total)


# ----- DDPG+BC's normalizer (CRL, GCIQL) -----
@pytest.mark.parametrize(
    "method, reference", [("gciql", gciql_reference), ("crl", crl_reference)], ids=["gciql", "crl"]
)
def test_ddpgbc_normalizer_is_held_constant_in_the_actor_gradient(method, reference):
    """The Q term's gradient is that of -mean(Q) / C with C = mean|Q| + 1e-6 frozen at the current
    params (spec: sg(mean|Q| + 1e-6)). Without the stop-gradient it would vanish whenever all Q share a
    sign, as they do for GCIQL's negative values. Checked by central differences along a direction."""
    agent, params, target_params, batch = build(method, **OVERRIDES.get(method, {}))
    base = reference(agent, params, target_params, batch)[0]
    normalizer = -base["actor_q"] / base["actor_q_term"]  # the reference's q term is -mean(Q) / C
    rng = np.random.default_rng(0)
    direction = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), params["actor"])

    def q_term_at_frozen_normalizer(step):
        moved = jax.tree_util.tree_map(lambda x, d: x + step * d, params["actor"], direction)
        return -reference(agent, {**params, "actor": moved}, target_params, batch)[0]["actor_q"] / normalizer

    step = 1e-2
    numeric = (q_term_at_frozen_normalizer(step) - q_term_at_frozen_normalizer(-step)) / (2 * step)
    grads = term_gradients(agent, params, target_params, batch, ["actor_q_term"])["actor_q_term"]["actor"]
    analytic = sum(
        float((g * d).sum()) for g, d in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(direction))
    )
    assert abs(numeric) > 1e-3
    assert analytic == pytest.approx(numeric, rel=1e-2)


# ----- HIQL -----
def hiql_values(agent, value_params, phi_params, observations, goals):
    """V_e(s, g) = MLP_e([s, phi([s; g])]) with the value MLPs of `value_params`, shape [2, batch]."""
    return out(agent, value_params, "value", observations, out(agent, phi_params, "phi", observations, goals))


def test_hiql_losses_match_the_formulas():
    # Large AWR temperatures so that both sides of the cap at 100 occur on this batch.
    agent, params, target_params, batch = build("hiql", low_alpha=30.0, high_alpha=30.0)
    c = agent.config
    g, r, m = batch_array(batch, "value_goals"), batch_array(batch, "rewards"), batch_array(batch, "masks")

    def online(x, goal):
        return hiql_values(agent, params, params, x, goal)

    target_next = hiql_values(agent, target_params, params, S_NEXT, g)
    target_cur = hiql_values(agent, target_params, params, S, g)
    advantage = r + GAMMA * m * target_next.min(0) - target_cur.mean(0)
    residual = r + GAMMA * m * target_next - online(S, g)
    value_loss = (np_expectile_weight(advantage, c["expectile"])[None] * residual**2).mean(1).sum()

    s_w = batch_array(batch, "low_actor_goals")
    low_adv = online(S_NEXT, s_w).mean(0) - online(S, s_w).mean(0)
    z_w = out(agent, params, "phi", S, s_w)
    low_weights = np_awr(low_adv, c["low_alpha"])
    low_loss = -(low_weights * np_log_prob(out(agent, params, "low_actor", S, z_w), ACTIONS)).mean()

    g_h, s_t = batch_array(batch, "high_actor_goals"), batch_array(batch, "high_actor_targets")
    high_adv = online(s_t, g_h).mean(0) - online(S, g_h).mean(0)
    z_t = out(agent, params, "phi", S, s_t)
    high_weights = np_awr(high_adv, c["high_alpha"])
    high_loss = -(high_weights * np_log_prob(out(agent, params, "high_actor", S, g_h), z_t)).mean()

    weights = np.concatenate([low_weights, high_weights])
    assert (advantage >= 0).any() and (advantage < 0).any(), advantage
    # Some row's weight differs between min and mean of the target heads at s' (the "double" trick).
    advantage_of_mean = r + GAMMA * m * target_next.mean(0) - target_cur.mean(0)
    assert ((advantage < 0) != (advantage_of_mean < 0)).any()
    assert (weights == 100).any() and (weights < 100).any(), weights
    expected = {
        "value_loss": value_loss,
        "low_actor_loss": low_loss,
        "high_actor_loss": high_loss,
        "value_mean": target_cur.mean(),
        "low_advantage": low_adv.mean(),
        "high_advantage": high_adv.mean(),
    }
    total, metrics = run_loss(agent, params, target_params, batch)
    assert_metrics(total, metrics, expected, value_loss + low_loss + high_loss)


# ----- which copy each term reads, and which networks it trains -----
TERMS = {
    "gcbc": ("actor_loss",),
    "gciql": ("value_loss", "critic_loss", "actor_loss"),
    "crl": ("contrastive_loss", "actor_loss"),
    "hiql": ("value_loss", "low_actor_loss", "high_actor_loss"),
}

# (copy, network) -> the loss terms whose value depends on it (GCIQL's value reads the
# target critics and its critic the online value; HIQL's target supplies bootstrap and weight).
READS = {
    "gcbc": {("online", "actor"): {"actor_loss"}},
    "gciql": {
        ("online", "value"): {"value_loss", "critic_loss"},
        ("online", "critic"): {"critic_loss", "actor_loss"},
        ("target", "critic"): {"value_loss"},
        ("online", "actor"): {"actor_loss"},
    },
    "crl": {("online", "critic"): {"contrastive_loss", "actor_loss"}, ("online", "actor"): {"actor_loss"}},
    "hiql": {
        ("online", "phi"): {"value_loss", "low_actor_loss", "high_actor_loss"},
        ("online", "value"): {"value_loss", "low_actor_loss", "high_actor_loss"},
        ("target", "value"): {"value_loss"},
        ("online", "low_actor"): {"low_actor_loss"},
        ("online", "high_actor"): {"high_actor_loss"},
    },
}

# loss term -> the networks its gradient reaches (stop-gradients: GCIQL's critic backup through V,
# DDPG+BC's frozen critic, HIQL's phi trained by the value loss only). DDPG+BC's Q term alone must
# reach the actor, through a_pi = clip(mean).
TRAINS = {
    "gcbc": {"actor_loss": {"actor"}},
    "gciql": {"value_loss": {"value"}, "critic_loss": {"critic"}, "actor_loss": {"actor"}, "actor_q_term": {"actor"}},
    "crl": {"contrastive_loss": {"critic"}, "actor_loss": {"actor"}, "actor_q_term": {"actor"}},
    "hiql": {"value_loss": {"phi", "value"}, "low_actor_loss": {"low_actor"}, "high_actor_loss": {"high_actor"}},
}

OVERRIDES = {"crl": {"latent_dim": 3}}


@pytest.mark.parametrize("method", list(TERMS))
def test_each_term_reads_the_right_copy_of_each_network(method):
    agent, params, target_params, batch = build(method, **OVERRIDES.get(method, {}))
    _, base = run_loss(agent, params, target_params, batch)
    assert set(READS[method]) == {("online", n) for n in agent.nets} | {("target", n) for n in agent.target_networks}
    for (copy, name), readers in READS[method].items():
        perturbed_params, perturbed_targets = dict(params), dict(target_params)
        chosen = perturbed_params if copy == "online" else perturbed_targets
        chosen[name] = jax.tree_util.tree_map(lambda x: x + 0.5, chosen[name])
        _, metrics = run_loss(agent, perturbed_params, perturbed_targets, batch)
        changed = {t for t in TERMS[method] if abs(metrics[t] - base[t]) > 1e-4 * (1 + abs(base[t]))}
        assert changed == readers, f"perturbing the {copy} {name} changed {changed}, expected {readers}"


def term_gradients(agent, params, target_params, batch, terms):
    """{term: gradient of that metric with respect to all online params}, in one compiled call."""

    def term_values(p):
        metrics = agent.loss(p, target_params, batch, jax.random.PRNGKey(3))[1]
        return jnp.stack([metrics[t] for t in terms])

    jacobian = jax.jit(jax.jacrev(term_values))(params)
    return {t: jax.tree_util.tree_map(lambda x, i=i: x[i], jacobian) for i, t in enumerate(terms)}


def largest(tree):
    return max(float(jnp.abs(x).max()) for x in jax.tree_util.tree_leaves(tree))


@pytest.mark.parametrize("method", list(TERMS))
def test_each_term_trains_only_its_networks(method):
    agent, params, target_params, batch = build(method, **OVERRIDES.get(method, {}))
    grads = term_gradients(agent, params, target_params, batch, list(TRAINS[method]))
    for term, trained in TRAINS[method].items():
        reached = {n for n in agent.nets if largest(grads[term][n]) > 0}
        assert reached == trained, f"{term} sends gradient into {reached}, expected {trained}"


# ----- the constants that enter the losses, per domain -----
DOMAIN_IDS = {
    "pointmaze": "pointmaze-large-navigate-v0",
    "antmaze": "antmaze-large-navigate-v0",
    "humanoidmaze": "humanoidmaze-giant-navigate-v0",
    "cube": "cube-triple-play-v0",
    "scene": "scene-play-v0",
    "puzzle": "puzzle-4x6-play-v0",
}
PAPER = {
    "gciql": {"alpha": (0.003, 0.3, 0.1, 1.0, 1.0, 1.0), "expectile": (0.9,) * 6},
    "crl": {"alpha": (0.03, 0.1, 0.1, 3.0, 3.0, 3.0)},
    "hiql": {
        "subgoal_steps": (25, 25, 100, 10, 10, 10),
        "expectile": (0.7,) * 6,
        "low_alpha": (3.0,) * 6,
        "high_alpha": (3.0,) * 6,
        "rep_dim": (10,) * 6,
    },
}


@pytest.mark.parametrize("method", list(PAPER))
def test_registry_has_the_papers_loss_constants_per_domain(method):
    for index, dataset_id in enumerate(DOMAIN_IDS.values()):
        config = resolve(method, dataset_id)
        assert {k: config[k] for k in PAPER[method]} == {k: v[index] for k, v in PAPER[method].items()}, dataset_id
        assert config["discount"] == 0.99
    crl = resolve("crl", POINTMAZE)
    assert (crl["value_p_cur"], crl["value_p_traj"], crl["value_p_rand"], crl["value_geom_sample"]) == (
        0.0,
        1.0,
        0.0,
        True,
    )
    assert crl["latent_dim"] == 512
    assert resolve("gciql", POINTMAZE)["actor_loss"] == "ddpgbc"
