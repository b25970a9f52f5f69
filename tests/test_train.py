"""The training loop: fused multi-step updates, exact resume from a checkpoint, metrics bookkeeping."""

import json

import jax
import numpy as np
import pytest
from conftest import small_config

from hiqc.data.dataset import to_device
from hiqc.schema import train_metric
from hiqc.train import Callbacks, TrainingDiverged, init_state, make_agent, make_update, train


def loss_history(run_dir):
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {line["step"]: line[train_metric("total_loss")] for line in lines if line["kind"] == "train"}


def test_resumed_run_continues_with_exactly_the_same_losses(tmp_path, pointmaze_arrays):
    config = small_config(steps=80)
    train(config, tmp_path / "straight", progress=False, arrays=pointmaze_arrays)

    # Stop after 40 steps (at a checkpoint), then start again in the same directory.
    calls = {"n": 0}

    def stop_after_two_calls():
        return calls["n"] >= 2

    def count(step, metrics):
        calls["n"] += 1

    train(
        config,
        tmp_path / "resumed",
        Callbacks(on_metrics=count, should_stop=stop_after_two_calls),
        progress=False,
        arrays=pointmaze_arrays,
    )
    assert max(loss_history(tmp_path / "resumed")) == 40
    train(config, tmp_path / "resumed", progress=False, arrays=pointmaze_arrays)

    straight, resumed = loss_history(tmp_path / "straight"), loss_history(tmp_path / "resumed")
    assert sorted(resumed) == [20, 40, 60, 80]  # no step recorded twice
    assert resumed == straight  # bit-identical continuation


def test_fused_update_equals_single_steps(pointmaze_arrays):
    config = small_config("gcbc")
    train_arrays, _ = pointmaze_arrays
    agent = make_agent(config, 2, 2)
    data = to_device(train_arrays)
    fused, _ = make_update(agent, 5)(init_state(agent, 0), data)
    stepwise = init_state(agent, 0)
    single = make_update(agent, 1)
    for _ in range(5):
        stepwise, _ = single(stepwise, data)
    for a, b in zip(jax.tree_util.tree_leaves(fused.params), jax.tree_util.tree_leaves(stepwise.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_diverging_loss_stops_with_a_reason(tmp_path, pointmaze_arrays):
    config = small_config("gcbc", lr=1e30, steps=200)
    with pytest.raises(TrainingDiverged, match="non-finite at step"):
        train(config, tmp_path, progress=False, arrays=pointmaze_arrays)
