"""Training: the train state pytree, the jitted multi-step update, and the loop of a trial's seeds.

`make_update` compiles `steps` gradient steps into one call: a `lax.scan` whose body samples a batch
on the device, takes the gradient of the method's loss, applies Adam and moves the Polyak targets.
Metrics are averaged on the device and fetched once per call.

The loop (`train_seeds`; `train` is `train_seeds` of one seed) is the same for `hiqc train` and a sweep
trial: the seeds' state advances by `log_every` steps at a time, then each seed's metrics are
recorded, and the seeds are evaluated and checkpointed when their step is due. It reports through
callbacks and knows nothing of Ray or MLflow.
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from hiqc.agents.base import Agent
from hiqc.background_eval import Evaluations
from hiqc.compilation_cache import enable_compilation_cache
from hiqc.data import load_arrays
from hiqc.data.dataset import Dataset, to_device
from hiqc.data.sampler import sample_batch
from hiqc.episode_paths import EPISODES_PER_TASK
from hiqc.errors import fail
from hiqc.runs import Callbacks, SeedRun, TrialCheckpoint, seed_state, stack_states
from hiqc.schema import STEPS_PER_SECOND_METRIC, train_metric, val_metric


@flax.struct.dataclass
class TrainState:
    params: Any
    target_params: Any
    opt_state: Any
    rng: jax.Array
    step: jax.Array


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; retrying the same trial would diverge again. From `train_seeds`,
    `by_seed` holds each diverged seed's own error, for a caller that records every seed apart."""

    def __init__(self, message: str, by_seed: dict[int, "TrainingDiverged"] | None = None):
        super().__init__(message)
        self.by_seed = by_seed or {}


def make_agent(config: dict, obs_dim: int, action_dim: int) -> Agent:
    from hiqc.registry import METHODS

    return METHODS[config["method"]].agent_class(config)(config, obs_dim, action_dim)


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


def init_states(agent: Agent, seeds: list[int]) -> TrainState:
    """Fresh states of `seeds`, stacked; seed i starts exactly as `init_state(agent, seeds[i])`."""
    return stack_states([init_state(agent, seed) for seed in seeds])


