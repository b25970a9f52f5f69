"""Offline dataset generation (hiqc.data.generate): file format, oracle behaviour, determinism, errors.

Episodes are kept short so the whole file runs in well under a minute on two cores.
"""

from __future__ import annotations

import numpy as np
import pytest

from hiqc.data import generate as gen
from hiqc.data.generate import catalog, play
from hiqc.data.generate.episode import make_env
from hiqc.errors import HiqcError

# dm_control probes for an X display when the manipulation envs load; headless, that is only noise.
pytestmark = pytest.mark.filterwarnings("ignore:.*DISPLAY environment variable:UserWarning")

MAZE = "pointmaze-medium-navigate-v0"
EPISODES, STEPS = 4, 200
ROWS = STEPS + 1


def _load(path) -> dict[str, np.ndarray]:
    with np.load(path) as file:
        return {key: file[key] for key in file.files}


def _cells(xy: np.ndarray) -> set[tuple[int, int]]:
    """Maze cells (i, j) of xy positions (pointmaze: 4-unit cells, offset 4, as in the env's xy_to_ij)."""
    return {(int((y + 6) // 4), int((x + 6) // 4)) for x, y in xy}


@pytest.fixture(scope="module")
def maze_files(tmp_path_factory):
    out = tmp_path_factory.mktemp("maze")
    train, val = gen.generate(MAZE, out, num_episodes=EPISODES, episode_steps=STEPS, seed=0, progress=False)
    return train, val


def test_maze_files_have_the_public_layout(maze_files):
    train_path, val_path = maze_files
    assert train_path.name == f"{MAZE}.npz" and val_path.name == f"{MAZE}-val.npz"
    for path, episodes in [(train_path, EPISODES), (val_path, 1)]:
        data = _load(path)
        n = episodes * ROWS
        assert set(data) == {"observations", "actions", "terminals", "qpos", "qvel"}
        assert data["observations"].dtype == np.float32 and data["observations"].shape == (n, 2)
        assert data["actions"].dtype == np.float32 and data["actions"].shape == (n, 2)
        assert data["qpos"].dtype == np.float32 and data["qpos"].shape == (n, 2)
        assert data["qvel"].dtype == np.float32 and data["qvel"].shape == (n, 2)
        assert data["terminals"].dtype == bool and data["terminals"].shape == (n,)
        # A time-out exactly on the last row of every episode, nowhere else.
        assert np.flatnonzero(data["terminals"]).tolist() == [ROWS * (e + 1) - 1 for e in range(episodes)]
        assert np.all(np.abs(data["actions"]) <= 1.0)
        # Pointmaze observations are the position, which is qpos.
        np.testing.assert_array_equal(data["observations"], data["qpos"])
    assert not list(train_path.parent.glob("*.tmp"))  # no temp files left behind


def test_maze_oracle_travels_and_reaches_goals(maze_files):
    data = _load(maze_files[0])
    # Following BFS waypoints at 0.2 units per step crosses many 4-unit cells in 200 steps; a
    # noise-only policy would not (docs/test_calibration.md has both measured).
    for episode in data["observations"].reshape(EPISODES, ROWS, 2):
        assert len(_cells(episode)) >= 5
    # The oracle reaches a goal in most episodes, noise almost never (docs/test_calibration.md).
    goals = [gen.run_episode(MAZE, STEPS, seed=0, index=i).goals_reached for i in range(EPISODES)]
    assert sum(goals) >= EPISODES


def test_run_episode_matches_the_file_and_keeps_the_global_rng(maze_files):
    data = _load(maze_files[0])
    np.random.seed(123)
    expected_next = np.random.random()
    np.random.seed(123)
    episode = gen.run_episode(MAZE, STEPS, seed=0, index=2)
    assert np.random.random() == expected_next
    np.testing.assert_array_equal(episode.arrays["observations"], data["observations"][2 * ROWS : 3 * ROWS])


def test_parallel_generation_is_identical_to_serial(maze_files, tmp_path):
    train, val = gen.generate(
        MAZE, tmp_path, num_episodes=EPISODES, episode_steps=STEPS, seed=0, workers=2, progress=False
    )
    for serial, parallel in zip(maze_files, (train, val)):
        a, b = _load(serial), _load(parallel)
        assert a.keys() == b.keys()
        for key in a:
            assert a[key].dtype == b[key].dtype
            np.testing.assert_array_equal(a[key], b[key])


def test_seed_changes_the_data(maze_files, tmp_path):
    train, _ = gen.generate(MAZE, tmp_path, num_episodes=EPISODES, episode_steps=STEPS, seed=1, progress=False)
    assert not np.array_equal(_load(train)["observations"], _load(maze_files[0])["observations"])


def test_cube_play_moves_the_cube(tmp_path):
    steps = 100
    train, val = gen.generate("cube-single-play-v0", tmp_path, num_episodes=1, episode_steps=steps, progress=False)
    data = _load(train)
    rows = steps + 1
    assert set(data) == {"observations", "actions", "terminals", "qpos", "qvel"}
    assert data["observations"].shape == (rows, 28) and data["observations"].dtype == np.float32
    assert data["actions"].shape == (rows, 5) and np.all(np.abs(data["actions"]) <= 1.0)
    assert data["qpos"].dtype == np.float32 and data["qvel"].dtype == np.float32
    assert np.flatnonzero(data["terminals"]).tolist() == [rows - 1]
    assert _load(val)["observations"].shape == (rows, 28)
    # The cube's free joint follows the 14 arm/gripper joints. The plan oracle picks it up early and
    # carries it; an arm waving at random almost never touches it (docs/test_calibration.md).
    cube_xyz = data["qpos"][:, 14:17]
    assert np.linalg.norm(cube_xyz - cube_xyz[0], axis=1).max() > 0.05
    assert cube_xyz[:, 2].max() > 0.05  # lifted off the table (resting height 0.02)


def test_puzzle_play_presses_buttons(tmp_path):
    steps = 150
    train, val = gen.generate("puzzle-3x3-play-v0", tmp_path, num_episodes=1, episode_steps=steps, progress=False)
    presses = 0
    for path in (train, val):
        data = _load(path)
        assert set(data) == {"observations", "actions", "terminals", "qpos", "qvel", "button_states"}
        buttons = data["button_states"]
        assert buttons.dtype == np.int64 and buttons.shape == (steps + 1, 9)
        assert set(np.unique(buttons)) <= {0, 1}
        presses += np.any(np.diff(buttons, axis=0) != 0, axis=1).sum()
    # The plan oracle presses buttons several times per episode, a uniformly random arm about once:
    # two episodes together separate them cleanly (docs/test_calibration.md has the counts).
    assert presses >= 8


def test_scene_health_check_rejects_a_cube_out_of_view():
    spec = catalog.specs()["scene-play-v0"]
    env = make_env(spec, 10)
    env.reset(seed=0)
    qpos = np.tile(env.unwrapped.data.qpos.astype(np.float32), (5, 1))
    assert play.scene_is_healthy(env, qpos)
    cube_y = 15  # the cube's free joint starts at qpos[14] (x), after the arm and gripper joints
    right = qpos.copy()
    right[3, cube_y] = 0.3
    assert not play.scene_is_healthy(env, right)
    left_on_table = qpos.copy()
    left_on_table[3, cube_y], left_on_table[3, cube_y + 1] = -0.31, 0.02
    assert not play.scene_is_healthy(env, left_on_table)
    left_in_drawer = qpos.copy()
    left_in_drawer[3, cube_y], left_in_drawer[3, cube_y + 1] = -0.31, 0.07
    assert play.scene_is_healthy(env, left_in_drawer)


def test_ids_sizes_and_commands():
    assert gen.can_generate("pointmaze-large-navigate-v0")
    assert gen.can_generate("pointmaze-teleport-stitch-v0")
    assert gen.can_generate("scene-play-v0") and gen.can_generate("puzzle-4x6-play-v0")
    assert not gen.can_generate("antmaze-large-navigate-v0")
    assert not gen.can_generate("humanoidmaze-giant-navigate-v0")
    assert gen.default_size("pointmaze-large-navigate-v0") == (1000, 1000)
    assert gen.default_size("pointmaze-giant-navigate-v0") == (500, 2000)
    assert gen.default_size("pointmaze-medium-stitch-v0") == (5000, 200)
    assert gen.default_size("cube-triple-play-v0") == (3000, 1000)
    assert gen.default_size("puzzle-4x6-play-v0") == (5000, 1000)
    assert gen.default_size("scene-play-v0") == (1000, 1000)


@pytest.mark.parametrize(
    "dataset_id, kwargs, needle",
    [
        ("antmaze-large-navigate-v0", {}, "published"),
        ("humanoidmaze-giant-navigate-v0", {}, "SAC expert"),
        ("no-such-dataset-v0", {}, "pointmaze-large-navigate-v0"),
        (MAZE, {"num_episodes": 0}, "--episodes"),
        (MAZE, {"episode_steps": 0}, "--episode-steps"),
        (MAZE, {"workers": 0}, "--workers"),
    ],
)
def test_bad_requests_fail_in_one_line_and_write_nothing(tmp_path, dataset_id, kwargs, needle):
    out = tmp_path / "out"
    with pytest.raises(HiqcError) as error:
        gen.generate(dataset_id, out, progress=False, **kwargs)
    message = str(error.value)
    assert needle in message and "\n" not in message
    assert not out.exists()
