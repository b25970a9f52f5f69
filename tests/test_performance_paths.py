"""The fast paths compute what the simple ones compute: fused multi-step updates == one step per call,
S vmapped seeds == each seed alone (also through `train_seeds`, with resume), the batched and
multi-process evaluation == one episode at a time, and the benchmarks' host-side baseline sampler
yields the batches the device sampler yields."""

import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import POINTMAZE, TINY, small_config

from hiqc.compilation_cache import enable_compilation_cache
from hiqc.data.dataset import to_device
from hiqc.data.sampler import sample_batch
from hiqc.evaluate import Evaluator, evaluate_one_at_a_time, per_episode
from hiqc.registry import METHODS, resolve
from hiqc.runs import seed_state
from hiqc.schema import train_metric, val_metric
from hiqc.train import Callbacks, gradient_step, init_state, init_states, make_agent, make_update, train, train_seeds

# bench/ is not an installed package; its baseline sampler is imported from the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench import host_sampler, loss_waste  # noqa: E402


def tiny_agent(method, **overrides):
    config = resolve(method, POINTMAZE, {**TINY, "hidden_dims": [32, 32], "batch_size": 32, **overrides})
    return make_agent(config, 2, 2)


def assert_trees_close(a, b, rtol=1e-4, atol=1e-5):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


@pytest.mark.parametrize("method", list(METHODS))
def test_host_sampler_yields_the_device_samplers_batch(method, pointmaze_arrays):
    agent = tiny_agent(method)
    data = to_device(pointmaze_arrays[0], agent.start_horizon, agent.narrow_goal_rows)
    device = sample_batch(jax.random.PRNGKey(0), data, agent.sampler_config())
    host = host_sampler.sample_batch(np.random.default_rng(0), host_sampler.host_dataset(data), agent.sampler_config())
    assert sorted(host) == sorted(device)
    for key in device:
        assert host[key].shape == device[key].shape, key
        assert host[key].dtype == device[key].dtype, key


LOSS_VARIANTS = [(method, {}) for method in METHODS] + [
    ("hiqc", {"low_value_goals": "subgoal"}),
    ("hiqc", {"low_critic_goal": "raw"}),
    ("hiqc", {"low_value_goals": "subgoal", "low_critic_goal": "raw"}),
]


@pytest.mark.parametrize(
    "method, overrides", LOSS_VARIANTS, ids=lambda v: v if isinstance(v, str) else ",".join(v) or "default"
)
def test_no_loss_evaluates_a_network_twice_on_the_same_inputs(method, overrides, pointmaze_arrays):
    agent = tiny_agent(method, **overrides)
    waste = loss_waste.loss_waste(agent, to_device(pointmaze_arrays[0], agent.start_horizon, agent.narrow_goal_rows))
    assert waste["loss_forward_matmul_flops"] > 0
    assert waste["duplicated_flops"] == 0


def test_the_duplicate_finder_counts_a_product_repeated_under_stop_gradient():
    x, w = jnp.ones((8, 4)), jnp.ones((4, 3))
    twice = jax.make_jaxpr(lambda w, x: (x @ w).sum() + (x @ jax.lax.stop_gradient(w)).sum())(w, x).jaxpr
    distinct = jax.make_jaxpr(lambda w, x: (x @ w).sum() + ((2 * x) @ w).sum())(w, x).jaxpr
    assert loss_waste.duplicated_flops(twice) == 2 * 8 * 4 * 3
    assert loss_waste.duplicated_flops(distinct) == 0
    assert loss_waste.matmul_flops(distinct) == 2 * 2 * 8 * 4 * 3


@pytest.mark.parametrize("method", ["gcbc", "hiql"])
def test_fused_update_equals_one_step_per_call_on_the_same_batches(method, pointmaze_arrays):
    agent = tiny_agent(method)
    data = to_device(pointmaze_arrays[0], agent.start_horizon, agent.narrow_goal_rows)
    fused, fused_metrics = make_update(agent, 4)(init_state(agent, 0), data)

    # The per-call path of the benchmarks: a jitted step taking the batch as an argument.
    @jax.jit
    def per_call(state, batch, key_loss, rng):
        return gradient_step(agent, state, batch, key_loss, rng)

    state, losses = init_state(agent, 0), []
    for _ in range(4):
        rng, key_batch, key_loss = jax.random.split(state.rng, 3)
        state, metrics = per_call(state, sample_batch(key_batch, data, agent.sampler_config()), key_loss, rng)
        losses.append(metrics["total_loss"])
    assert_trees_close(fused.params, state.params)
    np.testing.assert_allclose(fused_metrics["total_loss"], np.mean(losses), rtol=1e-5)


