"""Training: the train state pytree, the jitted multi-step update, and the loop of one run.

`make_update` compiles `steps` gradient steps into one call: a `lax.scan` whose body samples a batch
on the device, takes the gradient of the method's loss, applies Adam and moves the Polyak targets.
Metrics are averaged on the device and fetched once per call. The loop (`train`, or `train_seeds` for
several seeds vmapped in one process) is the same for `hiqc train` and a sweep trial: it reports through
callbacks and knows nothing of Ray or MLflow.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from hiqc import checkpoint
from hiqc.agents.base import Agent
from hiqc.data import load_arrays, to_device
from hiqc.data.dataset import Dataset
from hiqc.data.sampler import sample_batch
from hiqc.errors import fail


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


def stack_states(states: list[TrainState]) -> TrainState:
    """States of several seeds on a leading seed axis (the input of a `vmap_seeds` update)."""
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *states)


def seed_state(state: TrainState, index: int) -> TrainState:
    """Seed `index` of a stacked state."""
    return jax.tree_util.tree_map(lambda leaf: leaf[index], state)


def init_states(agent: Agent, seeds: list[int]) -> TrainState:
    """Fresh states of `seeds`, stacked; seed i starts exactly as `init_state(agent, seeds[i])`."""
    return stack_states([init_state(agent, seed) for seed in seeds])


def gradient_step(agent: Agent, state: TrainState, batch: dict, key_loss: jax.Array, rng: jax.Array) -> tuple[TrainState, dict]:
    """One gradient step on a given batch; `rng` becomes the state's key for the next step."""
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


DEFAULT_COMPILATION_CACHE = "~/.cache/hiqc/jax"


