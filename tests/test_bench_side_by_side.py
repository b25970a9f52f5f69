"""bench/side_by_side.py: the maze measures checked by hand, the two parameter layouts, and (where OGBench's
impls/ directory is given by $OGBENCH_IMPLS) the reference's updates beside hiqc's on the same batches."""

import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from conftest import POINTMAZE  # noqa: E402

from bench import side_by_side  # noqa: E402
from hiqc.nets import gaussian_log_prob  # noqa: E402
from hiqc.registry import resolve  # noqa: E402

IMPLS = os.environ.get("OGBENCH_IMPLS")
try:
    import ml_collections  # noqa: F401

    REFERENCE_READY = bool(IMPLS)
except ImportError:
    REFERENCE_READY = False


# Far enough for Adam's moments to weigh the gradients' sizes; close enough that float rounding (the two
# sides fuse their operations differently) has not grown past the tolerances.
UPDATES_COMPARED = 100


def harness(arrays) -> side_by_side.Harness:
    config = resolve("gciql", POINTMAZE, {"batch_size": 16, "hidden_dims": [8, 8], "alpha": 0.003})
    hyper = {k: config[k] for k in ("alpha", "expectile", "discount", "actor_loss", "lr", "target_rate")}
    return side_by_side.Harness(config, hyper, 1, arrays)


def test_maze_grid_distances_and_directions_by_hand():
    grid = side_by_side.MazeGrid(POINTMAZE, task=5)
    # Task 5 runs from cell (2, 6) to (1, 1): (2, 6) -> (2, 4) -> (3, 4) -> (3, 2) -> (2, 2) -> (1, 1), 8 moves.
    assert grid.start_ij == (2, 6) and grid.goal_ij == (1, 1)
    assert grid.distance[grid.start_ij] == 8 and grid.distance[(3, 4)] == 5 and grid.distance[(1, 1)] == 0
    centre = [k for k, c in enumerate(grid.cells) if c == grid.start_ij][4]
    np.testing.assert_allclose(grid.directions[centre], [-1.0, 0.0], atol=1e-6)  # toward cell (2, 5)
    assert len(grid.points) == 9 * len(grid.distance)


def test_the_two_layouts_round_trip(pointmaze_arrays):
    h = harness(pointmaze_arrays[0])
    params = h.agent.init_params(jax.random.PRNGKey(0))
    target = {"critic": jax.tree_util.tree_map(lambda x: x + 1.0, params["critic"])}
    back_params, back_target = side_by_side.reference_to_hiqc(side_by_side.hiqc_to_reference(params, target))
    for original, restored in ((params, back_params), (target, back_target)):
        assert jax.tree_util.tree_structure(original) == jax.tree_util.tree_structure(restored)
        for a, b in zip(jax.tree_util.tree_leaves(original), jax.tree_util.tree_leaves(restored)):
            np.testing.assert_array_equal(a, b)


def test_the_stand_in_normal_is_hiqcs_unit_gaussian():
    mean, x = jnp.array([[0.3, -0.2]]), jnp.array([[1.0, 0.5]])
    normal = side_by_side.DiagonalNormal(mean, jnp.ones_like(mean))
    np.testing.assert_allclose(normal.log_prob(x), gaussian_log_prob(mean, x), rtol=1e-6)
    # By hand: -0.5 * (0.7^2 + 0.7^2) - log(2 pi).
    np.testing.assert_allclose(normal.log_prob(x), [-0.49 - np.log(2 * np.pi)], rtol=1e-6)


@pytest.mark.skipif(
    not REFERENCE_READY, reason="OGBench's impls/ directory not given (OGBENCH_IMPLS) or ml_collections not installed"
)
def test_reference_updates_equal_hiqcs_step_by_step_on_the_same_batches(pointmaze_arrays):
    """From the same parameters, on the same batches, the two updates stay together for many steps. One
    step would not show a difference of scale: Adam's first step is about lr * sign(gradient)."""
    from hiqc.train import TrainState, gradient_step, make_optimizer

    side_by_side.import_reference(Path(IMPLS))
    h = harness(pointmaze_arrays[0])
    reference = h.reference_agent(0)
    params, target = side_by_side.reference_to_hiqc(reference.network.params)
    state = TrainState(
        params, target, make_optimizer(h.config).init(params), jax.random.PRNGKey(0), jnp.zeros((), jnp.int32)
    )
    update = jax.jit(
        lambda state, batch: gradient_step(h.agent, state, batch, jax.random.PRNGKey(1), jax.random.PRNGKey(2))
    )
    batch_of = h.batches("reference", seed=0)
    losses = {"value_loss": "value/value_loss", "critic_loss": "critic/critic_loss", "actor_loss": "actor/actor_loss"}
    for step in range(1, UPDATES_COMPARED + 1):
        batch = batch_of(step)
        reference, info = reference.update(batch)
        state, metrics = update(state, batch)
        for ours, theirs in losses.items():
            np.testing.assert_allclose(metrics[ours], info[theirs], rtol=1e-4, err_msg=f"{ours} at step {step}")
    after, after_target = side_by_side.reference_to_hiqc(reference.network.params)
    ours = jax.tree_util.tree_leaves((state.params, state.target_params))
    for a, b in zip(jax.tree_util.tree_leaves((after, after_target)), ours):
        np.testing.assert_allclose(a, b, atol=1e-5)
