"""Regenerate OGBench datasets offline, on top of the installed `ogbench` package.

The `ogbench` package ships the environments and the manipulation oracles but not the scripts that
produced the public datasets, and its loader downloads those datasets from the web. On a machine
without network access this module rebuilds them (ALGORITHMS.md §5):

- pointmaze navigate / stitch: a scripted oracle that follows the maze's BFS waypoints with Gaussian
  action noise (§5.2). No learned expert is involved, so the data is statistically equivalent to the published one.
- cube / scene / puzzle play: the package's plan oracles in the environments' data-collection mode
  (§5.3), including the scene health check.

Ant and humanoid datasets need pretrained SAC experts that the package does not ship; for those
`generate` raises a one-line `HiqcError` saying how to get the published files.

The output is the public file layout (§1.1): `<id>.npz` and `<id>-val.npz` with `observations`,
`actions`, `terminals` (1 exactly on the last row of each episode, a time-out), `qpos`, `qvel` and,
for scene and puzzle, `button_states`. Each episode of `episode_steps` steps is `episode_steps + 1`
rows: the environment's time limit is one step longer and every step is recorded, so the last row
holds the final state (its action is never used by the loaders).

The public scripts never seed numpy, so their data cannot be reproduced bit for bit. Here every
episode is seeded from (seed, split, episode index) alone, which makes a run reproducible and makes
parallel and serial runs write identical files.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hiqc.errors import fail

# Published sizes as (episodes, steps per episode); each episode is steps + 1 rows.
_MAZE_SIZES = {
    "navigate": {"medium": (1000, 1000), "large": (1000, 1000), "giant": (500, 2000), "teleport": (1000, 1000)},
    "stitch": {"medium": (5000, 200), "large": (5000, 200), "giant": (5000, 200), "teleport": (5000, 200)},
}
_PLAY_EPISODES = {
    "cube-single": 1000,
    "cube-double": 1000,
    "cube-triple": 3000,
    "cube-quadruple": 5000,
    "scene": 1000,
    "puzzle-3x3": 1000,
    "puzzle-4x4": 1000,
    "puzzle-4x5": 3000,
    "puzzle-4x6": 5000,
}
_PLAY_DEFAULT_EPISODES = 1000  # envs with no published play set (cube-octuple): the usual 1M rows
_PLAY_STEPS = 1000

MAZE_ACTION_NOISE = 0.5  # std of the Gaussian added to the unit waypoint direction (pointmaze)
STITCH_GOAL_DISTANCE = 4  # stitch goals are exactly this many BFS cells from the start
PLAN_NOISE = 0.1  # plan-oracle noise level and its temporal smoothing (§5.3)
PLAN_NOISE_SMOOTHING = 0.5
NON_CUBE_P_STACK = 0.5  # scene and puzzle use a fixed stacking probability

_OGBENCH_TYPES = ("navigate", "stitch", "explore", "play", "noisy")
_SPLITS = {"train": 0, "val": 1}


@dataclass(frozen=True)
class _Spec:
    """What a generable dataset id means: which env to build and which collection loop to run."""

    dataset_id: str
    env_name: str  # the gymnasium id, e.g. pointmaze-large-v0
    kind: str  # "navigate", "stitch" or "play"
    size: tuple[int, int]


@dataclass
class Episode:
    """One generated episode: its rows (float32 / bool / int64, ready to save) and what the oracle did."""

    arrays: dict[str, np.ndarray]
    goals_reached: int = 0  # maze: goals reached; play: oracle tasks completed
    attempts: int = 1  # scene: episodes run until one passed the health check


# ----------------------------------------------------------------------------------------------
# Which ids can be generated


@functools.lru_cache(maxsize=1)
def _specs() -> dict[str, _Spec]:
    """Every generable dataset id, read off the package's env registry so new mazes/envs appear by themselves."""
    import gymnasium
    import ogbench  # noqa: F401  (registers the OGBench envs)

    specs = {}
    for env_name in sorted(gymnasium.registry):
        maze = re.fullmatch(r"pointmaze-([a-z]+)-v0", env_name)
        if maze:
            for kind in ("navigate", "stitch"):
                size = _MAZE_SIZES[kind].get(maze.group(1), _MAZE_SIZES[kind]["large"])
                dataset_id = f"pointmaze-{maze.group(1)}-{kind}-v0"
                specs[dataset_id] = _Spec(dataset_id, env_name, kind, size)
        play = re.fullmatch(r"(cube-[a-z]+|scene|puzzle-\d+x\d+)-v0", env_name)
        if play:
            dataset_id = f"{play.group(1)}-play-v0"
            size = (_PLAY_EPISODES.get(play.group(1), _PLAY_DEFAULT_EPISODES), _PLAY_STEPS)
            specs[dataset_id] = _Spec(dataset_id, env_name, "play", size)
    return specs