# vmap is generic over the step; these three cover a plain actor, ensembles with targets, and the
# hierarchy with chunked flow policies (the compile of every method's vmapped step takes minutes here).
@pytest.mark.parametrize("method", ["gcbc", "hiql", "hiqc"])
def test_vmapped_seeds_equal_each_seed_alone(method, pointmaze_arrays):
    agent = tiny_agent(method)
    data = to_device(pointmaze_arrays[0], agent.start_horizon, agent.narrow_goal_rows)
    seeds = [3, 8]
    stacked, stacked_metrics = make_update(agent, 3, vmap_seeds=True)(init_states(agent, seeds), data)
    alone = make_update(agent, 3)
    for index, seed in enumerate(seeds):
        state, metrics = alone(init_state(agent, seed), data)
        assert_trees_close(seed_state(stacked, index), state)
        assert_trees_close({k: v[index] for k, v in stacked_metrics.items()}, metrics)


def history(run_dir, kind="train"):
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {line["step"]: line for line in lines if line["kind"] == kind}


def test_train_seeds_runs_each_seed_as_train_would_alone(tmp_path, pointmaze_arrays):
    config = small_config(steps=80)
    seeds = [0, 1]
    results = train_seeds(
        config,
        seeds,
        [tmp_path / f"group{s}" for s in seeds],
        progress=False,
        arrays=pointmaze_arrays,
        checkpoint_dir=tmp_path / "group",
    )
    for seed, result in zip(seeds, results):
        alone = train({**config, "seed": seed}, tmp_path / f"alone{seed}", progress=False, arrays=pointmaze_arrays)
        assert result == alone
        group, single = history(tmp_path / f"group{seed}"), history(tmp_path / f"alone{seed}")
        assert sorted(group) == sorted(single) == [20, 40, 60, 80]
        for step in group:
            np.testing.assert_allclose(
                group[step][train_metric("total_loss")], single[step][train_metric("total_loss")], rtol=1e-4
            )
            np.testing.assert_allclose(
                group[step][val_metric("total_loss")], single[step][val_metric("total_loss")], rtol=1e-4
            )
        assert sorted(history(tmp_path / f"group{seed}", "eval")) == [40, 80]
        assert json.loads((tmp_path / f"group{seed}" / "config.json").read_text())["seed"] == seed
    assert (tmp_path / "group" / "checkpoint.msgpack").exists()
    assert json.loads((tmp_path / "group" / "checkpoint.json").read_text())["seeds"] == [
        {"seed": seed, "diverged": None} for seed in seeds
    ]


def test_train_seeds_resumes_every_seed_at_the_step_they_stopped_at(tmp_path, pointmaze_arrays):
    config = small_config(steps=80)
    straight = train_seeds(
        config,
        [0, 1],
        [tmp_path / "s0", tmp_path / "s1"],
        progress=False,
        arrays=pointmaze_arrays,
        checkpoint_dir=tmp_path / "s",
    )

    def stop_after(calls):
        count = {"n": 0}

        def on_metrics(step, metrics):
            count["n"] += 1

        return Callbacks(on_metrics=on_metrics, should_stop=lambda: count["n"] >= calls)

    # Seed 1 asks to stop after step 20: both seeds stop there, in one checkpoint.
    dirs = [tmp_path / "r0", tmp_path / "r1"]
    train_seeds(
        config, [0, 1], dirs, [Callbacks(), stop_after(1)], False, pointmaze_arrays, checkpoint_dir=tmp_path / "r"
    )
    assert [max(history(path)) for path in dirs] == [20, 20]
    resumed = train_seeds(config, [0, 1], dirs, progress=False, arrays=pointmaze_arrays, checkpoint_dir=tmp_path / "r")
    assert resumed == straight
    for seed in (0, 1):
        a, b = history(tmp_path / f"s{seed}"), history(tmp_path / f"r{seed}")
        assert sorted(a) == sorted(b) == [20, 40, 60, 80]
        np.testing.assert_allclose(
            [a[s][train_metric("total_loss")] for s in a], [b[s][train_metric("total_loss")] for s in a], rtol=1e-4
        )


