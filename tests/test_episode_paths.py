"""Pictures of what the agents did (hiqc.episode_paths): the final evaluation records the x-y paths of each
task's first episodes from the observations, draws them on the maze's layout, and the report reads them
once (dashboards.pictures)."""

import io
import json

import numpy as np
import pytest
from conftest import POINTMAZE, small_config

from hiqc.episode_paths import (
    EPISODES_PER_TASK,
    MISSED_COLOR,
    PATHS_DIR,
    PATHS_FILE,
    REACHED_COLOR,
    WALL_COLOR,
    EpisodePaths,
    maze_layout,
    pixel_of,
)
from hiqc.evaluate import Evaluator
from hiqc.registry import resolve
from hiqc.train import Callbacks, init_state, make_agent, train


def towards_goal(params, observations, goals, keys):
    """Walks straight at the goal: it reaches the near goals of the medium maze and runs into a wall on
    the way to the far ones."""
    return np.clip(goals - observations, -1, 1)[:, None, :]


@pytest.fixture(scope="module")
def walked_to_goal():
    agent = make_agent(resolve("gcbc", POINTMAZE, {"hidden_dims": [16]}), 2, 2)
    params = init_state(agent, 0).params
    # Tasks 1 and 2 are reached by walking straight at the goal, task 3 is not.
    evaluator = Evaluator(agent, POINTMAZE, episodes_per_task=3, seed=7, tasks=(1, 2, 3))
    evaluator.policy = towards_goal
    plain = evaluator.evaluate(params)
    evaluation = evaluator.evaluation(params, paths_per_task=2)
    return plain, evaluation, evaluator.episode_lengths.copy(), evaluator.episode_successes.copy()


def test_the_paths_are_read_from_the_observations_and_change_no_result(walked_to_goal):
    plain, evaluation, lengths, successes = walked_to_goal
    paths = evaluation.paths
    assert evaluation.results == plain
    assert paths.tasks.tolist() == [1, 1, 2, 2, 3, 3]
    traced = np.arange(9) % 3 < 2  # the first two of each task's three episodes
    # A point at the reset and one after each action (this policy acts one step at a time).
    assert [len(p) for p in paths.points] == (lengths[traced] + 1).tolist()
    assert paths.success.tolist() == (successes[traced] > 0).tolist()
    assert paths.success.any() and not paths.success.all()
    # An episode is a success where its last position is within the goal radius: the env's own rule.
    reached = [np.linalg.norm(p[-1] - g) <= paths.layout.goal_radius for p, g in zip(paths.points, paths.goals)]
    assert reached == paths.success.tolist()
    # Two episodes of one task have the same goal cell and start cell (up to the reset noise).
    for task in (1, 2, 3):
        first, second = np.flatnonzero(paths.tasks == task)
        assert np.linalg.norm(paths.goals[first] - paths.goals[second]) < paths.layout.unit / 2
        assert np.linalg.norm(paths.points[first][0] - paths.points[second][0]) < paths.layout.unit / 2
    # Every point lies on a free cell of the map.
    for path in paths.points:
        cells = np.rint((path + [paths.layout.offset_x, paths.layout.offset_y]) / paths.layout.unit).astype(int)
        assert not paths.layout.walls[cells[:, 1], cells[:, 0]].any()


def colour(image: np.ndarray, pixel: tuple[int, int]) -> str:
    column, row = pixel
    red, green, blue = (np.round(image[row, column, :3] * 255)).astype(int)
    return f"#{red:02x}{green:02x}{blue:02x}"


def rgb(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)])


def nearest_drawn(colours: set[str], candidates: tuple[str, ...]) -> str:
    """Of `candidates`, the one some pixel of `colours` is closest to (lines are antialiased)."""
    return min(candidates, key=lambda c: min(np.abs(rgb(c) - rgb(p)).sum() for p in colours))


