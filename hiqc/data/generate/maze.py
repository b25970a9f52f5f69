"""Pointmaze navigate and stitch: a scripted oracle following the maze's BFS waypoints with Gaussian action noise."""

from __future__ import annotations

import numpy as np

from hiqc.data.generate.catalog import DatasetSpec
from hiqc.data.generate.episode import Episode, Recorder, Seeds, check_length, make_env

MAZE_ACTION_NOISE = 0.5  # std of the Gaussian added to the unit waypoint direction (pointmaze)
STITCH_GOAL_DISTANCE = 4  # stitch goals are exactly this many BFS cells from the start


def maze_cells(maze_map: np.ndarray) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """(empty cells, vertex cells). Vertex cells are empty cells that are not straight corridor pieces."""
    empty, vertices = [], []
    for i, j in zip(*np.nonzero(maze_map == 0)):
        i, j = int(i), int(j)
        empty.append((i, j))
        up_down = maze_map[i - 1, j] == 0 and maze_map[i + 1, j] == 0
        left_right = maze_map[i, j - 1] == 0 and maze_map[i, j + 1] == 0
        walled_sides = maze_map[i, j - 1] == 1 and maze_map[i, j + 1] == 1
        walled_ends = maze_map[i - 1, j] == 1 and maze_map[i + 1, j] == 1
        if not ((up_down and walled_sides) or (left_right and walled_ends)):
            vertices.append((i, j))
    return empty, vertices


def bfs_distances(maze_map: np.ndarray, start: tuple[int, int]) -> dict[tuple[int, int], int]:
    """Each empty cell reachable from `start` (4-connected) with its BFS distance, in discovery order."""
    dist = {start: 0}
    queue = [start]
    for i, j in queue:  # the list grows while we iterate: a plain BFS queue
        for ni, nj in ((i - 1, j), (i, j - 1), (i + 1, j), (i, j + 1)):
            inside = 0 <= ni < maze_map.shape[0] and 0 <= nj < maze_map.shape[1]
            if inside and maze_map[ni, nj] == 0 and (ni, nj) not in dist:
                dist[(ni, nj)] = dist[(i, j)] + 1
                queue.append((ni, nj))
    return dist


def cells_at_distance(maze_map: np.ndarray, start: tuple[int, int], distance: int) -> list[tuple[int, int]]:
    """Empty cells exactly `distance` BFS steps from `start` (4-connected), in BFS discovery order."""
    return [cell for cell, d in bfs_distances(maze_map, start).items() if d == distance]


def maze_episode(spec: DatasetSpec, episode_steps: int, seeds: Seeds) -> Episode:
    env = make_env(spec, episode_steps)
    maze = env.unwrapped
    maze.action_space.seed(seeds.space_seed)
    rng = seeds.rng
    empty, vertices = maze_cells(maze.maze_map)

    start = empty[rng.integers(len(empty))]
    if spec.kind == "navigate":
        goal = vertices[rng.integers(len(vertices))]
    else:
        nearby = cells_at_distance(maze.maze_map, start, STITCH_GOAL_DISTANCE)
        goal = nearby[rng.integers(len(nearby))] if nearby else start
    # Both the start and this first goal get the env's uniform ±1 noise.
    ob, _ = env.reset(seed=seeds.env_seed, options=dict(task_info=dict(init_ij=start, goal_ij=goal)))

    recorder, goals_reached, done = Recorder(with_buttons=False), 0, False
    while not done:
        xy = maze.get_xy()
        waypoint, _ = maze.get_oracle_subgoal(xy, maze.cur_goal_xy)
        direction = (waypoint - xy) / (np.linalg.norm(waypoint - xy) + 1e-6)
        # The point "expert" is the identity on the direction part of its input, so it outputs d.
        action = np.clip(direction + rng.normal(0.0, MAZE_ACTION_NOISE, size=2), -1.0, 1.0)
        next_ob, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        if info["success"]:
            goals_reached += 1
            if spec.kind == "navigate":
                # set_goal by cell applies the same ±1 noise as the reset did.
                maze.set_goal(goal_ij=vertices[rng.integers(len(vertices))])
        recorder.add(ob, action, done, info)
        ob = next_ob
    arrays = recorder.arrays()
    check_length(arrays, episode_steps)
    if spec.kind == "stitch":
        goals_reached = min(goals_reached, 1)  # one goal per episode, held once reached: report reached or not
    return Episode(arrays, goals_reached=goals_reached)