def test_a_diverged_seed_is_named(tmp_path, pointmaze_arrays):
    from hiqc.train import TrainingDiverged

    config = small_config(lr=1e30, steps=40, eval_every=40)
    with pytest.raises(TrainingDiverged, match="seed 0: loss became non-finite") as raised:
        train_seeds(
            config,
            [0, 1],
            [tmp_path / "a", tmp_path / "b"],
            progress=False,
            arrays=pointmaze_arrays,
            checkpoint_dir=tmp_path / "checkpoint",
        )
    assert sorted(raised.value.by_seed) == [0, 1]
    assert str(raised.value.by_seed[1]).startswith("loss became non-finite")


@pytest.mark.parametrize("method", list(METHODS))
def test_per_episode_policy_rows_equal_single_rows(method):
    agent = tiny_agent(method)
    params = init_state(agent, 0).params
    observations = jax.random.normal(jax.random.PRNGKey(1), (3, 2))
    goals = jax.random.normal(jax.random.PRNGKey(2), (3, 2))
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    batched = jax.jit(lambda *a: per_episode(agent.act, params, *a))(observations, goals, keys)
    for i in range(3):
        single = jax.jit(agent.act)(params, observations[i : i + 1], goals[i : i + 1], keys[i])
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single[0]), rtol=1e-5, atol=1e-5)


def noisy_policy_towards_goal(params, observations, goals, keys):
    """A stochastic policy that solves some pointmaze tasks, drawing its noise from each row's key."""
    noise = jax.vmap(lambda key: jax.random.normal(key, (2,)))(keys)
    return jnp.clip(goals - observations + 0.5 * noise, -1.0, 1.0)[:, None, :]


def evaluation(params, **options):
    agent = tiny_agent("gcbc")
    with Evaluator(agent, POINTMAZE, episodes_per_task=2, seed=7, **options) as evaluator:
        evaluator.policy = jax.jit(noisy_policy_towards_goal)
        results = evaluator.evaluate(params, step=3)
        return results, evaluator.episode_lengths, evaluator.policy_calls


def reference_evaluation(params):
    evaluator = Evaluator(tiny_agent("gcbc"), POINTMAZE, episodes_per_task=2, seed=7)
    evaluator.policy = jax.jit(noisy_policy_towards_goal)
    return evaluate_one_at_a_time(evaluator, params, step=3)


def test_batched_and_worker_evaluation_equal_one_episode_at_a_time():
    params = init_state(tiny_agent("gcbc"), 0).params
    batched, batched_lengths, batched_calls = evaluation(params)
    sequential, sequential_lengths, sequential_calls = evaluation(params, envs=1)
    workers, workers_lengths, _ = evaluation(params, envs=4, workers=2, lanes=1)
    # Two lanes: a worker holds outstanding steps of both, and resets queue behind the other lane's step.
    lanes, lanes_lengths, _ = evaluation(params, envs=5, workers=2, lanes=2)
    assert 0.0 < batched["overall"] < 1.0  # some episodes end early, so the pool is refilled and reordered
    assert batched == sequential == workers == lanes
    np.testing.assert_array_equal(batched_lengths, sequential_lengths)
    np.testing.assert_array_equal(batched_lengths, workers_lengths)
    np.testing.assert_array_equal(batched_lengths, lanes_lengths)
    assert batched_calls == batched_lengths.max() and sequential_calls == batched_lengths.sum()
    reference, reference_lengths = reference_evaluation(params)
    assert batched == reference
    np.testing.assert_array_equal(batched_lengths, reference_lengths)


def test_compilation_cache_directory_and_switch(tmp_path, monkeypatch):
    previous = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv("HIQC_COMPILATION_CACHE", "off")
        assert enable_compilation_cache() is None and jax.config.jax_compilation_cache_dir is None
        monkeypatch.setenv("HIQC_COMPILATION_CACHE", str(tmp_path / "cache"))
        assert enable_compilation_cache() == tmp_path / "cache"
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "cache")
        assert enable_compilation_cache() == tmp_path / "cache"  # a configured directory is kept
    finally:
        jax.config.update("jax_compilation_cache_dir", previous)


