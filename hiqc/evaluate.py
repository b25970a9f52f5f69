"""Evaluation in the real OGBench environments (spec §4.1), batched over episodes.

All episodes of all five evaluation tasks run together, in lockstep: every `action_horizon` steps one
jitted policy call acts for the whole batch (finished episodes included, so the call keeps one shape
and compiles once), and each live environment executes its actions open-loop. An episode's score is
the env's `success` flag at its last step (the evaluation envs terminate on success).
"""

from __future__ import annotations

import jax
import numpy as np

from hiqc.agents.base import Agent
from hiqc.data import env_name_of

TASK_IDS = (1, 2, 3, 4, 5)


def make_env(dataset_id: str):
    import ogbench

    return ogbench.make_env_and_datasets(dataset_id, env_only=True)


class Evaluator:
    """Reusable evaluation of one agent in one environment: the envs and the compiled policy are kept
    between calls. Results are deterministic for a given seed (env resets and policy noise are seeded)."""

    def __init__(self, agent: Agent, dataset_id: str, episodes_per_task: int, seed: int = 0, tasks=TASK_IDS):
        self.agent = agent
        self.dataset_id = dataset_id
        self.env_name = env_name_of(dataset_id)
        self.episodes_per_task = episodes_per_task
        self.seed = seed
        self.tasks = tuple(tasks)
        self.envs: list = []
        self.policy = jax.jit(agent.act)
        self.policy_calls = 0

    def episode_tasks(self) -> np.ndarray:
        return np.repeat(np.asarray(self.tasks), self.episodes_per_task)

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        tasks = self.episode_tasks()
        if not self.envs:
            self.envs = [make_env(self.dataset_id) for _ in tasks]
        observations, goals = [], []
        for index, (env, task) in enumerate(zip(self.envs, tasks)):
            ob, info = env.reset(seed=self.seed * 100_003 + index, options={"task_id": int(task), "render_goal": False})
            observations.append(ob)
            goals.append(info["goal"])
        return np.asarray(observations, np.float32), np.asarray(goals, np.float32)

    def evaluate(self, params, step: int = 0) -> dict[str, float]:
        """Success rate per task (`task1` .. `task5`) and `overall` (the mean of the task rates)."""
        observations, goals = self.reset()
        n = len(self.envs)
        alive = np.ones(n, bool)
        success = np.zeros(n, np.float32)
        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), step)
        horizon = self.agent.action_horizon
        t = 0
        while alive.any():
            if t % horizon == 0:
                actions = np.asarray(self.policy(params, observations, goals, jax.random.fold_in(key, t)))
                self.policy_calls += 1
            for e in np.nonzero(alive)[0]:
                ob, _, terminated, truncated, info = self.envs[e].step(actions[e, t % horizon])
                observations[e] = ob
                success[e] = info["success"]
                alive[e] = not (terminated or truncated)
            t += 1
        tasks = self.episode_tasks()
        results = {f"task{task}": float(success[tasks == task].mean()) for task in self.tasks}
        results["overall"] = float(np.mean([results[f"task{task}"] for task in self.tasks]))
        return results