def can_generate(dataset_id: str) -> bool:
    """Whether `generate` can build this dataset offline."""
    return dataset_id in _specs()


def generation_command(dataset_id: str) -> str | None:
    """The shell command that generates the dataset into the OGBench cache, or None if it cannot be generated."""
    if not can_generate(dataset_id):
        return None
    return f"hiqc data generate {dataset_id} --out ~/.ogbench/data"


def default_size(dataset_id: str) -> tuple[int, int]:
    """(num_episodes, episode_steps) of the published dataset; each episode is episode_steps + 1 rows."""
    return _spec_or_fail(dataset_id).size


def _spec_or_fail(dataset_id: str) -> _Spec:
    """The spec of a generable id, or a one-line error that says why not and what to do instead."""
    specs = _specs()
    if dataset_id in specs:
        return specs[dataset_id]
    parts = str(dataset_id).split("-")
    for marker in ("singletask", "oraclerep"):
        if marker in parts:
            # OGBench reads these variants from the files of the plain goal-conditioned dataset.
            base = "-".join(p for p in parts if p != marker and not re.fullmatch(r"task\d+", p))
            if base in specs:
                fail(f"dataset {dataset_id} is read from the files of {base}; generate {base} instead")
            return _spec_or_fail(base)  # raises, explaining why the base dataset cannot be generated
    if _is_published_id(parts):
        expert_domains = ("antmaze", "humanoidmaze", "antsoccer")
        if parts[0] in expert_domains or (parts[0] == "visual" and parts[1] in expert_domains):
            why = "it was collected by a pretrained SAC expert that the ogbench package does not ship"
        else:
            why = "hiqc regenerates only state-based pointmaze navigate/stitch and manipulation play datasets"
        fail(
            f"dataset {dataset_id} needs the published OGBench data ({why}); download it into ~/.ogbench/data "
            f"with network access (ogbench.download_datasets(['{dataset_id}'])) or pass --dataset-dir DIR "
            f"holding {dataset_id}.npz and {dataset_id}-val.npz"
        )
    fail(f"unknown dataset id {dataset_id!r}; hiqc data generate can build: {', '.join(specs)}")
    raise AssertionError  # unreachable: fail raises


def _is_published_id(parts: list[str]) -> bool:
    """An OGBench-style id (<env>-<type>-v0) whose environment is registered by the package."""
    import gymnasium

    if len(parts) < 3 or parts[-1] != "v0" or parts[-2] not in _OGBENCH_TYPES:
        return False
    return "-".join(parts[:-2] + parts[-1:]) in gymnasium.registry


# ----------------------------------------------------------------------------------------------
# Seeding: everything an episode does is a function of (seed, split, index)


@dataclass
class _Seeds:
    rng: np.random.Generator  # our own choices: start/goal cells, action noise, stacking probability
    env_seed: int  # the env's np_random (initial states, manipulation targets)
    space_seed: int  # the action space's sampler (the maze reset takes a few random steps)


def _seed_episode(seed: int, split: str, index: int) -> _Seeds:
    children = np.random.SeedSequence([seed, _SPLITS[split], index]).spawn(4)
    # The package draws from numpy's global RNG too (goal noise, teleports, plan-oracle jitter),
    # so it has to be seeded per episode as well.
    np.random.seed(int(children[0].generate_state(1)[0]))
    return _Seeds(
        rng=np.random.default_rng(children[1]),
        env_seed=int(children[2].generate_state(1)[0]),
        space_seed=int(children[3].generate_state(1)[0]),
    )


