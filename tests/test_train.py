"""The training loop: fused multi-step updates, exact resume from a checkpoint, metrics bookkeeping."""

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import small_config

from hiqc import checkpoint
from hiqc.data.dataset import to_device
from hiqc.schema import train_metric
from hiqc.train import Callbacks, TrainingDiverged, init_state, init_states, make_agent, make_update, train, train_seeds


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


def test_a_seed_diverged_alone_is_masked_and_stays_diverged_after_a_restart(tmp_path, pointmaze_arrays):
    config = small_config(steps=80)
    seeds = [0, 1]

    def run(name, callbacks=None):
        dirs = [tmp_path / f"{name}{seed}" for seed in seeds]
        return train_seeds(
            config, seeds, dirs, callbacks, False, pointmaze_arrays, checkpoint_dir=tmp_path / f"{name}-checkpoint"
        )

    run("straight")
    recorded = []
    stop_after_one_interval = Callbacks(
        on_metrics=lambda step, metrics: recorded.append(step), should_stop=lambda: bool(recorded)
    )
    run("poisoned", [stop_after_one_interval, Callbacks()])
    # Seed 1's parameters go NaN in the trial checkpoint of step 20, as if its loss had blown up there.
    saved = tmp_path / "poisoned-checkpoint"
    state, meta = checkpoint.restore(saved, init_states(make_agent(config, 2, 2), seeds))
    assert meta["step"] == 20 and state.step.tolist() == [20, 20]
    poisoned = jax.tree_util.tree_map(lambda leaf: leaf.at[1].set(jnp.nan), state.params)
    checkpoint.save(saved, state.replace(params=poisoned), meta)

    with pytest.raises(TrainingDiverged, match=r"^seed 1: loss became non-finite at step 40") as raised:
        run("poisoned")
    assert sorted(raised.value.by_seed) == [1]
    # Seed 0 trains on beside it, its losses those of the uninterrupted pair; seed 1 is recorded no further.
    assert loss_history(tmp_path / "poisoned0") == loss_history(tmp_path / "straight0")
    assert sorted(loss_history(tmp_path / "poisoned1")) == [20]
    meta = checkpoint.read_meta(saved)
    assert meta["step"] == 80
    assert meta["seeds"] == [{"seed": 0, "diverged": None}, {"seed": 1, "diverged": str(raised.value.by_seed[1])}]

    # A restart from that checkpoint reports seed 1 with the same reason, without training it again.
    with pytest.raises(TrainingDiverged) as again:
        run("poisoned")
    assert str(again.value) == str(raised.value)


def test_a_seed_whose_partner_finished_resumes_alone_from_the_trial_checkpoint(tmp_path, pointmaze_arrays):
    config = small_config(steps=40)
    train_seeds(
        config,
        [0, 1],
        [tmp_path / "s0", tmp_path / "s1"],
        progress=False,
        arrays=pointmaze_arrays,
        checkpoint_dir=tmp_path / "straight",
    )
    recorded = []
    stop_after_one_interval = Callbacks(
        on_metrics=lambda step, metrics: recorded.append(step), should_stop=lambda: bool(recorded)
    )
    dirs = [tmp_path / "r0", tmp_path / "r1"]
    train_seeds(
        config,
        [0, 1],
        dirs,
        [stop_after_one_interval, Callbacks()],
        False,
        pointmaze_arrays,
        checkpoint_dir=tmp_path / "pair",
    )
    # A retry of the trial whose seed 0 already finished trains seed 1 alone, from the pair's step 20.
    train_seeds(config, [1], dirs[1:], progress=False, arrays=pointmaze_arrays, checkpoint_dir=tmp_path / "pair")
    alone, together = loss_history(dirs[1]), loss_history(tmp_path / "s1")
    assert sorted(alone) == sorted(together) == [20, 40]
    np.testing.assert_allclose([alone[s] for s in (20, 40)], [together[s] for s in (20, 40)], rtol=1e-4)
    assert checkpoint.read_meta(tmp_path / "pair")["seeds"] == [{"seed": 1, "diverged": None}]


@pytest.mark.parametrize(
    "meta, error",
    [
        ({"step": 20, "seed": 0, "eval_pending": False}, "a checkpoint of one seed, written before"),
        ({"step": 20, "seeds": [{"seed": 3, "diverged": None}]}, r"holds seeds \[3\], not all of seeds \[0, 1\]"),
    ],
)
def test_a_checkpoint_the_trial_cannot_resume_from_is_refused_in_one_line(tmp_path, meta, error):
    from hiqc.errors import HiqcError
    from hiqc.runs import TrialCheckpoint

    checkpoint.save(tmp_path, {"leaf": np.zeros(2)}, meta)
    with pytest.raises(HiqcError, match=f"^{re.escape(str(tmp_path))}: .*{error}"):
        TrialCheckpoint(tmp_path, {}, [0, 1], None).restore(lambda seeds: {"leaf": np.zeros(len(seeds))})
