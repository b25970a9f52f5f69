"""The evaluations of a training process's seeds, run at once or in a thread beside the training."""

from __future__ import annotations

import concurrent.futures
import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

if TYPE_CHECKING:
    from hiqc.evaluate import Evaluation, Evaluator
    from hiqc.runs import SeedRun


class Evaluations:
    """The evaluations of a trial's seeds, recorded in the training thread in the order they were asked
    for. In the foreground each runs at once; in the background one worker thread runs them on a copy
    of the parameters while training goes on (the envs step on other cores, or in worker processes)."""

    def __init__(self, evaluator: Evaluator, progress: bool, background: bool):
        self.evaluator = evaluator
        self.progress = progress
        self.executor = concurrent.futures.ThreadPoolExecutor(1, "hiqc-eval") if background else None
        self.pending: list[tuple[SeedRun, int, concurrent.futures.Future]] = []

    def submit(self, run: SeedRun, step: int, params, paths_per_task: int = 0) -> None:
        """Evaluate `params` for `run` at `step`, recording the paths of `paths_per_task` episodes per task."""
        evaluate = functools.partial(self.evaluator.evaluation, step=step, seed=run.seed, paths_per_task=paths_per_task)
        if self.executor is None:
            self.record(run, step, evaluate(params))
            return
        # A copy: the next update donates (overwrites) the state's buffers.
        params = jax.block_until_ready(jax.tree_util.tree_map(jnp.copy, params))
        self.pending.append((run, step, self.executor.submit(evaluate, params)))

    def recorded_through(self, step: int) -> bool:
        """Whether every evaluation asked for at `step` or before is recorded."""
        return all(s > step for _, s, _ in self.pending)

    def collect(self, before: float = 0) -> None:
        """Record the finished evaluations, waiting first for every one of a step below `before`."""
        while self.pending and (self.pending[0][1] < before or self.pending[0][2].done()):
            run, step, future = self.pending.pop(0)
            self.record(run, step, future.result())

    def record(self, run: SeedRun, step: int, evaluation: Evaluation) -> None:
        # The pictures first: a caller may end the run once its last evaluation is recorded.
        if evaluation.paths is not None:
            run.record_paths(step, evaluation.paths)
        run.record_eval(step, evaluation.results)
        if self.progress:
            print(
                f"[eval] seed {run.seed} step {step}: "
                + ", ".join(f"{k} {v:.2f}" for k, v in evaluation.results.items()),
                flush=True,
            )

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