# ----------------------------------------------------------------------------------------------
# Environments (one per process, reused across episodes: every episode resets all simulator state)

_ENVS: dict[tuple[str, int], object] = {}


def _make_env(spec: _Spec, episode_steps: int):
    key = (spec.env_name, episode_steps)
    if key not in _ENVS:
        import gymnasium
        import ogbench  # noqa: F401

        kwargs = dict(terminate_at_goal=False, max_episode_steps=episode_steps + 1, disable_env_checker=True)
        if spec.kind == "play":
            kwargs["mode"] = "data_collection"  # targets come from set_new_target, not the 5 eval tasks
        _ENVS[key] = gymnasium.make(spec.env_name, **kwargs)
    return _ENVS[key]


class _Recorder:
    """Collects the per-step rows of one episode and converts them to the file dtypes."""

    def __init__(self, with_buttons: bool):
        self.keys = ["observations", "actions", "terminals", "qpos", "qvel"] + (["button_states"] if with_buttons else [])
        self.rows = {k: [] for k in self.keys}

    def add(self, ob, action, done, info):
        # qpos/qvel (and button states) of the pre-step state, i.e. of the row's observation.
        values = [ob, action, done, info["prev_qpos"], info["prev_qvel"]]
        if "button_states" in self.rows:
            values.append(info["prev_button_states"])
        for key, value in zip(self.keys, values):
            self.rows[key].append(value)

    def arrays(self) -> dict[str, np.ndarray]:
        dtypes = {"terminals": bool, "button_states": np.int64}
        return {k: np.asarray(v, dtype=dtypes.get(k, np.float32)) for k, v in self.rows.items()}


def _check_length(rows: dict[str, np.ndarray], episode_steps: int) -> None:
    if len(rows["terminals"]) != episode_steps + 1 or not rows["terminals"][-1] or rows["terminals"][:-1].any():
        raise RuntimeError(f"episode has {len(rows['terminals'])} rows, expected {episode_steps + 1} ending in a time-out")


# ----------------------------------------------------------------------------------------------
# Pointmaze (§5.2)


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


def cells_at_distance(maze_map: np.ndarray, start: tuple[int, int], distance: int) -> list[tuple[int, int]]:
    """Empty cells exactly `distance` BFS steps from `start` (4-connected), in BFS discovery order."""
    dist = {start: 0}
    queue = [start]
    for i, j in queue:  # the list grows while we iterate: a plain BFS queue
        for ni, nj in ((i - 1, j), (i, j - 1), (i + 1, j), (i, j + 1)):
            inside = 0 <= ni < maze_map.shape[0] and 0 <= nj < maze_map.shape[1]
            if inside and maze_map[ni, nj] == 0 and (ni, nj) not in dist:
                dist[(ni, nj)] = dist[(i, j)] + 1
                queue.append((ni, nj))
    return [cell for cell in queue if dist[cell] == distance]


def _maze_episode(spec: _Spec, episode_steps: int, seeds: _Seeds) -> Episode:
    env = _make_env(spec, episode_steps)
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

    recorder, goals_reached, done = _Recorder(with_buttons=False), 0, False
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
    _check_length(arrays, episode_steps)
    if spec.kind == "stitch":
        goals_reached = min(goals_reached, 1)  # one goal per episode, held once reached: report reached or not
    return Episode(arrays, goals_reached=goals_reached)


# ----------------------------------------------------------------------------------------------
# Manipulation play (§5.3)


def _stack_probability(env_name: str, rng: np.random.Generator) -> float:
    """Per-episode probability that a new cube target is on top of another cube."""
    ranges = {"single": (0.0, 0.0), "double": (0.0, 0.25), "triple": (0.05, 0.35), "quadruple": (0.1, 0.5), "octuple": (0.0, 0.35)}
    for name, (low, high) in ranges.items():
        if env_name == f"cube-{name}-v0":
            return float(rng.uniform(low, high)) if high > low else low
    return NON_CUBE_P_STACK


