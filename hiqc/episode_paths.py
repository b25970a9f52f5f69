"""Pictures of what an agent did in a maze: the x-y paths of evaluation episodes on the maze's layout.

A path is read from the observations (every OGBench maze observation with state input starts with the
agent's x and y) at each episode's reset and after each chunk of actions, so an agent acting in
chunks of k actions gets a point every k steps. The layout is the maze map the environment holds.
Nothing is rendered, so no OpenGL is needed. Manipulation environments and pixel observations have no
such positions: their evaluations record no paths.
"""

from __future__ import annotations

import dataclasses
import functools
import io
from pathlib import Path

import numpy as np

from hiqc.data import domain_of
from hiqc.schema import PATHS_ARTIFACT

# The domains whose environments are mazes; their evaluation envs are cheap to build.
MAZE_DOMAINS = ("pointmaze", "antmaze", "humanoidmaze")
# The first episodes of each task whose paths a run's final evaluation records.
EPISODES_PER_TASK = 5
PATHS_FILE = "paths.npz"
# A run's pictures go to this directory beside its metrics log (and to its MLflow artifacts of that name).
PATHS_DIR = PATHS_ARTIFACT
PIXELS_PER_CELL = 20
TITLE_PIXELS = 24
DPI = 100
WALL_COLOR = "#4a4a4a"
FLOOR_COLOR = "#ffffff"
REACHED_COLOR = "#1b9e44"
MISSED_COLOR = "#d62728"


@dataclasses.dataclass(frozen=True)
class MazeLayout:
    """A maze's walls (`walls[i, j]` is 1 where cell (i, j) is a wall) and where the cells lie: cell
    (i, j) is centred at x = j * unit - offset_x, y = i * unit - offset_y."""

    walls: np.ndarray
    unit: float
    offset_x: float
    offset_y: float
    goal_radius: float  # an episode succeeds within this distance of its goal

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(left, right, bottom, top) of the whole map in x-y coordinates."""
        rows, cols = self.walls.shape
        half = self.unit / 2
        return (
            -self.offset_x - half,
            (cols - 1) * self.unit - self.offset_x + half,
            -self.offset_y - half,
            (rows - 1) * self.unit - self.offset_y + half,
        )

    def cell_centre(self, i: int, j: int) -> tuple[float, float]:
        return j * self.unit - self.offset_x, i * self.unit - self.offset_y


def layout_of(env) -> MazeLayout | None:
    """The layout of an OGBench environment, or None when it is no maze with state observations."""
    maze = env.unwrapped
    if not hasattr(maze, "maze_map") or getattr(maze, "_ob_type", "states") != "states":
        return None
    return MazeLayout(
        np.asarray(maze.maze_map, np.int8),
        float(maze._maze_unit),
        float(maze._offset_x),
        float(maze._offset_y),
        float(maze._goal_tol),
    )


def is_maze(dataset_id: str) -> bool:
    return domain_of(dataset_id) in MAZE_DOMAINS


@functools.lru_cache(maxsize=None)
def maze_layout(dataset_id: str) -> MazeLayout | None:
    """The layout of a dataset's maze (one env built per process, on first use); None for any other env."""
    from hiqc.env_pool import make_env

    if not is_maze(dataset_id):
        return None
    env = make_env(dataset_id)
    try:
        return layout_of(env)
    finally:
        env.close()


