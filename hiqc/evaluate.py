"""Evaluation in the real OGBench environments, batched over episodes (decisions: evaluation protocol).

The episodes of all five evaluation tasks run together on a pool of environments (`hiqc.env_pool`):
every live episode gets its next `action_horizon` actions from one jitted policy call, and each env
executes its chunk open-loop. When an episode ends its env starts the next pending episode, so a pool
smaller than the number of episodes stays full. An episode's score is the env's `success` flag at its
last step (the evaluation envs terminate on success). An agent may hold a plan across several calls
(`Agent.goal_hold_calls`): `act` then receives what `hold_goals` last returned in place of the goal.

Each episode is reset with its own seed and draws its policy noise from its own key (episode index,
call index), so its result does not depend on the pool size, the number of worker processes, or which
episodes share a policy call: one env stepping the episodes one at a time (`evaluate_one_at_a_time`, the
readable reference) gives the same scores as the batched pool.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import os
import time
import weakref

import jax
import numpy as np

from hiqc.agents.base import Agent
from hiqc.data import domain_of, env_name_of
from hiqc.env_pool import LocalEnvs, WorkerEnvs, make_env
from hiqc.episode_paths import EpisodePaths, maze_layout
from hiqc.schema import OVERALL_RESULT, TASK_IDS, task_result

__all__ = ["Evaluation", "Evaluator", "TASK_IDS", "evaluate_one_at_a_time", "make_env"]

# A maze env is cheap to build, so the pool holds every episode. A manipulation env costs far more memory
# and time to build, and its physics outweighs a batched policy call many times over, so a few envs per
# process keep the cores busy (docs/performance.md, Evaluation, has the figures).
MANIPULATION_DOMAINS = ("cube", "scene", "puzzle")
MANIPULATION_ENVS_PER_PROCESS = 8
# Policy calls are padded to a power of two of at least this many rows (one compile per size).
MIN_CALL_ROWS = 8


def default_env_count(dataset_id: str, episodes: int, workers: int) -> int:
    if domain_of(dataset_id) in MANIPULATION_DOMAINS:
        return min(episodes, MANIPULATION_ENVS_PER_PROCESS * max(workers, 1))
    return episodes


def call_rows(live: int, capacity: int) -> int:
    """Rows of a policy call for `live` episodes: a power of two, at most the pool size."""
    return min(capacity, max(MIN_CALL_ROWS, 1 << (live - 1).bit_length()))


def per_episode(agent_fn, params, observations, goals, keys):
    """An agent function (`act`, `hold_goals`) for each row with its own key; e.g. `act` gives
    [n, action_horizon, action_dim]."""

    def one(observation, goal, key):
        return agent_fn(params, observation[None], goal[None], key)[0]

    return jax.vmap(one)(observations, goals, keys)


def episode_keys(base_key, episodes, calls):
    """The key of policy call `calls[i]` of episode `episodes[i]`."""
    return jax.vmap(lambda e, c: jax.random.fold_in(jax.random.fold_in(base_key, e), c))(episodes, calls)


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """What one evaluation gives: the success rates, and the recorded episodes' paths (None when none
    were asked for, or the env is no maze)."""

    results: dict[str, float]
    paths: EpisodePaths | None = None


class Evaluator:
    """Reusable evaluation of one agent in one environment: the envs (and worker processes) and the
    compiled policy are kept between calls. Results are deterministic for a given seed.

    envs: how many environments step together (default: every episode for the mazes, 8 per process
    for the manipulation envs). workers: 0 steps them in this process; W > 0 in W persistent worker
    processes, each owning a block of the envs, for envs whose physics dominates. lanes: the envs are
    split into this many groups stepped in turn, so that the workers step one group while this process
    computes the next group's actions; that needs a core for this process beside the workers' (on two
    cores two lanes gained with one worker and lost with two: docs/performance.md, Evaluation), so the
    default is 2 when there are workers and fewer of them than the machine's cores, else 1. Call `close`
    (or use the evaluator as a context manager) to end the workers.
    """

    def __init__(
        self,
        agent: Agent,
        dataset_id: str,
        episodes_per_task: int,
        seed: int = 0,
        tasks=TASK_IDS,
        envs: int | None = None,
        workers: int = 0,
        lanes: int | None = None,
    ):
        self.agent = agent
        self.dataset_id = dataset_id
        self.env_name = env_name_of(dataset_id)
        self.episodes_per_task = episodes_per_task
        self.seed = seed
        self.tasks = tuple(tasks)
        self.workers = workers
        self.env_count = min(
            envs or default_env_count(dataset_id, len(self.episode_tasks()), workers), len(self.episode_tasks())
        )
        self.pool: LocalEnvs | WorkerEnvs | None = None
        self.lanes = lanes or (2 if 0 < workers < (os.cpu_count() or 1) else 1)
        self.policy = jax.jit(functools.partial(per_episode, agent.act))
        self.hold_goals = jax.jit(functools.partial(per_episode, agent.hold_goals))
        self.keys = jax.jit(episode_keys)
        self.policy_calls = 0
        # Over all evaluations: env steps, and wall-clock seconds in policy calls and in env resets and
        # steps (with workers: sending to them and waiting for them, the part of their physics not overlapped).
        self.env_steps = 0
        self.seconds = {"policy": 0.0, "physics": 0.0}
        # Of the last evaluation, per episode (tasks in order): env steps taken and final success flag.
        self.episode_lengths = np.zeros(0, np.int32)
        self.episode_successes = np.zeros(0, np.float32)

    def episode_tasks(self) -> np.ndarray:
        return np.repeat(np.asarray(self.tasks), self.episodes_per_task)

    def environments(self) -> LocalEnvs | WorkerEnvs:
        if self.pool is None:
            if self.workers:
                self.pool = WorkerEnvs(self.dataset_id, self.env_count, self.workers)
                weakref.finalize(self, self.pool.close)
            else:
                self.pool = LocalEnvs(self.dataset_id, self.env_count)
        return self.pool

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def call(self, fn, params, base_key, episodes, calls, observations, goals) -> np.ndarray:
        """A jitted `per_episode` function on the live episodes, padded to a compiled row count."""
        live = len(episodes)
        rows = np.arange(call_rows(live, self.env_count)) % live
        started = time.perf_counter()
        keys = self.keys(base_key, episodes[rows], calls[rows])
        out = np.asarray(fn(params, observations[rows], goals[rows], keys))[:live]
        self.seconds["policy"] += time.perf_counter() - started
        return out

    def act(self, params, base_key, episodes, calls, observations, goals) -> np.ndarray:
        """Actions of the live episodes from one policy call."""
        actions = self.call(self.policy, params, base_key, episodes, calls, observations, goals)
        self.policy_calls += 1
        return actions

    def evaluate(self, params, step: int = 0, seed: int | None = None) -> dict[str, float]:
        """Success rate per task (`task1` .. `task5`) and `overall` (the mean of the task rates).

        `seed` (default: the evaluator's) seeds the env resets and the policy noise.
        """
        return self.evaluation(params, step, seed).results

    def evaluation(self, params, step: int = 0, seed: int | None = None, paths_per_task: int = 0) -> Evaluation:
        """The evaluation of `evaluate`, with the x-y paths of the first `paths_per_task` episodes of
        each task in a maze (`hiqc.episode_paths`). Recording them changes no result."""
        seed = self.seed if seed is None else seed
        pool = self.environments()
        tasks = self.episode_tasks()
        layout = maze_layout(self.dataset_id) if paths_per_task > 0 else None
        # The episodes of a task are consecutive (`episode_tasks`).
        traced = np.arange(len(tasks)) % self.episodes_per_task < (0 if layout is None else paths_per_task)
        episodes = Episodes(tasks, seed, step, len(pool), self.agent.obs_dim, params, traced)
        # The envs form `lanes` groups stepped in turn: while one group's envs step in the worker
        # processes, this process computes the next group's actions.
        lanes = [np.arange(lane, len(pool), self.lanes) for lane in range(min(self.lanes, len(pool)))]
        self.start(episodes, np.arange(len(pool)))
        for lane in lanes:
            self.submit_step(episodes, lane)
        while episodes.stepping:
            lane, envs, submitted = episodes.stepping.popleft()
            started = time.perf_counter()
            episodes.observations[envs], episodes.success[episodes.running[envs]], done, steps = pool.collect(submitted)
            self.seconds["physics"] += time.perf_counter() - started
            episodes.lengths[episodes.running[envs]] += steps
            episodes.trace(envs)
            episodes.running[envs[done]] = -1
            self.start(episodes, envs[done])
            self.submit_step(episodes, lane)
        self.env_steps += int(episodes.lengths.sum())
        self.episode_lengths, self.episode_successes = episodes.lengths, episodes.success
        results = success_rates(self.tasks, episodes.tasks, episodes.success)
        return Evaluation(results, None if layout is None else episodes.paths(layout))

    def start(self, episodes: Episodes, envs: np.ndarray) -> None:
        """Start the next pending episodes in `envs`; envs left over at the end stay idle."""
        envs = episodes.assign(envs)
        if len(envs):
            ids = episodes.running[envs]
            started = time.perf_counter()
            episodes.observations[envs], episodes.goals[envs] = self.pool.reset(
                envs, episodes.reset_seeds[ids], episodes.tasks[ids]
            )
            self.seconds["physics"] += time.perf_counter() - started
            episodes.trace(envs)

    def next_actions(self, episodes: Episodes, envs: np.ndarray) -> np.ndarray:
        """Actions for the live episodes in `envs` (one policy call, plus one for due held goals)."""
        ids = episodes.running[envs]
        goals = episodes.goals[envs]
        hold_calls = self.agent.goal_hold_calls
        if hold_calls is not None:
            due = episodes.calls[ids] % hold_calls == 0  # a new episode's first call is always due
            if due.any():
                fresh = self.call(
                    self.hold_goals,
                    episodes.params,
                    episodes.hold_key,
                    ids,
                    episodes.calls[ids],
                    episodes.observations[envs],
                    goals,
                )
                if episodes.held is None:
                    episodes.held = np.zeros((len(episodes.running), fresh.shape[1]), np.float32)
                episodes.held[envs[due]] = fresh[due]
            goals = episodes.held[envs]
        actions = self.act(
            episodes.params, episodes.base_key, ids, episodes.calls[ids], episodes.observations[envs], goals
        )
        episodes.calls[ids] += 1
        return actions

    def submit_step(self, episodes: Episodes, lane: np.ndarray) -> None:
        """Send the live envs of `lane` their next chunk of actions."""
        envs = lane[episodes.running[lane] >= 0]
        if len(envs):
            actions = self.next_actions(episodes, envs)
            started = time.perf_counter()
            episodes.stepping.append((lane, envs, self.pool.submit("step", envs, actions)))
            self.seconds["physics"] += time.perf_counter() - started


class Episodes:
    """The running state of one evaluation: which episode each env runs, with its observation, goal and
    held goal, and per episode the policy calls made, the success flag and the steps taken."""

    def __init__(
        self, tasks: np.ndarray, seed: int, step: int, env_count: int, obs_dim: int, params, traced: np.ndarray
    ):
        n = len(tasks)
        self.tasks = tasks
        self.reset_seeds = episode_reset_seeds(seed, n)
        self.params = params
        self.base_key = jax.random.fold_in(jax.random.PRNGKey(seed), step)
        self.hold_key = jax.random.split(self.base_key)[1]  # a key stream of its own, apart from act's
        self.running = np.full(env_count, -1)  # the episode in each env, -1 when the env is idle
        self.observations = np.zeros((env_count, obs_dim), np.float32)
        self.goals = np.zeros_like(self.observations)
        self.held = None  # per env: what `act` receives in place of the goal, for agents that hold a plan
        self.calls = np.zeros(n, np.int32)
        self.success = np.zeros(n, np.float32)
        self.lengths = np.zeros(n, np.int32)
        self.next_episode = 0
        self.stepping = collections.deque()  # (lane, envs, submitted step) in the order they were sent
        self.traced = traced  # per episode: whether its path is recorded
        self.points: dict[int, list[np.ndarray]] = {}  # of each traced episode that started
        self.goal_points: dict[int, np.ndarray] = {}

    def trace(self, envs: np.ndarray) -> None:
        """Add the position (the observation's x, y) of each traced episode running in `envs`; at its
        reset, also its goal's."""
        running = self.running[envs]
        for env in envs[(running >= 0) & self.traced[running]]:
            episode = int(self.running[env])
            if episode not in self.points:
                self.points[episode] = []
                self.goal_points[episode] = self.goals[env, :2].copy()
            self.points[episode].append(self.observations[env, :2].copy())

    def paths(self, layout) -> EpisodePaths:
        traced = np.flatnonzero(self.traced)
        return EpisodePaths(
            layout,
            self.tasks[traced],
            tuple(np.stack(self.points[e]) for e in traced),
            np.stack([self.goal_points[e] for e in traced]) if len(traced) else np.zeros((0, 2), np.float32),
            self.success[traced] > 0,
        )

    def assign(self, envs: np.ndarray) -> np.ndarray:
        """Give the next pending episodes to `envs`; the envs that got one."""
        envs = envs[: len(self.tasks) - self.next_episode]
        self.running[envs] = np.arange(self.next_episode, self.next_episode + len(envs))
        self.next_episode += len(envs)
        return envs


def episode_reset_seeds(seed: int, episodes: int) -> np.ndarray:
    return seed * 100_003 + np.arange(episodes)


def success_rates(task_ids, episode_tasks: np.ndarray, success: np.ndarray) -> dict[str, float]:
    results = {task_result(task): float(success[episode_tasks == task].mean()) for task in task_ids}
    results[OVERALL_RESULT] = float(np.mean([results[task_result(task)] for task in task_ids]))
    return results


def evaluate_one_at_a_time(
    evaluator: Evaluator, params, step: int = 0, seed: int | None = None
) -> tuple[dict[str, float], np.ndarray]:
    """The readable reference of `Evaluator.evaluate`, which must give the same results: one env runs
    the episodes one after another, each from its own reset seed, asking the evaluator's `policy` (and
    `hold_goals`) for one row at a time with the same keys. Returns the results and the episodes' lengths."""
    seed = evaluator.seed if seed is None else seed
    tasks = evaluator.episode_tasks()
    base_key = jax.random.fold_in(jax.random.PRNGKey(seed), step)
    hold_key = jax.random.split(base_key)[1]
    hold_calls = evaluator.agent.goal_hold_calls
    env = LocalEnvs(evaluator.dataset_id, 1)
    success, lengths = np.zeros(len(tasks), np.float32), np.zeros(len(tasks), np.int32)
    try:
        for episode, (task, reset_seed) in enumerate(zip(tasks, episode_reset_seeds(seed, len(tasks)))):
            observation, goal = env.reset(np.zeros(1, int), np.array([reset_seed]), np.array([task]))
            held, calls, done = goal, 0, False
            while not done:
                ids, call = np.array([episode]), np.array([calls], np.int32)
                if hold_calls is not None and calls % hold_calls == 0:
                    held = np.asarray(
                        evaluator.hold_goals(params, observation, goal, evaluator.keys(hold_key, ids, call))
                    )
                keys = evaluator.keys(base_key, ids, call)
                actions = np.asarray(evaluator.policy(params, observation, held, keys))
                calls += 1
                observation, flags, ended, steps = env.step(np.zeros(1, int), actions)
                success[episode], done, lengths[episode] = flags[0], ended[0], lengths[episode] + steps[0]
    finally:
        env.close()
    return success_rates(evaluator.tasks, tasks, success), lengths