def gradient_step(
    agent: Agent, state: TrainState, batch: dict, key_loss: jax.Array, rng: jax.Array
) -> tuple[TrainState, dict]:
    """One gradient step on a given batch; `rng` becomes the state's key for the next step."""
    (loss, metrics), grads = jax.value_and_grad(agent.loss, has_aux=True)(
        state.params, state.target_params, batch, key_loss
    )
    updates, opt_state = make_optimizer(agent.config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    # The targets blend in the pre-update online parameters (decisions: pre-update targets).
    rate = agent.config["target_rate"]
    target_params = jax.tree_util.tree_map(
        lambda online, target: rate * online + (1.0 - rate) * target,
        {name: state.params[name] for name in agent.target_networks},
        state.target_params,
    )
    metrics = {**metrics, "total_loss": loss}
    return TrainState(params, target_params, opt_state, rng, state.step + 1), metrics


def train_step(agent: Agent, state: TrainState, data: Dataset) -> tuple[TrainState, dict]:
    """One gradient step on a batch sampled on the device."""
    rng, key_batch, key_loss = jax.random.split(state.rng, 3)
    batch = sample_batch(key_batch, data, agent.sampler_config())
    return gradient_step(agent, state, batch, key_loss, rng)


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


def make_validation_loss(agent: Agent, vmap_seeds: bool = False) -> Callable:
    """Loss metrics on one batch of the validation split (no gradient step); with `vmap_seeds`, of each
    seed of a stacked state."""

    def validation(state, data):
        key = jax.random.fold_in(state.rng, 1)
        batch = sample_batch(key, data, agent.sampler_config())
        loss, metrics = agent.loss(state.params, state.target_params, batch, jax.random.fold_in(key, 2))
        return {**metrics, "total_loss": loss}

    if vmap_seeds:
        validation = jax.vmap(validation, in_axes=(0, None))
    return jax.jit(validation)


def non_finite(step: int, metrics: dict) -> str | None:
    """Why `metrics` at `step` mean the loss diverged, or None."""
    bad = sorted(k for k, v in metrics.items() if not math.isfinite(v))
    return f"loss became non-finite at step {step} ({', '.join(bad)})" if bad else None


class Training:
    """What the seeds of one config in one process share: the agent, the datasets in device memory, the
    compiled updates (one per interval length) and the evaluations. With several seeds the state has a
    leading seed axis and every update is vmapped; one seed's state is advanced as it is."""

    def __init__(
        self,
        config: dict,
        seeds: list[int],
        agent: Agent,
        data: Dataset,
        val_data: Dataset,
        evaluations: Evaluations,
        progress: bool,
    ):
        self.config = config
        self.vmapped = len(seeds) > 1
        self.agent = agent
        self.data = data
        self.val_data = val_data
        self.evaluations = evaluations
        self.progress = progress
        self.updates: dict[int, Callable] = {}
        self.validation = make_validation_loss(agent, self.vmapped)

    @classmethod
    @contextlib.contextmanager
    def open(
        cls,
        config: dict,
        seeds: list[int],
        arrays: tuple[dict, dict] | None,
        progress: bool,
        eval_workers: int,
        eval_in_background: bool,
    ):
        """The shared parts, with the evaluator's envs closed on the way out. Evaluations still running
        when the block ends are waited for and recorded."""
        from hiqc.evaluate import Evaluator

        enable_compilation_cache()
        train_arrays, val_arrays = arrays or load_arrays(config["env"], config["dataset_dir"])
        obs_dim, action_dim = train_arrays["observations"].shape[1], train_arrays["actions"].shape[1]
        agent = make_agent(config, obs_dim, action_dim)
        data = to_device(train_arrays, agent.start_horizon, agent.narrow_goal_rows)
        val_data = to_device(val_arrays, agent.start_horizon, agent.narrow_goal_rows)
        with Evaluator(agent, config["env"], config["eval_episodes"], seed=seeds[0], workers=eval_workers) as evaluator:
            evaluations = Evaluations(evaluator, progress, eval_in_background)
            try:
                yield cls(config, seeds, agent, data, val_data, evaluations, progress)
                evaluations.collect(before=math.inf)
            finally:
                evaluations.close()

    def fresh_state(self, seeds: list[int]) -> TrainState:
        return init_states(self.agent, seeds) if len(seeds) > 1 else init_state(self.agent, seeds[0])

    def advance(self, state: TrainState, steps: int) -> tuple[TrainState, dict, dict, float]:
        """`steps` gradient steps: the new state, its train and validation metrics (per seed when
        vmapped) and the steps per second."""
        if steps not in self.updates:
            self.updates[steps] = make_update(self.agent, steps, vmap_seeds=self.vmapped)
        started = time.perf_counter()
        state, train_metrics = self.updates[steps](state, self.data)
        train_metrics = jax.device_get(train_metrics)
        steps_per_second = steps / (time.perf_counter() - started)
        return state, train_metrics, jax.device_get(self.validation(state, self.val_data)), steps_per_second

    def of_seed(self, values, index: int):
        """Seed `index`'s part of per-seed `values` (a state or metrics)."""
        return seed_state(values, index) if self.vmapped else values

    def record(self, runs: list[SeedRun], step: int, train_metrics: dict, val_metrics: dict, speed: float) -> None:
        """Each training seed's metrics; a seed whose loss went non-finite is marked diverged instead."""
        for index, run in enumerate(runs):
            if run.diverged is not None:
                continue
            metrics = {train_metric(k): float(v) for k, v in self.of_seed(train_metrics, index).items()}
            metrics[STEPS_PER_SECOND_METRIC] = speed
            run.diverged = non_finite(step, metrics)
            if run.diverged is None:
                metrics.update({val_metric(k): float(v) for k, v in self.of_seed(val_metrics, index).items()})
                run.record_metrics(step, metrics)
        if self.progress:
            losses = ", ".join(f"{v:.4f}" for v in np.atleast_1d(train_metrics["total_loss"]))
            print(
                f"[train] step {step}/{self.config['steps']}: loss {losses} ({speed:.0f} steps/s"
                + (f" for each of {len(runs)} seeds)" if self.vmapped else ")"),
                flush=True,
            )

    def evaluate(self, runs: list[SeedRun], step: int, state: TrainState) -> None:
        """Each live seed's evaluation at `step`; the final one also draws its episodes' paths."""
        paths_per_task = EPISODES_PER_TASK if step == self.config["steps"] else 0
        for index, run in enumerate(runs):
            if run.diverged is None:
                self.evaluations.submit(run, step, self.of_seed(state, index).params, paths_per_task)


def train(
    config: dict,
    out_dir: str | Path,
    callbacks: Callbacks | None = None,
    progress: bool = True,
    arrays: tuple[dict, dict] | None = None,
    *,
    eval_workers: int = 0,
    eval_in_background: bool = False,
) -> dict:
    """Train one run to `config['steps']`, resuming from `out_dir`'s checkpoint when there is one.

    Returns the last evaluation's results ({task: success, 'overall': success}). `arrays` are the
    (train, val) host arrays when the caller already loaded them; `eval_workers` and
    `eval_in_background` as in `train_seeds`.
    """
    (results,) = train_seeds(
        config,
        [config["seed"]],
        [out_dir],
        [callbacks or Callbacks()],
        progress,
        arrays,
        checkpoint_dir=Path(out_dir) / "checkpoint",
        eval_workers=eval_workers,
        eval_in_background=eval_in_background,
    )
    return results


def train_seeds(
    config: dict,
    seeds: list[int],
    out_dirs: list[str | Path],
    callbacks: list[Callbacks] | None = None,
    progress: bool = True,
    arrays: tuple[dict, dict] | None = None,
    *,
    checkpoint_dir: str | Path,
    eval_workers: int = 0,
    eval_in_background: bool = False,
) -> list[dict]:
    """Train `config` once per seed in one process: the seeds' train states are stacked on a leading
    axis and advanced by one vmapped update, with the dataset in device memory once.

    Seed `seeds[i]` is its own run: `out_dirs[i]` holds its config (with that seed) and metrics log; it
    is evaluated with its own seed and reports through `callbacks[i]`, just as `train` would run it
    alone (the numbers agree up to float rounding). The seeds share one checkpoint, in
    `checkpoint_dir` (`hiqc.runs.TrialCheckpoint`): a restart resumes them all at its step. Any seed's
    `should_stop` stops all of them, checkpointed where they stopped. A seed whose loss becomes
    non-finite is no longer recorded while the others go on; at the end TrainingDiverged names it.
    Returns each seed's last evaluation.

    Evaluation: `eval_workers` > 0 steps the envs in that many worker processes (see `Evaluator`).
    `eval_in_background` evaluates in a thread while training continues, which pays off when the
    training runs on an accelerator and the envs on CPU cores it does not need. Results are the same
    either way (evaluation is seeded); they are recorded (log, `on_eval`) in step order as they
    finish, and a checkpoint is written only once its step's evaluations are recorded.
    """
    seeds = list(seeds)
    callbacks = list(callbacks) if callbacks is not None else [Callbacks() for _ in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or not len(out_dirs) == len(callbacks) == len(seeds):
        fail(
            f"train_seeds needs distinct seeds with one out_dir and one Callbacks each; got seeds {seeds}, "
            f"{len(out_dirs)} out_dirs and {len(callbacks)} callbacks"
        )
    total = config["steps"]

    def due(every: str) -> bool:
        return step % config[every] == 0 or step == total

    with Training.open(config, seeds, arrays, progress, eval_workers, eval_in_background) as training:
        checkpoint = TrialCheckpoint(checkpoint_dir, config, seeds, training.evaluations)
        state, step, diverged = checkpoint.restore(training.fresh_state)
        runs = [
            SeedRun.open(config, seed, out_dir, calls, step, diverged.get(seed))
            for seed, out_dir, calls in zip(seeds, out_dirs, callbacks)
        ]
        if step == 0 and config["eval_at_start"]:
            training.evaluate(runs, step, state)
        stopped = False
        while step < total and any(run.diverged is None for run in runs):
            if stopped := any(run.callbacks.should_stop() for run in runs):
                break
            steps = min(config["log_every"], total - step)
            state, train_metrics, val_metrics, speed = training.advance(state, steps)
            step += steps
            training.record(runs, step, train_metrics, val_metrics, speed)
            training.evaluations.collect()
            checkpoint.write_if_evaluated()
            if due("eval_every"):
                training.evaluate(runs, step, state)
            if due("checkpoint_every"):
                checkpoint.save(step, state, runs)
        if stopped and not due("checkpoint_every"):
            checkpoint.save(step, state, runs)  # a restart continues from where the seeds stopped
        training.evaluations.collect(before=math.inf)
        checkpoint.write_if_evaluated()
    errors = {run.seed: TrainingDiverged(run.diverged) for run in runs if run.diverged is not None}
    if errors:
        message = (
            str(errors[seeds[0]])
            if len(seeds) == 1
            else "; ".join(f"seed {seed}: {error}" for seed, error in sorted(errors.items()))
        )
        raise TrainingDiverged(message, by_seed=errors)
    return [run.last_eval for run in runs]