def enable_compilation_cache(directory: str | Path | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache, so that a process compiling what an earlier one
    compiled (trial 2 onward of a method on a sweep worker) loads the executables from disk.

    `directory` defaults to $HIQC_COMPILATION_CACHE, else ~/.cache/hiqc/jax (keep it node-local: the
    cache is trusted code). `HIQC_COMPILATION_CACHE=off` turns it off. Without `directory`, a cache
    directory the caller already configured in JAX is kept. Returns the directory in use, or None.
    """
    if directory is None:
        if jax.config.jax_compilation_cache_dir:
            return Path(jax.config.jax_compilation_cache_dir)
        directory = os.environ.get("HIQC_COMPILATION_CACHE", DEFAULT_COMPILATION_CACHE)
        if directory.strip().lower() in ("", "off", "0", "false", "none"):
            return None
    path = Path(directory).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    # JAX's default threshold (1 s) would skip the policy, validation and sampler executables, which
    # take a few hundred milliseconds each and add up to seconds per trial.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    return path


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


class Evaluations:
    """The evaluations of a trial's seeds, recorded in the training thread in the order they were asked
    for. In the foreground each runs at once; in the background one worker thread runs them on a copy
    of the parameters while training goes on (the envs step on other cores, or in worker processes)."""

    def __init__(self, evaluator, progress: bool, background: bool):
        self.evaluator = evaluator
        self.progress = progress
        self.executor = concurrent.futures.ThreadPoolExecutor(1, "hiqc-eval") if background else None
        self.pending: list[tuple[SeedRun, int, concurrent.futures.Future]] = []

    def submit(self, run: SeedRun, step: int, params) -> None:
        if self.executor is None:
            self.record(run, step, self.evaluator.evaluate(params, step, seed=run.seed))
            return
        # A copy: the next update donates (overwrites) the state's buffers.
        params = jax.block_until_ready(jax.tree_util.tree_map(jnp.copy, params))
        self.pending.append((run, step, self.executor.submit(self.evaluator.evaluate, params, step, seed=run.seed)))

    def is_pending(self, run: SeedRun, step: int) -> bool:
        return any(r is run and s == step for r, s, _ in self.pending)

    def collect(self, before: float = 0) -> None:
        """Record the finished evaluations, waiting first for every one of a step below `before`."""
        while self.pending and (self.pending[0][1] < before or self.pending[0][2].done()):
            run, step, future = self.pending.pop(0)
            self.record(run, step, future.result())

    def record(self, run: SeedRun, step: int, results: dict) -> None:
        run.last_eval = results
        run.log.write(step, "eval", results)
        run.callbacks.on_eval(step, results)
        if self.progress:
            print(f"[eval] seed {run.seed} step {step}: " + ", ".join(f"{k} {v:.2f}" for k, v in results.items()), flush=True)

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)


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
    return train_seeds(config, [config["seed"]], [out_dir], [callbacks or Callbacks()], progress, arrays,
                       eval_workers=eval_workers, eval_in_background=eval_in_background)[0]


@dataclasses.dataclass
class SeedRun:
    """One seed's run inside `train_seeds`: its own directory, callbacks, metrics log and state."""

    seed: int
    out_dir: Path
    callbacks: Callbacks
    state: TrainState
    step: int
    log: MetricsLog
    last_eval: dict
    # The restored checkpoint's step still needs its evaluation (it was running when the checkpoint was saved).
    eval_owed: bool = False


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
    train on their own up to the others' step. Any seed's `should_stop` stops all of them. A seed whose
    loss becomes non-finite leaves the group while the others go on; at the end TrainingDiverged names
    it. Returns each seed's last evaluation.

    Evaluation: `eval_workers` > 0 steps the envs in that many worker processes (see `Evaluator`).
    `eval_in_background` evaluates in a thread while training continues, which pays off when the
    training runs on an accelerator and the envs on CPU cores it does not need. Results are the same
    either way (evaluation is seeded); they are recorded (log, `on_eval`) in step order as they
    finish, before any later checkpoint, and an evaluation still running at its own step's checkpoint
    is run again from that checkpoint after a restart.
    """
    from hiqc.evaluate import Evaluator

    seeds = list(seeds)
    callbacks = list(callbacks) if callbacks is not None else [Callbacks() for _ in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or not len(out_dirs) == len(callbacks) == len(seeds):
        fail(f"train_seeds needs distinct seeds with one out_dir and one Callbacks each; got seeds {seeds}, "
             f"{len(out_dirs)} out_dirs and {len(callbacks)} callbacks")
    enable_compilation_cache()
    train_arrays, val_arrays = arrays or load_arrays(config["env"], config["dataset_dir"])
    obs_dim, action_dim = train_arrays["observations"].shape[1], train_arrays["actions"].shape[1]
    agent = make_agent(config, obs_dim, action_dim)
    data = to_device(train_arrays, agent.start_horizon, agent.narrow_goal_rows)
    val_data = to_device(val_arrays, agent.start_horizon, agent.narrow_goal_rows)

    runs = []
    for seed, out_dir, seed_callbacks in zip(seeds, out_dirs, callbacks):
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps({**config, "seed": seed}, indent=2, sort_keys=True))
        state, meta = init_state(agent, seed), {}
        if checkpoint.exists(out_dir / "checkpoint"):
            state, meta = checkpoint.restore(out_dir / "checkpoint", state)
        step = int(state.step)
        log = MetricsLog(out_dir / "metrics.jsonl", step)
        runs.append(SeedRun(seed, out_dir, seed_callbacks, state, step, log, {}, eval_owed=bool(meta.get("eval_pending"))))

    total, every = config["steps"], config["log_every"]
    updates: dict[tuple[int, bool], Callable] = {}
    validations = {vmapped: make_validation_loss(agent, vmapped) for vmapped in (False, True)}
    diverged: dict[int, TrainingDiverged] = {}

    def seed_metrics(values: dict, index: int | None) -> dict:
        return {k: float(v if index is None else v[index]) for k, v in values.items()}

    def train_group(group: list[SeedRun], until: int) -> bool:
        """Advance `group` (all at one step) to `until`; True when a callback asked to stop."""
        step = group[0].step
        state = stack_states([run.state for run in group]) if len(group) > 1 else group[0].state
        stop = False
        while step < until and not (stop := any(run.callbacks.should_stop() for run in runs)):
            vmapped = len(group) > 1
            n = min(every, until - step)
            if (n, vmapped) not in updates:
                updates[n, vmapped] = make_update(agent, n, vmap_seeds=vmapped)
            started = time.perf_counter()
            state, train_metrics = updates[n, vmapped](state, data)
            train_metrics = jax.device_get(train_metrics)
            seconds = time.perf_counter() - started
            step += n
            val_metrics = jax.device_get(validations[vmapped](state, val_data))
            healthy = []
            for index, run in enumerate(group):
                at = index if vmapped else None
                metrics = {f"train/{k}": v for k, v in seed_metrics(train_metrics, at).items()}
                metrics["perf/steps_per_second"] = n / seconds
                try:
                    check_finite(step, metrics)
                except TrainingDiverged as error:
                    diverged[run.seed] = error
                    continue
                metrics.update({f"val/{k}": v for k, v in seed_metrics(val_metrics, at).items()})
                run.log.write(step, "train", metrics)
                run.callbacks.on_metrics(step, metrics)
                healthy.append(index)
            if progress:
                losses = ", ".join(f"{v:.4f}" for v in np.atleast_1d(train_metrics["total_loss"]))
                print(f"[train] step {step}/{total}: loss {losses} ({n / seconds:.0f} steps/s"
                      + (f" for each of {len(group)} seeds)" if vmapped else ")"), flush=True)
            if len(healthy) < len(group):
                group = [group[i] for i in healthy]
                if not group:
                    return False
                if vmapped:
                    state = jax.tree_util.tree_map(lambda leaf: leaf[np.asarray(healthy)], state)
                    if len(group) == 1:
                        state = seed_state(state, 0)
            evaluations.collect()
            for index, run in enumerate(group):
                run_state = seed_state(state, index) if len(group) > 1 else state
                if step % config["eval_every"] == 0 or step == total:
                    evaluations.submit(run, step, run_state.params)
                if step % config["checkpoint_every"] == 0 or step == total:
                    evaluations.collect(before=step)
                    meta = {"step": step, "method": config["method"], "env": config["env"], "seed": run.seed,
                            "eval_pending": evaluations.is_pending(run, step)}
                    run.callbacks.on_checkpoint(step, checkpoint.save(run.out_dir / "checkpoint", run_state, meta))
        for index, run in enumerate(group):
            run.state = seed_state(state, index) if len(group) > 1 else state
            run.step = step
        return stop

    with Evaluator(agent, config["env"], config["eval_episodes"], seed=seeds[0], workers=eval_workers) as evaluator:
        evaluations = Evaluations(evaluator, progress, eval_in_background)
        try:
            for run in runs:
                if (run.step == 0 and config["eval_at_start"]) or run.eval_owed:
                    evaluations.submit(run, run.step, run.state.params)
            while True:
                active = [run for run in runs if run.seed not in diverged and run.step < total]
                if not active:
                    break
                behind = min(run.step for run in active)
                group = [run for run in active if run.step == behind]
                until = min([run.step for run in active if run.step > behind] + [total])
                if train_group(group, until):
                    break
            evaluations.collect(before=math.inf)
        finally:
            evaluations.close()
    if diverged:
        message = str(diverged[seeds[0]]) if len(seeds) == 1 else "; ".join(
            f"seed {seed}: {error}" for seed, error in sorted(diverged.items()))
        raise TrainingDiverged(message, by_seed=diverged)
    return [run.last_eval for run in runs]
