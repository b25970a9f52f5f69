"""A trial's seeds: each seed's run (its directory, callbacks and record) and the trial's one checkpoint."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import jax
import jax.numpy as jnp
import numpy as np

from hiqc import checkpoint
from hiqc.episode_paths import PATHS_DIR
from hiqc.errors import fail
from hiqc.metrics_log import MetricsLog

if TYPE_CHECKING:
    from hiqc.background_eval import Evaluations
    from hiqc.episode_paths import EpisodePaths
    from hiqc.train import TrainState


@dataclasses.dataclass
class Callbacks:
    """How a caller hears about a run. Steps are gradient steps."""

    on_metrics: Callable[[int, dict], None] = lambda step, metrics: None
    on_eval: Callable[[int, dict], None] = lambda step, results: None
    on_checkpoint: Callable[[int, Path], None] = lambda step, path: None
    # The directory of the pictures of the final evaluation's episodes (`hiqc.episode_paths`), mazes only.
    on_paths: Callable[[int, Path], None] = lambda step, directory: None
    should_stop: Callable[[], bool] = lambda: False


def stack_states(states: list[TrainState]) -> TrainState:
    """States of several seeds on a leading seed axis (the input of a `vmap_seeds` update)."""
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *states)


def seed_state(state: TrainState, index: int | np.ndarray) -> TrainState:
    """Seed `index` of a stacked state (with an array of indices, those seeds, stacked)."""
    return jax.tree_util.tree_map(lambda leaf: leaf[index], state)


@dataclasses.dataclass
class SeedRun:
    """One seed's run: its own directory (config, metrics log), callbacks, last evaluation and, once its
    loss went non-finite, why. A diverged seed keeps its slot in the trial's state but is no longer
    recorded, evaluated or told of checkpoints."""

    seed: int
    out_dir: Path
    callbacks: Callbacks
    log: MetricsLog
    diverged: str | None = None
    last_eval: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def open(
        cls, config: dict, seed: int, out_dir: str | Path, callbacks: Callbacks, step: int, diverged: str | None
    ) -> SeedRun:
        """The run of `seed` in `out_dir`, its metrics log kept up to `step` (where the trial resumes)."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps({**config, "seed": seed}, indent=2, sort_keys=True))
        return cls(seed, out_dir, callbacks, MetricsLog(out_dir / "metrics.jsonl", step), diverged)

    def record_metrics(self, step: int, metrics: dict) -> None:
        self.log.write(step, "train", metrics)
        self.callbacks.on_metrics(step, metrics)

    def record_paths(self, step: int, paths: EpisodePaths) -> None:
        directory = self.out_dir / PATHS_DIR
        paths.save(directory)
        self.callbacks.on_paths(step, directory)

    def record_eval(self, step: int, results: dict) -> None:
        self.last_eval = results
        self.log.write(step, "eval", results)
        self.callbacks.on_eval(step, results)


def saved_step(directory: str | Path) -> int | None:
    """The step of the trial checkpoint in `directory`, None when there is none."""
    return checkpoint.read_meta(directory)["step"] if checkpoint.exists(directory) else None


class TrialCheckpoint:
    """The one checkpoint of a trial's seeds: their train state (stacked when there are several) at one
    step and each seed's record (whether it diverged, and why), so a restart brings every seed back at the
    same step. A checkpoint is written once every evaluation up to its step is recorded; while one still
    runs in the background the checkpoint waits on the host and training goes on. So no checkpoint owes an
    evaluation, and a newer checkpoint first waits for the evaluations of earlier steps."""

    def __init__(self, directory: str | Path, config: dict, seeds: list[int], evaluations: Evaluations):
        self.directory = Path(directory)
        self.config = config
        self.seeds = seeds
        self.evaluations = evaluations
        self.held: tuple[int, TrainState, list[dict], list[SeedRun]] | None = None

    def restore(self, fresh: Callable[[list[int]], TrainState]) -> tuple[TrainState, int, dict[int, str]]:
        """(state, step, each diverged seed's reason) from the checkpoint, or `fresh(seeds)` at step 0. A
        checkpoint of more seeds than asked for (the others' runs already finished) gives these seeds."""
        if not checkpoint.exists(self.directory):
            return fresh(self.seeds), 0, {}
        meta = checkpoint.read_meta(self.directory)
        if "seeds" not in meta:
            fail(
                f"{self.directory}: a checkpoint of one seed, written before a trial checkpointed its seeds "
                "together; delete it to train from step 0"
            )
        saved = [record["seed"] for record in meta["seeds"]]
        if not set(self.seeds) <= set(saved):
            fail(f"{self.directory}: its checkpoint holds seeds {saved}, not all of seeds {self.seeds}")
        state, _ = checkpoint.restore(self.directory, fresh(saved))
        if saved != self.seeds:
            indices = [saved.index(seed) for seed in self.seeds]
            state = seed_state(state, indices[0] if len(indices) == 1 else np.asarray(indices))
        diverged = {record["seed"]: record["diverged"] for record in meta["seeds"] if record["diverged"]}
        return state, meta["step"], {seed: reason for seed, reason in diverged.items() if seed in self.seeds}

    def save(self, step: int, state: TrainState, runs: list[SeedRun]) -> None:
        """Checkpoint `state` at `step`, now or once the evaluations up to `step` are recorded."""
        self.evaluations.collect(before=step)
        self.write_if_evaluated()
        records = [{"seed": run.seed, "diverged": run.diverged} for run in runs]
        self.held = (step, jax.device_get(state), records, [run for run in runs if run.diverged is None])
        self.write_if_evaluated()

    def write_if_evaluated(self) -> None:
        """Write the checkpoint waiting for its step's evaluations once they are recorded."""
        if self.held is None or not self.evaluations.recorded_through(self.held[0]):
            return
        step, state, records, training = self.held
        self.held = None
        meta = {"step": step, "method": self.config["method"], "env": self.config["env"], "seeds": records}
        path = checkpoint.save(self.directory, state, meta)
        for run in training:
            run.callbacks.on_checkpoint(step, path)
