"""Evaluation environments stepped as one batch, in this process or in persistent worker processes.

A pool holds a fixed number of OGBench environments (slots). `reset` starts episodes in some slots and
`step` runs one chunk of actions open-loop in some slots, each env stopping early when its episode ends.
`WorkerEnvs` gives each of W processes a contiguous block of the slots: one command goes to every
worker that owns a slot of the call before any reply is read, so the workers' physics runs in parallel.
Both pools run the same `LocalEnvs` code, so their results are identical.

Calls can also be split into `submit` and `collect`: a worker pool returns from `submit` at once, so
the caller can compute while the workers step (the evaluator computes one group of episodes' actions
while the other group's envs step); a local pool does the work in `submit`.

This module does not import JAX: a worker process only needs numpy and the environments.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import multiprocessing
import traceback

import numpy as np

from hiqc.environ import environment


def make_env(dataset_id: str):
    import ogbench

    return ogbench.make_env_and_datasets(dataset_id, env_only=True)


class LocalEnvs:
    """`count` environments in this process."""

    def __init__(self, dataset_id: str, count: int):
        self.envs = [make_env(dataset_id) for _ in range(count)]

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, slots: np.ndarray, seeds: np.ndarray, tasks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Start an episode of task `tasks[i]`, reset with `seeds[i]`, in each slot; (observations, goals)."""
        observations, goals = [], []
        # OGBench's maze envs (ogbench 1.2.2, locomaze/maze.py; no upstream issue found) draw the start
        # noise from numpy's global generator, and their settling steps sample the action space's own
        # generator: seed both (restoring the global one after), so an episode depends only on its seed
        # and not on what ran before it in this process.
        global_state = np.random.get_state()
        try:
            for slot, seed, task in zip(slots, seeds, tasks):
                env = self.envs[slot]
                np.random.seed(int(seed) % 2**32)
                env.action_space.seed(int(seed))
                ob, info = env.reset(seed=int(seed), options={"task_id": int(task), "render_goal": False})
                observations.append(ob)
                goals.append(info["goal"])
        finally:
            np.random.set_state(global_state)
        return np.asarray(observations, np.float32), np.asarray(goals, np.float32)

    def step(self, slots: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """Execute `actions[i]` ([horizon, action_dim]) in slot `slots[i]`, stopping at the episode's end.

        Returns the observations after the chunk, the env's `success` flag at its last step, whether
        the episode ended (terminated on success or truncated at the time limit), and the steps taken.
        """
        n = len(slots)
        observations, successes, done, steps = [], np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.int32)
        for i, (slot, chunk) in enumerate(zip(slots, actions)):
            for action in chunk:
                ob, _, terminated, truncated, info = self.envs[slot].step(action)
                steps[i] += 1
                successes[i] = bool(info["success"])
                done[i] = terminated or truncated
                if done[i]:
                    break
            observations.append(ob)
        return np.asarray(observations, np.float32), successes, done, steps

    def submit(self, method: str, *args):
        return getattr(self, method)(*args)

    def collect(self, submitted):
        return submitted

    def close(self) -> None:
        for env in self.envs:
            env.close()


def serve(connection, dataset_id: str, count: int) -> None:
    """A worker's main loop: build `count` envs, then answer (method, args) commands until "close"."""
    try:
        envs = LocalEnvs(dataset_id, count)
        connection.send(("ok", None))
    except Exception:
        connection.send(("error", traceback.format_exc()))
        return
    while True:
        method, args = connection.recv()
        if method == "close":
            envs.close()
            connection.send(("ok", None))
            return
        try:
            connection.send(("ok", getattr(envs, method)(*args)))
        except Exception:
            connection.send(("error", traceback.format_exc()))


# One BLAS thread per worker: OGBench's manipulation envs call numpy's linear algebra at every step, and
# W workers each running a multi-threaded BLAS oversubscribe the cores they are meant to divide
# (docs/performance.md, Evaluation, has the speeds before and after).
WORKER_ENVIRONMENT = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class WorkerError(RuntimeError):
    """An environment raised inside a worker process; the message carries the worker's traceback."""


@dataclasses.dataclass(frozen=True)
class Submitted:
    """A call sent to the workers: its ticket, and which rows of the call each worker has."""

    ticket: int
    shares: list[tuple[int, np.ndarray]]
    rows: int


class WorkerEnvs:
    """`count` environments split over `workers` persistent processes (spawned, so no JAX state is
    forked). Call `close` when done; the processes are daemons, so they also end with this process.

    Several calls may be outstanding: each worker answers its commands in the order they were sent, and
    a reply read while waiting for a later call's is kept until that call is collected."""

    def __init__(self, dataset_id: str, count: int, workers: int):
        context = multiprocessing.get_context("spawn")
        blocks = np.array_split(np.arange(count), min(workers, count))
        self.owner = np.concatenate([np.full(len(block), w) for w, block in enumerate(blocks)])
        self.local = np.concatenate([np.arange(len(block)) for block in blocks])
        self.count = count
        self.connections, self.processes = [], []
        for block in blocks:
            parent, child = context.Pipe()
            process = context.Process(target=serve, args=(child, dataset_id, len(block)), daemon=True)
            with environment(WORKER_ENVIRONMENT):
                process.start()
            self.connections.append(parent)
            self.processes.append(process)
        for connection in self.connections:
            self.receive(connection.recv())
        self.tickets = itertools.count()
        self.sent = [collections.deque() for _ in self.connections]  # per worker: tickets awaiting a reply
        self.replies = [{} for _ in self.connections]  # per worker: replies read ahead of their collect

    def __len__(self) -> int:
        return self.count

    @staticmethod
    def receive(reply):
        status, value = reply
        if status == "error":
            raise WorkerError(f"an evaluation environment failed in a worker process:\n{value}")
        return value

    def submit(self, method: str, slots: np.ndarray, *per_slot: np.ndarray) -> Submitted:
        """Send `method` to the workers owning `slots` (each its share) and return without waiting."""
        owners = self.owner[slots]
        shares = [(w, np.nonzero(owners == w)[0]) for w in range(len(self.connections))]
        shares = [(w, rows) for w, rows in shares if len(rows)]
        ticket = next(self.tickets)
        for w, rows in shares:
            self.connections[w].send((method, (self.local[slots[rows]], *(x[rows] for x in per_slot))))
            self.sent[w].append(ticket)
        return Submitted(ticket, shares, len(slots))

    def collect(self, submitted: Submitted) -> tuple[np.ndarray, ...]:
        """The outputs of a submitted call, in the order of its `slots`."""
        outputs = None
        for w, rows in submitted.shares:
            while submitted.ticket not in self.replies[w]:
                self.replies[w][self.sent[w].popleft()] = self.connections[w].recv()
            part = self.receive(self.replies[w].pop(submitted.ticket))
            if outputs is None:
                outputs = [np.empty((submitted.rows,) + p.shape[1:], p.dtype) for p in part]
            for out, p in zip(outputs, part):
                out[rows] = p
        return tuple(outputs)

    def reset(self, slots, seeds, tasks):
        return self.collect(self.submit("reset", slots, seeds, tasks))

    def step(self, slots, actions):
        return self.collect(self.submit("step", slots, actions))

    def close(self) -> None:
        for w, (connection, process) in enumerate(zip(self.connections, self.processes)):
            if process.is_alive():
                for _ in self.sent[w]:  # replies to calls never collected
                    connection.recv()
                connection.send(("close", ()))
                self.receive(connection.recv())
            process.join()
        self.connections, self.processes = [], []