INIT_IN_A_FRESH_PROCESS = """
import json, sys
import jax
from jax import monitoring
from hiqc.compilation_cache import enable_compilation_cache
from hiqc.registry import resolve
from hiqc.train import init_state, make_agent

events = {"hits": 0, "misses": 0}


def count(name, **_):
    if name in ("/jax/compilation_cache/cache_hits", "/jax/compilation_cache/cache_misses"):
        events[name.rsplit("_", 1)[-1]] += 1


monitoring.register_event_listener(count)
enable_compilation_cache(sys.argv[1])
config = resolve("gcbc", "pointmaze-medium-navigate-v0", {"hidden_dims": [32, 32]})
jax.block_until_ready(init_state(make_agent(config, 2, 2), 0))
print(json.dumps(events))
"""


def test_a_second_process_loads_the_eager_initialization_from_the_cache(tmp_path):
    """Initializing a train state runs its ops eagerly, each a small executable of its own, quicker to
    compile than any threshold but zero: the cache keeps them, so a trial after the first on a node
    compiles none of them."""
    import subprocess

    def init_once() -> dict:
        command = [sys.executable, "-c", INIT_IN_A_FRESH_PROCESS, str(tmp_path / "cache")]
        return json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout)

    first, second = init_once(), init_once()
    assert first["hits"] == 0 and first["misses"] > 20, first
    assert second == {"hits": first["misses"], "misses": 0}, (first, second)


def test_background_evaluation_records_the_same_results_in_order(tmp_path, pointmaze_arrays):
    config = small_config(steps=80)
    evals = []
    foreground = train(config, tmp_path / "fg", progress=False, arrays=pointmaze_arrays)
    background = train(
        config,
        tmp_path / "bg",
        Callbacks(on_eval=lambda step, results: evals.append(step)),
        progress=False,
        arrays=pointmaze_arrays,
        eval_in_background=True,
    )
    assert background == foreground and evals == [40, 80]
    assert history(tmp_path / "bg", "eval") == history(tmp_path / "fg", "eval")
    assert history(tmp_path / "bg").keys() == history(tmp_path / "fg").keys()


def test_a_checkpoint_waits_for_its_steps_background_evaluation(tmp_path, pointmaze_arrays, monkeypatch):
    config = small_config(steps=80)
    train(config, tmp_path / "straight", progress=False, arrays=pointmaze_arrays)
    # Each evaluation takes a while, as on a real benchmark, so it is still running at its checkpoint.
    evaluate = Evaluator.evaluate

    def slow_evaluate(self, *args, **kwargs):
        time.sleep(1.0)
        return evaluate(self, *args, **kwargs)

    monkeypatch.setattr(Evaluator, "evaluate", slow_evaluate)
    events = []
    callbacks = Callbacks(
        on_metrics=lambda step, metrics: events.append(("metrics", step)),
        on_eval=lambda step, results: events.append(("eval", step)),
        on_checkpoint=lambda step, path: events.append(("checkpoint", step)),
        should_stop=lambda: ("metrics", 60) in events,
    )
    train(config, tmp_path / "resumed", callbacks, False, pointmaze_arrays, eval_in_background=True)
    # Step 40's checkpoint waits for its evaluation while training goes on; the one at 60 waits for it.
    assert events == [
        ("metrics", 20),
        ("checkpoint", 20),
        ("metrics", 40),
        ("metrics", 60),
        ("eval", 40),
        ("checkpoint", 40),
        ("checkpoint", 60),
    ]
    train(config, tmp_path / "resumed", progress=False, arrays=pointmaze_arrays, eval_in_background=True)
    assert history(tmp_path / "resumed", "eval") == history(tmp_path / "straight", "eval")
    losses = {
        run: {step: line[train_metric("total_loss")] for step, line in history(tmp_path / run).items()}
        for run in ("resumed", "straight")
    }
    assert losses["resumed"] == losses["straight"]  # bit-identical continuation