def _make_oracles(spec: _Spec, env) -> dict:
    from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
    from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
    from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
    from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

    noise = dict(noise=PLAN_NOISE, noise_smoothing=PLAN_NOISE_SMOOTHING)
    if spec.env_name.startswith("cube-"):
        return {"cube": CubePlanOracle(env=env, **noise)}
    if spec.env_name.startswith("puzzle-"):
        # Puzzle buttons are pressed with a closed fist; the gripper never needs to open.
        return {"button": ButtonPlanOracle(env=env, gripper_always_closed=True, **noise)}
    return {
        "cube": CubePlanOracle(env=env, **noise),
        "button": ButtonPlanOracle(env=env, **noise),
        "drawer": DrawerPlanOracle(env=env, **noise),
        "window": WindowPlanOracle(env=env, **noise),
    }


def _scene_is_healthy(env, qpos: np.ndarray) -> bool:
    """Reject scene episodes where the cube leaves the camera's view (it would make goal images ambiguous)."""
    model = env.unwrapped.model
    cube_joints = [model.joint(j).name for j in range(model.njnt) if model.joint(j).name.startswith("object_joint_")]
    for name in cube_joints:
        address = int(model.joint(name).qposadr[0])  # a free joint: x, y, z, then the quaternion
        y, z = qpos[:, address + 1], qpos[:, address + 2]
        too_far_right = y >= 0.29
        too_far_left_outside_drawer = (y <= -0.3) & ((z < 0.06) | (z > 0.08))
        if too_far_right.any() or too_far_left_outside_drawer.any():
            return False
    return True


def _play_episode(spec: _Spec, episode_steps: int, seeds: _Seeds) -> Episode:
    env = _make_env(spec, episode_steps)
    oracles = _make_oracles(spec, env)
    p_stack = _stack_probability(spec.env_name, seeds.rng)
    attempt = 0
    while True:
        attempt += 1
        # Seed the env only on the first attempt; a re-run continues its RNG so it differs.
        ob, info = env.reset(seed=seeds.env_seed if attempt == 1 else None)
        recorder = _Recorder(with_buttons="prev_button_states" in info)
        oracle = oracles[info["privileged/target_task"]]
        oracle.reset(ob, info)
        tasks_done, done = 0, False
        while not done:
            action = np.clip(np.asarray(oracle.select_action(ob, info), dtype=np.float64), -1.0, 1.0)
            next_ob, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            if oracle.done:
                tasks_done += 1
                target_ob, target_info = env.unwrapped.set_new_target(p_stack=p_stack)
                oracle = oracles[target_info["privileged/target_task"]]
                oracle.reset(target_ob, target_info)
            recorder.add(ob, action, done, info)
            ob = next_ob
        arrays = recorder.arrays()
        if not spec.env_name.startswith("scene-") or _scene_is_healthy(env, arrays["qpos"]):
            break
    _check_length(arrays, episode_steps)
    return Episode(arrays, goals_reached=tasks_done, attempts=attempt)


# ----------------------------------------------------------------------------------------------
# Public entry points


def run_episode(dataset_id: str, episode_steps: int | None = None, seed: int = 0, index: int = 0, split: str = "train") -> Episode:
    """Generate one episode exactly as `generate` would for (seed, split, index). Useful for tests and inspection.

    numpy's global RNG is reseeded for the package's own draws and restored afterwards, so callers
    keep their random stream.
    """
    spec = _spec_or_fail(dataset_id)
    steps = _positive_int(spec.size[1] if episode_steps is None else episode_steps, "--episode-steps")
    if split not in _SPLITS:
        fail(f"split must be one of {list(_SPLITS)}, got {split!r}")
    saved_state = np.random.get_state()
    try:
        seeds = _seed_episode(seed, split, index)
        if spec.kind == "play":
            return _play_episode(spec, steps, seeds)
        return _maze_episode(spec, steps, seeds)
    finally:
        np.random.set_state(saved_state)


def _episode_task(task: tuple) -> tuple[str, int, Episode]:
    """Pool entry point (module level so it pickles)."""
    dataset_id, steps, seed, split, index = task
    return split, index, run_episode(dataset_id, steps, seed, index, split)


