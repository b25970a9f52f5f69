"""Training: the train state pytree, the jitted multi-step update, and the loop of one run.

`make_update` compiles `steps` gradient steps into one call: a `lax.scan` whose body samples a batch
on the device, takes the gradient of the method's loss, applies Adam and moves the Polyak targets.
Metrics are averaged on the device and fetched once per call.

The loop (`train` for one seed, `train_seeds` for several seeds vmapped in one process) is the same for
`hiqc train` and a sweep trial: a `SeedGroup` advances by `log_every` steps at a time, and after each
interval `Training.after_interval` logs, evaluates and checkpoints. It reports through callbacks and
knows nothing of Ray or MLflow.
"""

from __future__ import annotations

import contextlib
import math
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
from hiqc.errors import fail
from hiqc.runs import Callbacks, SeedGroup, SeedRun, stack_states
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


def check_finite(step: int, metrics: dict) -> None:
    bad = sorted(k for k, v in metrics.items() if not math.isfinite(v))
    if bad:
        raise TrainingDiverged(f"loss became non-finite at step {step} ({', '.join(bad)})")


class Training:
    """What the runs of one config in one process share: the agent, the datasets in device memory, the
    compiled updates, the evaluations, and which seeds diverged."""

    def __init__(
        self, config: dict, agent: Agent, data: Dataset, val_data: Dataset, evaluations: Evaluations, progress: bool
    ):
        self.config = config
        self.agent = agent
        self.data = data
        self.val_data = val_data
        self.evaluations = evaluations
        self.progress = progress
        self.updates: dict[tuple[int, bool], Callable] = {}
        self.validations = {vmapped: make_validation_loss(agent, vmapped) for vmapped in (False, True)}
        self.diverged: dict[int, TrainingDiverged] = {}

    @classmethod
    @contextlib.contextmanager
    def open(
        cls,
        config: dict,
        arrays: tuple[dict, dict] | None,
        progress: bool,
        eval_seed: int,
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
        with Evaluator(
            agent, config["env"], config["eval_episodes"], seed=eval_seed, workers=eval_workers
        ) as evaluator:
            evaluations = Evaluations(evaluator, progress, eval_in_background)
            try:
                yield cls(config, agent, data, val_data, evaluations, progress)
                evaluations.collect(before=math.inf)
            finally:
                evaluations.close()

    def open_run(self, seed: int, out_dir: str | Path, callbacks: Callbacks) -> SeedRun:
        return SeedRun.open(self.config, seed, out_dir, callbacks, init_state(self.agent, seed))

    def evaluate_at_start(self, run: SeedRun) -> None:
        """The evaluation due before any training: at step 0 with `eval_at_start`, or the one a restored
        checkpoint still owes."""
        if (run.step == 0 and self.config["eval_at_start"]) or run.eval_owed:
            self.evaluations.submit(run, run.step, run.state.params)

    def checkpoint_stopped(self, runs: list[SeedRun]) -> None:
        """Runs stopped by a callback checkpoint where they are (unless they just did), so that a
        restart continues from there."""
        every, total = self.config["checkpoint_every"], self.config["steps"]
        for run in runs:
            if run.step % every and run.step != total:
                self.evaluations.collect(before=run.step)
                run.save_checkpoint(self.config, run.step, run.state, self.evaluations.is_pending(run, run.step))

    def update(self, steps: int, vmapped: bool) -> Callable:
        if (steps, vmapped) not in self.updates:
            self.updates[steps, vmapped] = make_update(self.agent, steps, vmap_seeds=vmapped)
        return self.updates[steps, vmapped]

    def train_group(self, group: SeedGroup, until: int, runs: list[SeedRun]) -> bool:
        """Advance `group` to step `until`; True when a callback of any of `runs` asked to stop."""
        stop = False
        while group.step < until and not (stop := any(run.callbacks.should_stop() for run in runs)):
            steps = min(self.config["log_every"], until - group.step)
            vmapped = group.vmapped
            train_metrics, seconds = group.advance(self.update(steps, vmapped), steps, self.data)
            val_metrics = jax.device_get(self.validations[vmapped](group.state, self.val_data))
            self.after_interval(group, train_metrics, val_metrics, steps / seconds)
            if not group.runs:
                return False
        group.unstack()
        return stop

    def after_interval(self, group: SeedGroup, train_metrics: dict, val_metrics: dict, steps_per_second: float) -> None:
        """Log each run's metrics (a run whose loss diverged leaves the group), then evaluate and
        checkpoint the runs whose step is due."""
        step, total = group.step, self.config["steps"]
        diverged = []
        for index, run in enumerate(group.runs):
            metrics = {train_metric(k): v for k, v in group.values_of(train_metrics, index).items()}
            metrics[STEPS_PER_SECOND_METRIC] = steps_per_second
            try:
                check_finite(step, metrics)
            except TrainingDiverged as error:
                self.diverged[run.seed] = error
                diverged.append(index)
                continue
            metrics.update({val_metric(k): v for k, v in group.values_of(val_metrics, index).items()})
            run.record_metrics(step, metrics)
        if self.progress:
            losses = ", ".join(f"{v:.4f}" for v in np.atleast_1d(train_metrics["total_loss"]))
            print(
                f"[train] step {step}/{total}: loss {losses} ({steps_per_second:.0f} steps/s"
                + (f" for each of {len(group.runs)} seeds)" if group.vmapped else ")"),
                flush=True,
            )
        group.drop(diverged)
        if not group.runs:
            return
        self.evaluations.collect()
        for index, run in enumerate(group.runs):
            state = group.state_of(index)
            if step % self.config["eval_every"] == 0 or step == total:
                self.evaluations.submit(run, step, state.params)
            if step % self.config["checkpoint_every"] == 0 or step == total:
                self.evaluations.collect(before=step)
                run.save_checkpoint(self.config, step, state, eval_pending=self.evaluations.is_pending(run, step))


def raise_if_diverged(diverged: dict[int, TrainingDiverged], seeds: list[int]) -> None:
    if diverged:
        message = (
            str(diverged[seeds[0]])
            if len(seeds) == 1
            else "; ".join(f"seed {seed}: {error}" for seed, error in sorted(diverged.items()))
        )
        raise TrainingDiverged(message, by_seed=diverged)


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
    seed = config["seed"]
    with Training.open(config, arrays, progress, seed, eval_workers, eval_in_background) as training:
        run = training.open_run(seed, out_dir, callbacks or Callbacks())
        training.evaluate_at_start(run)
        if training.train_group(SeedGroup([run]), config["steps"], [run]) and seed not in training.diverged:
            training.checkpoint_stopped([run])
    raise_if_diverged(training.diverged, [seed])
    return run.last_eval


def train_seeds(
    config: dict,
    seeds: list[int],
    out_dirs: list[str | Path],
    callbacks: list[Callbacks] | None = None,
    progress: bool = True,
    arrays: tuple[dict, dict] | None = None,
    *,
    eval_workers: int = 0,
    eval_in_background: bool = False,
) -> list[dict]:
    """Train `config` once per seed in one process: the seeds' train states are stacked on a leading
    axis and advanced by one vmapped update, with the dataset in device memory once.

    Seed `seeds[i]` is its own run: `out_dirs[i]` holds its config (with that seed), metrics log and
    checkpoint; it is evaluated with its own seed and reports through `callbacks[i]`, just as `train`
    would run it alone (the numbers agree up to float rounding). A restart resumes every seed from its
    own checkpoint; seeds restored behind the others (a crash between two checkpoint writes) first
    train on their own up to the others' step. Any seed's `should_stop` stops all of them, each saving
    a checkpoint where it stopped. A seed whose
    loss becomes non-finite leaves the group while the others go on; at the end TrainingDiverged names
    it. Returns each seed's last evaluation.

    Evaluation: `eval_workers` > 0 steps the envs in that many worker processes (see `Evaluator`).
    `eval_in_background` evaluates in a thread while training continues, which pays off when the
    training runs on an accelerator and the envs on CPU cores it does not need. Results are the same
    either way (evaluation is seeded); they are recorded (log, `on_eval`) in step order as they
    finish, before any later checkpoint, and an evaluation still running at its own step's checkpoint
    is run again from that checkpoint after a restart.
    """
    seeds = list(seeds)
    callbacks = list(callbacks) if callbacks is not None else [Callbacks() for _ in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or not len(out_dirs) == len(callbacks) == len(seeds):
        fail(
            f"train_seeds needs distinct seeds with one out_dir and one Callbacks each; got seeds {seeds}, "
            f"{len(out_dirs)} out_dirs and {len(callbacks)} callbacks"
        )
    total = config["steps"]
    with Training.open(config, arrays, progress, seeds[0], eval_workers, eval_in_background) as training:
        runs = [training.open_run(seed, out_dir, calls) for seed, out_dir, calls in zip(seeds, out_dirs, callbacks)]
        for run in runs:
            training.evaluate_at_start(run)
        while active := [run for run in runs if run.seed not in training.diverged and run.step < total]:
            # Runs restored behind the others train without them up to the next run's step, then with it.
            behind = min(run.step for run in active)
            until = min([run.step for run in active if run.step > behind] + [total])
            if training.train_group(SeedGroup([run for run in active if run.step == behind]), until, runs):
                training.checkpoint_stopped([run for run in runs if run.seed not in training.diverged])
                break
    raise_if_diverged(training.diverged, seeds)
    return [run.last_eval for run in runs]