@dataclasses.dataclass(frozen=True)
class EpisodePaths:
    """The recorded episodes of one evaluation: each one's task, x-y points from its start on, goal and
    whether it reached the goal."""

    layout: MazeLayout
    tasks: np.ndarray  # [episodes]
    points: tuple[np.ndarray, ...]  # per episode, [points, 2]
    goals: np.ndarray  # [episodes, 2]
    success: np.ndarray  # [episodes], bool

    def save(self, directory: str | Path) -> list[Path]:
        """Write `paths.npz` (every number drawn) and one picture per task, `task<N>.png`; the files."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        files = [directory / PATHS_FILE]
        lengths = np.array([len(p) for p in self.points], np.int32)
        np.savez(
            files[0],
            walls=self.layout.walls,
            geometry=np.array([self.layout.unit, self.layout.offset_x, self.layout.offset_y, self.layout.goal_radius]),
            tasks=self.tasks,
            lengths=lengths,
            points=np.concatenate(self.points) if self.points else np.zeros((0, 2), np.float32),
            goals=self.goals,
            success=self.success,
        )
        for task in np.unique(self.tasks):
            files.append(directory / f"task{int(task)}.png")
            files[-1].write_bytes(self.picture(int(task)))
        return files

    @classmethod
    def load(cls, path: str | Path) -> EpisodePaths:
        with np.load(path) as saved:
            unit, offset_x, offset_y, goal_radius = (float(v) for v in saved["geometry"])
            layout = MazeLayout(saved["walls"], unit, offset_x, offset_y, goal_radius)
            points = tuple(np.split(saved["points"], np.cumsum(saved["lengths"])[:-1]))
            return cls(layout, saved["tasks"], points, saved["goals"], saved["success"])

    def picture(self, task: int) -> bytes:
        """A PNG of task `task`'s episodes on the maze: each path from its start (a circle) in green when
        it reached its goal (a star, with the success radius around it) and in red when it did not."""
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        rows, cols = self.layout.walls.shape
        width, height = cols * PIXELS_PER_CELL, rows * PIXELS_PER_CELL + TITLE_PIXELS
        figure = Figure(figsize=(width / DPI, height / DPI), dpi=DPI)
        # The map fills the figure below the title strip, so a point's pixel follows from the extent
        # alone (`pixel_of`).
        axes = figure.add_axes((0, 0, 1, 1 - TITLE_PIXELS / height))
        left, right, bottom, top = self.layout.extent
        axes.imshow(
            self.layout.walls,
            origin="lower",
            extent=self.layout.extent,
            cmap=_wall_colors(),
            vmin=0,
            vmax=1,
            interpolation="nearest",
        )
        episodes = np.flatnonzero(self.tasks == task)
        for episode in episodes:
            color = REACHED_COLOR if self.success[episode] else MISSED_COLOR
            path = self.points[episode]
            axes.plot(path[:, 0], path[:, 1], color=color, linewidth=1.5)
            axes.plot(*path[0], marker="o", markersize=4, color=color)
        goal = self.goals[episodes[0]] if len(episodes) else None
        if goal is not None:
            axes.add_patch(Circle(goal, self.layout.goal_radius, fill=False, color="#1f4e9c", linewidth=1))
            axes.plot(*goal, marker="*", markersize=9, color="#1f4e9c")
        axes.set_xlim(left, right)
        axes.set_ylim(bottom, top)
        axes.set_axis_off()
        reached = int(self.success[episodes].sum())
        figure.text(
            0.5,
            1 - TITLE_PIXELS / height / 2,
            f"task {task}: {reached}/{len(episodes)} reached",
            ha="center",
            va="center",
            fontsize=9,
        )
        buffer = io.BytesIO()
        figure.savefig(buffer, format="png", dpi=DPI)
        return buffer.getvalue()


def pixel_of(layout: MazeLayout, x: float, y: float) -> tuple[int, int]:
    """The (column, row) pixel of point (x, y) in a task's picture."""
    left, right, bottom, top = layout.extent
    rows, cols = layout.walls.shape
    column = (x - left) / (right - left) * cols * PIXELS_PER_CELL
    row = TITLE_PIXELS + (top - y) / (top - bottom) * rows * PIXELS_PER_CELL
    return int(column), int(row)


@functools.cache
def _wall_colors():
    from matplotlib.colors import ListedColormap

    return ListedColormap([FLOOR_COLOR, WALL_COLOR])