def _positive_int(value, option: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        fail(f"{option} must be an integer >= 1, got {value!r}")
    return int(value)


def generate(
    dataset_id: str,
    out_dir: str | Path,
    num_episodes: int | None = None,
    episode_steps: int | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
) -> tuple[Path, Path]:
    """Write <out_dir>/<id>.npz (num_episodes episodes) and <id>-val.npz (max(1, num_episodes // 10)).

    Defaults are the published sizes. Everything is validated before anything is written, and each
    file appears atomically (validation file first), so an interrupted run leaves no complete-looking file.
    """
    spec = _spec_or_fail(dataset_id)
    num_episodes = _positive_int(spec.size[0] if num_episodes is None else num_episodes, "--episodes")
    episode_steps = _positive_int(spec.size[1] if episode_steps is None else episode_steps, "--episode-steps")
    workers = _positive_int(workers, "--workers")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        fail(f"--seed must be an integer >= 0, got {seed!r}")
    out = _prepare_out_dir(out_dir)
    counts = {"train": num_episodes, "val": max(1, num_episodes // 10)}

    tasks = [(dataset_id, episode_steps, int(seed), split, i) for split, n in counts.items() for i in range(n)]
    buffers = {split: _EpisodeBuffer(n, episode_steps + 1) for split, n in counts.items()}
    unit = "tasks" if spec.kind == "play" else "goals"  # what the oracle completes, shown on the bar
    for split, index, episode in _run_tasks(tasks, workers, progress, dataset_id, unit):
        buffers[split].put(index, episode.arrays)

    train_path, val_path = out / f"{dataset_id}.npz", out / f"{dataset_id}-val.npz"
    _save_atomically([(val_path, buffers["val"].arrays), (train_path, buffers["train"].arrays)])
    return train_path, val_path


def _prepare_out_dir(out_dir: str | Path) -> Path:
    out = Path(out_dir).expanduser()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        fail(f"--out {out} exists and is not a directory")
    except OSError as error:
        fail(f"--out {out} cannot be created: {error.strerror}")
    if not os.access(out, os.W_OK | os.X_OK):
        fail(f"--out {out} is not writable")
    return out


def _run_tasks(tasks: list[tuple], workers: int, progress: bool, label: str, unit: str):
    """Yield (split, index, Episode) for each task, in task order, with a progress bar over episodes."""
    from tqdm import tqdm

    workers = min(workers, len(tasks))
    with tqdm(total=len(tasks), desc=label, unit="ep", disable=not progress) as bar:
        if workers == 1:
            yield from _with_progress(map(_episode_task, tasks), bar, unit)
            return
        # spawn, not fork: the parent may hold JAX threads or a MuJoCo/OpenGL context.
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            yield from _with_progress(pool.imap(_episode_task, tasks), bar, unit)


def _with_progress(results, bar, unit: str):
    total = 0
    for count, (split, index, episode) in enumerate(results, start=1):
        total += episode.goals_reached
        bar.set_postfix({f"{unit}/ep": f"{total / count:.1f}"}, refresh=False)
        bar.update(1)
        yield split, index, episode


class _EpisodeBuffer:
    """Preallocated arrays for one split, filled episode by episode (keeps peak memory at one copy)."""

    def __init__(self, num_episodes: int, rows_per_episode: int):
        self.num_episodes = num_episodes
        self.rows = rows_per_episode
        self.arrays: dict[str, np.ndarray] = {}

    def put(self, index: int, episode: dict[str, np.ndarray]) -> None:
        if not self.arrays:
            total = self.num_episodes * self.rows
            self.arrays = {k: np.zeros((total,) + v.shape[1:], dtype=v.dtype) for k, v in episode.items()}
        start = index * self.rows
        for key, value in episode.items():
            self.arrays[key][start : start + self.rows] = value


def _save_atomically(files: list[tuple[Path, dict[str, np.ndarray]]]) -> None:
    """Write every file to a temp name in its directory, then rename them in order."""
    temps = []
    try:
        for path, arrays in files:
            fd, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            temps.append(temp)
            with os.fdopen(fd, "wb") as handle:
                np.savez_compressed(handle, **arrays)
                handle.flush()
                os.fsync(handle.fileno())
            os.chmod(temp, 0o644)  # mkstemp makes 0600 files; datasets are meant to be shared
        for (path, _), temp in zip(files, temps):
            os.replace(temp, path)
    finally:
        for temp in temps:
            if os.path.exists(temp):
                os.unlink(temp)
