"""Training: the train state pytree, the jitted multi-step update, and the loop of one run.

`make_update` compiles `steps` gradient steps into one call: a `lax.scan` whose body samples a batch
on the device, takes the gradient of the method's loss, applies Adam and moves the Polyak targets.
Metrics are averaged on the device and fetched once per call. The loop (`train`) is the same for
`hiqc train` and a sweep trial: it reports through callbacks and knows nothing of Ray or MLflow.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import optax

from hiqc import checkpoint
from hiqc.agents.base import Agent
from hiqc.data import load_arrays, to_device
from hiqc.data.dataset import Dataset
from hiqc.data.sampler import sample_batch


@flax.struct.dataclass
class TrainState:
    params: Any
    target_params: Any
    opt_state: Any
    rng: jax.Array
    step: jax.Array


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; retrying the same trial would diverge again."""


def make_agent(config: dict, obs_dim: int, action_dim: int) -> Agent:
    from hiqc.registry import METHODS

    return METHODS[config["method"]].agent_class()(config, obs_dim, action_dim)


def make_optimizer(config: dict) -> optax.GradientTransformation:
    return optax.adam(config["lr"])


def init_state(agent: Agent, seed: int) -> TrainState:
    key_init, key_train = jax.random.split(jax.random.PRNGKey(seed))
    params = agent.init_params(key_init)
    return TrainState(
        params=params,
        # A copy, not an alias: the update donates its input buffers.
        target_params=jax.tree_util.tree_map(jnp.copy, {name: params[name] for name in agent.target_networks}),
        opt_state=make_optimizer(agent.config).init(params),
        rng=key_train,
        step=jnp.zeros((), jnp.int32),
    )


def train_step(agent: Agent, state: TrainState, data: Dataset) -> tuple[TrainState, dict]:
    """One gradient step on a batch sampled on the device."""
    rng, key_batch, key_loss = jax.random.split(state.rng, 3)
    batch = sample_batch(key_batch, data, agent.sampler_config())
    (loss, metrics), grads = jax.value_and_grad(agent.loss, has_aux=True)(state.params, state.target_params, batch, key_loss)
    updates, opt_state = make_optimizer(agent.config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    # The references blend the pre-update online parameters into the targets (a one-step lag).
    rate = agent.config["target_rate"]
    target_params = jax.tree_util.tree_map(
        lambda online, target: rate * online + (1.0 - rate) * target,
        {name: state.params[name] for name in agent.target_networks},
        state.target_params,
    )
    metrics = {**metrics, "total_loss": loss}
    return TrainState(params, target_params, opt_state, rng, state.step + 1), metrics


def make_update(agent: Agent, steps: int, vmap_seeds: bool = False) -> Callable:
    """A jitted `update(state, data) -> (state, metrics)` running `steps` gradient steps.

    With `vmap_seeds` the state has a leading seed axis (see `init_states`) and the dataset is shared.
    The input state's buffers are donated: the caller must use the returned state.
    """

    def update(state, data):
        def body(state, _):
            return train_step(agent, state, data)

        state, metrics = jax.lax.scan(body, state, None, length=steps)
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    if vmap_seeds:
        update = jax.vmap(update, in_axes=(0, None))
    return jax.jit(update, donate_argnums=0)


def make_validation_loss(agent: Agent) -> Callable:
    """Loss metrics on one batch of the validation split (no gradient step)."""

    def validation(state, data):
        key = jax.random.fold_in(state.rng, 1)
        batch = sample_batch(key, data, agent.sampler_config())
        loss, metrics = agent.loss(state.params, state.target_params, batch, jax.random.fold_in(key, 2))
        return {**metrics, "total_loss": loss}

    return jax.jit(validation)


@dataclasses.dataclass
class Callbacks:
    """How a caller hears about a run. Steps are gradient steps."""

    on_metrics: Callable[[int, dict], None] = lambda step, metrics: None
    on_eval: Callable[[int, dict], None] = lambda step, results: None
    on_checkpoint: Callable[[int, Path], None] = lambda step, path: None
    should_stop: Callable[[], bool] = lambda: False


def check_finite(step: int, metrics: dict) -> None:
    bad = sorted(k for k, v in metrics.items() if not math.isfinite(v))
    if bad:
        raise TrainingDiverged(f"loss became non-finite at step {step} ({', '.join(bad)})")


class MetricsLog:
    """`metrics.jsonl` under the run directory; on resume, lines past the restored step are dropped so
    no step is ever recorded twice."""

    def __init__(self, path: Path, resume_step: int):
        self.path = path
        kept = []
        if path.exists():
            kept = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= resume_step]
        path.write_text("".join(line + "\n" for line in kept))

    def write(self, step: int, kind: str, values: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, "kind": kind, **values}) + "\n")


