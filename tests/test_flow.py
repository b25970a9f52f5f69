"""The chunk policy (hiqc.agents.chunking.ChunkPolicy, built on hiqc.nets' flow helpers) on a bimodal
chunk distribution: the flow keeps both modes and little mass between them, the Gaussian collapses to
the middle, and advantage weights move the flow's mass to the favoured mode."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hiqc.agents.chunking import ChunkPolicy
from hiqc.nets import flow_matching_errors, flow_sample

CHUNK_DIM = 4  # k = 2 actions of |A| = 2
MODE = 0.7  # the two modes are the chunks +0.7·1 and -0.7·1
BATCH = 256
STEPS = 1500


def bimodal_chunks(key, n):
    signs = jnp.where(jax.random.bernoulli(key, 0.5, (n, 1)), 1.0, -1.0)
    return signs * MODE * jnp.ones((n, CHUNK_DIM))


def train_policy(kind, weight_of_positive_mode=1.0, seed=0):
    """Fit a policy on [s = 0] to the bimodal chunks by the (weighted) per-sample errors, return samples."""
    policy = ChunkPolicy(kind, (64, 64), CHUNK_DIM, flow_steps=10)
    module = policy.network()
    observations = jnp.zeros((BATCH, 1))
    params = module.init(jax.random.PRNGKey(seed), *policy.example_inputs(observations[:1], None))
    optimizer = optax.adam(1e-3)

    def step(carry, key):
        params, opt_state = carry
        key_data, key_loss = jax.random.split(key)
        chunks = bimodal_chunks(key_data, BATCH)
        weights = jnp.where(chunks[:, 0] > 0, weight_of_positive_mode, 1.0)

        def loss(p):
            return (weights * policy.errors(module, p, key_loss, observations, None, chunks)).mean()

        grads = jax.grad(loss)(params)
        updates, opt_state = optimizer.update(grads, opt_state)
        return (optax.apply_updates(params, updates), opt_state), None

    (params, _), _ = jax.jit(lambda c, k: jax.lax.scan(step, c, k))(
        (params, optimizer.init(params)), jax.random.split(jax.random.PRNGKey(seed + 1), STEPS)
    )
    samples = policy.sample(module, params, jax.random.PRNGKey(seed + 2), jnp.zeros((2000, 1)), None)
    return np.asarray(samples)


def mode_fractions(samples):
    """Fractions of samples within 0.3 of each mode (every dimension), and of samples whose mean is
    within 0.3 of zero (the middle neither mode occupies)."""
    near_positive = np.all(np.abs(samples - MODE) < 0.3, axis=1).mean()
    near_negative = np.all(np.abs(samples + MODE) < 0.3, axis=1).mean()
    middle = (np.abs(samples.mean(1)) < 0.3).mean()
    return near_positive, near_negative, middle


def test_flow_matching_errors_are_the_velocity_error_on_the_linear_path():
    # A field that returns a constant velocity v: the error is mean_d (v - (a - x0))^2 for the drawn x0.
    key = jax.random.PRNGKey(3)
    targets = jnp.array([[0.5, -0.5], [1.0, 0.0]])
    velocity = jnp.array([0.2, 0.1])
    errors = flow_matching_errors(lambda x, t: jnp.broadcast_to(velocity, x.shape), key, targets)
    noise = jax.random.normal(jax.random.split(key)[0], targets.shape)
    expected = np.mean((np.asarray(velocity) - (np.asarray(targets) - np.asarray(noise))) ** 2, axis=1)
    np.testing.assert_allclose(np.asarray(errors), expected, rtol=1e-6)


def test_flow_sample_integrates_ten_euler_steps_and_clips():
    # v(x, t) = 1: ten steps of 1/10 move the noise by exactly 1, then clip to [-1, 1].
    key = jax.random.PRNGKey(4)
    samples = flow_sample(lambda x, t: jnp.ones_like(x), key, (5, 3), steps=10)
    expected = np.clip(np.asarray(jax.random.normal(key, (5, 3))) + 1.0, -1.0, 1.0)
    np.testing.assert_allclose(np.asarray(samples), expected, atol=1e-5)


def test_flow_keeps_both_modes_where_the_gaussian_collapses_to_the_middle():
    positive, negative, middle = mode_fractions(train_policy("flow"))
    # Each mode holds about half the samples; few fall between (docs/test_calibration.md has the
    # fractions measured).
    assert positive > 0.35 and negative > 0.35, (positive, negative)
    assert middle < 0.1, middle

    positive, negative, middle = mode_fractions(train_policy("gaussian"))
    # The Gaussian's mean (its sample at temperature 0) is the average of the modes: zero.
    assert positive == 0.0 and negative == 0.0
    assert middle == 1.0


def test_advantage_weights_move_the_flow_to_the_favoured_mode():
    # Weighting the positive mode 9:1 makes the weighted target distribution 90% positive
    # (docs/test_calibration.md has the fractions measured).
    positive, negative, _ = mode_fractions(train_policy("flow", weight_of_positive_mode=9.0))
    assert positive > 0.8, positive
    assert negative < 0.15, negative