def test_a_tasks_picture_draws_the_walls_and_each_path_in_the_colour_of_its_outcome(walked_to_goal, tmp_path):
    from matplotlib.image import imread

    paths = walked_to_goal[1].paths
    files = paths.save(tmp_path)
    assert sorted(f.name for f in files) == [PATHS_FILE, "task1.png", "task2.png", "task3.png"]
    layout = paths.layout
    wall, free = np.argwhere(layout.walls == 1)[0], np.argwhere(layout.walls == 0)
    for task in (1, 2, 3):
        image = imread(io.BytesIO((tmp_path / f"task{task}.png").read_bytes()))
        assert colour(image, pixel_of(layout, *layout.cell_centre(*wall))) == WALL_COLOR
        for episode in np.flatnonzero(paths.tasks == task):
            # A point halfway along the path, away from the start and goal markers, has the path's colour.
            middle = paths.points[episode][len(paths.points[episode]) // 2]
            expected = REACHED_COLOR if paths.success[episode] else MISSED_COLOR
            column, row = pixel_of(layout, *middle)
            near = {colour(image, (column + dc, row + dr)) for dc in (-1, 0, 1) for dr in (-1, 0, 1)}
            assert nearest_drawn(near, (REACHED_COLOR, MISSED_COLOR)) == expected, (task, episode, near)
    assert len(free) > 0


def test_saved_paths_load_back_exactly(walked_to_goal, tmp_path):
    paths = walked_to_goal[1].paths
    paths.save(tmp_path)
    loaded = EpisodePaths.load(tmp_path / PATHS_FILE)
    assert loaded.layout.walls.tolist() == paths.layout.walls.tolist()
    assert (loaded.layout.unit, loaded.layout.offset_x, loaded.layout.goal_radius) == (
        paths.layout.unit,
        paths.layout.offset_x,
        paths.layout.goal_radius,
    )
    assert all(np.array_equal(a, b) for a, b in zip(loaded.points, paths.points))
    assert np.array_equal(loaded.goals, paths.goals) and np.array_equal(loaded.success, paths.success)


def test_a_manipulation_env_has_no_layout_and_builds_no_env_to_say_so(monkeypatch):
    import hiqc.env_pool

    def refuse(dataset_id):
        raise AssertionError(f"built {dataset_id}")

    monkeypatch.setattr(hiqc.env_pool, "make_env", refuse)
    assert maze_layout("cube-double-play-v0") is None
    assert maze_layout("scene-play-v0") is None


def test_only_the_final_evaluation_draws_its_paths_and_before_it_is_recorded(tmp_path, pointmaze_arrays):
    config = small_config("gcbc", steps=80, eval_episodes=EPISODES_PER_TASK + 1)
    heard = []
    callbacks = Callbacks(
        on_eval=lambda step, results: heard.append(("eval", step)),
        on_paths=lambda step, directory: heard.append(("paths", step, directory)),
    )
    train(config, tmp_path, callbacks, progress=False, arrays=pointmaze_arrays)
    assert heard == [("eval", 40), ("paths", 80, tmp_path / PATHS_DIR), ("eval", 80)]
    paths = EpisodePaths.load(tmp_path / PATHS_DIR / PATHS_FILE)
    assert paths.tasks.tolist() == np.repeat(np.arange(1, 6), EPISODES_PER_TASK).tolist()
    evals = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    final = next(line for line in evals if line["kind"] == "eval" and line["step"] == 80)
    for task in range(1, 6):
        # The recorded episodes are a part of the task's episodes: at most all of its successes.
        assert paths.success[paths.tasks == task].sum() <= round(final[f"task{task}"] * (EPISODES_PER_TASK + 1))
    assert sorted(p.name for p in (tmp_path / PATHS_DIR).iterdir()) == [PATHS_FILE] + [
        f"task{t}.png" for t in range(1, 6)
    ]


@pytest.fixture()
def picture_reads(monkeypatch):
    """The MlflowClient.download_artifacts calls for a run's pictures."""
    from mlflow import MlflowClient

    reads = []
    original = MlflowClient.download_artifacts

    def counted(self, run_id, path, dst_path=None):
        if path == "episode_paths":
            reads.append((run_id, path))
        return original(self, run_id, path, dst_path)

    monkeypatch.setattr(MlflowClient, "download_artifacts", counted)
    return reads


def test_the_report_shows_seed_0s_pictures_read_once_and_a_damaged_cached_picture_again(
    walked_to_goal, tmp_path, picture_reads
):
    from mlflow import MlflowClient

    from dashboards.demo import DemoSweep, write_demo_sweep
    from dashboards.fetch import load_runs
    from dashboards.names import env_name
    from dashboards.pictures import PICTURES_DIR
    from dashboards.report import write_report

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    demo = DemoSweep(
        experiment="pictures",
        methods=("gcbc", "hiqc"),
        envs=(POINTMAZE, "scene-play-v0"),
        seeds=(0, 1),
        policy_ablation=False,
        sensitivity=False,
        running=(),
        failed=(),
        missing=(),
    )
    experiment_id = write_demo_sweep(uri, demo, artifact_location=(tmp_path / "artifacts").as_uri())
    client = MlflowClient(uri)
    drawn = tmp_path / "drawn"
    walked_to_goal[1].paths.save(drawn)
    runs = {
        (r.data.tags["hiqc.method"], r.data.tags["hiqc.seed"]): r
        for r in client.search_runs([experiment_id])
        if r.data.tags["hiqc.env"] == POINTMAZE
    }
    for run in runs.values():  # every maze run has pictures; the report reads only seed 0's
        client.log_artifacts(run.info.run_id, str(drawn), "episode_paths")
    cache = tmp_path / "cache"

    first = load_runs("pictures", uri, cache_dir=cache)
    seed_0 = {runs[(method, "0")].info.run_id for method in demo.methods}
    assert sorted(picture_reads) == sorted((run_id, "episode_paths") for run_id in seed_0)
    assert set(first.pictures) == seed_0
    for pictures in first.pictures.values():
        assert pictures == {task: (drawn / f"task{task}.png").read_bytes() for task in (1, 2, 3)}

    picture_reads.clear()
    assert load_runs("pictures", uri, cache_dir=cache).pictures == first.pictures
    assert picture_reads == []
    damaged = cache / PICTURES_DIR / runs[("hiqc", "0")].info.run_id / "task3.png"
    damaged.write_bytes(damaged.read_bytes()[:100])
    assert load_runs("pictures", uri, cache_dir=cache).pictures == first.pictures
    assert picture_reads == [(runs[("hiqc", "0")].info.run_id, "episode_paths")]

    page = (write_report(first, tmp_path / "report").html_path).read_text()
    for label in ("GCBC", "HiQC"):
        for task in (1, 2, 3):
            assert f'alt="{label}, {env_name(POINTMAZE)}, task {task}"' in page
    assert page.count('height="150" src="data:image/png;base64,') == 6
    assert page.count("manipulation environments have no maze to draw on") == 1