def train(
    config: dict,
    out_dir: str | Path,
    callbacks: Callbacks | None = None,
    progress: bool = True,
    arrays: tuple[dict, dict] | None = None,
) -> dict:
    """Train one run to `config['steps']`, resuming from `out_dir`'s checkpoint when there is one.

    Returns the last evaluation's results ({task: success, 'overall': success}). `arrays` are the
    (train, val) host arrays when the caller already loaded them.
    """
    from hiqc.evaluate import Evaluator

    callbacks = callbacks or Callbacks()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
    train_arrays, val_arrays = arrays or load_arrays(config["env"], config["dataset_dir"])
    obs_dim, action_dim = train_arrays["observations"].shape[1], train_arrays["actions"].shape[1]
    agent = make_agent(config, obs_dim, action_dim)
    data = to_device(train_arrays, agent.start_horizon, agent.narrow_goal_rows)
    val_data = to_device(val_arrays, agent.start_horizon, agent.narrow_goal_rows)

    state = init_state(agent, config["seed"])
    ckpt_dir = out_dir / "checkpoint"
    if checkpoint.exists(ckpt_dir):
        state, _ = checkpoint.restore(ckpt_dir, state)
    step = int(state.step)
    log = MetricsLog(out_dir / "metrics.jsonl", step)
    evaluator = Evaluator(agent, config["env"], config["eval_episodes"], seed=config["seed"])
    validation = make_validation_loss(agent)
    updates: dict[int, Callable] = {}
    total, every = config["steps"], config["log_every"]
    last_eval: dict = {}

    def run_eval(at_step):
        nonlocal last_eval
        last_eval = evaluator.evaluate(state.params, at_step)
        log.write(at_step, "eval", last_eval)
        callbacks.on_eval(at_step, last_eval)
        if progress:
            print(f"[eval] step {at_step}: " + ", ".join(f"{k} {v:.2f}" for k, v in last_eval.items()), flush=True)

    if step == 0 and config["eval_at_start"]:
        run_eval(0)
    while step < total and not callbacks.should_stop():
        n = min(every, total - step)
        if n not in updates:
            updates[n] = make_update(agent, n)
        started = time.perf_counter()
        state, metrics = updates[n](state, data)
        metrics = {f"train/{k}": float(v) for k, v in jax.device_get(metrics).items()}
        step += n
        metrics["perf/steps_per_second"] = n / (time.perf_counter() - started)
        check_finite(step, metrics)
        metrics.update({f"val/{k}": float(v) for k, v in jax.device_get(validation(state, val_data)).items()})
        log.write(step, "train", metrics)
        callbacks.on_metrics(step, metrics)
        if progress:
            print(f"[train] step {step}/{total}: loss {metrics['train/total_loss']:.4f} "
                  f"({metrics['perf/steps_per_second']:.0f} steps/s)", flush=True)
        if step % config["eval_every"] == 0 or step == total:
            run_eval(step)
        if step % config["checkpoint_every"] == 0 or step == total:
            path = checkpoint.save(ckpt_dir, state, {"step": step, "method": config["method"], "env": config["env"]})
            callbacks.on_checkpoint(step, path)
    return last_eval
