"""GCIQL beside OGBench's reference implementation, trained and measured by one harness on one file.

Each side can train on its own batches or on the other's, and any trained parameters can be evaluated by
either evaluation loop, so a gap between the two can be bisected: the sampler, the update and its
initialization, or the evaluation. Parameters are saved in hiqc's layout whichever side trained them,
so every measurement below runs the same code on both.

    python -m bench.side_by_side train --impl hiqc --batches hiqc --seed 0 --snapshots 5000,15000,30000
    python -m bench.side_by_side train --impl reference --batches hiqc --seed 1 --steps 15000
    python -m bench.side_by_side evaluate RUN_DIR --step 45000 --loop reference
    python -m bench.side_by_side landscape hiqc=RUN_DIR reference=RUN_DIR --steps 5000,15000 --plot v.png

`landscape` compares, on a grid of free maze cells, the learned V(s, g) toward a task's goal with the
shortest-path distance (breadth-first search on the maze map), the actor's mean action with the
direction of the shortest path, and the Q-value of that action: continuous measures, far less noisy
than a success rate.

The reference is OGBench's `impls/` directory, imported at run time from `--reference-impls` (default
$OGBENCH_IMPLS); nothing of it is copied here. Its actor's distribution library does not import under
the JAX this project pins, so when that import fails a stand-in with the one distribution GCIQL's
constant-std actor builds (a diagonal Normal) takes its place.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import random
import sys
import time
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from bench import common, fidelity
from hiqc.data.generate.maze import bfs_distances
from hiqc.errors import HiqcError, fail

CONFIGURATION = "pointmaze-medium-1000ep-45k"
RUNS = Path("~/.cache/hiqc/side-by-side").expanduser()
# The reference's batch keys that its GCIQL update reads.
BATCH_KEYS = ("observations", "next_observations", "actions", "value_goals", "actor_goals", "rewards", "masks")


class DiagonalNormal:
    """The reference actor's distribution at constant std without tanh: log-density, mode, sample."""

    def __init__(self, loc, scale_diag):
        self.loc, self.scale_diag = loc, scale_diag

    def log_prob(self, x):
        z = (x - self.loc) / self.scale_diag
        return jnp.sum(-0.5 * jnp.square(z) - jnp.log(self.scale_diag) - 0.5 * jnp.log(2 * jnp.pi), -1)

    def mode(self):
        return self.loc

    def sample(self, seed):
        return self.loc + self.scale_diag * jax.random.normal(seed, self.loc.shape)


def import_reference(impls: Path) -> None:
    if not (impls / "agents" / "gciql.py").exists():
        fail(f"--reference-impls {impls}: not OGBench's impls/ directory (no agents/gciql.py there)")
    try:
        import distrax  # noqa: F401
    except Exception:
        stand_in = types.ModuleType("distrax")
        stand_in.MultivariateNormalDiag = DiagonalNormal
        # Named by the reference's networks module at import; never built by GCIQL's continuous actor.
        for name in ("Transformed", "Categorical", "Block", "Tanh"):
            setattr(stand_in, name, type(name, (), {}))
        sys.modules["distrax"] = stand_in
    try:
        import ml_collections  # noqa: F401
    except ImportError:
        fail("the reference needs ml_collections, one of its own requirements: pip install ml_collections")
    sys.path.insert(0, str(impls))


class Harness:
    """A configuration's hiqc config, dataset and agent, with the reference's agent and batches beside."""

    def __init__(self, config: dict, hyperparameters: dict, episodes_per_task: int, train_arrays: dict):
        from hiqc.data.dataset import to_device
        from hiqc.train import make_agent

        self.config, self.hyperparameters, self.episodes_per_task = config, hyperparameters, episodes_per_task
        self.train_arrays = train_arrays
        obs, actions = train_arrays["observations"], train_arrays["actions"]
        self.agent = make_agent(config, obs.shape[1], actions.shape[1])
        self.data = to_device(train_arrays, self.agent.start_horizon, self.agent.narrow_goal_rows)

    @classmethod
    def of_configuration(cls, name: str, data_root: Path) -> "Harness":
        """The fidelity configuration `name` (bench/reference_figures.json), its dataset generated once."""
        from hiqc.data import load_arrays

        configuration = fidelity.load_configuration(fidelity.FIGURES, name, "gciql")
        config = fidelity.resolved_config("gciql", configuration)
        config["dataset_dir"] = str(fidelity.dataset_directory(configuration, data_root))
        train_arrays, _ = load_arrays(config["env"], config["dataset_dir"])
        hyperparameters = configuration["method"]["hyperparameters"]
        return cls(config, hyperparameters, configuration["evaluation"]["episodes_per_task"], train_arrays)

    def reference_config(self):
        from agents.gciql import get_config

        c, hyper = get_config(), self.hyperparameters
        c.batch_size = self.config["batch_size"]
        c.actor_hidden_dims = c.value_hidden_dims = tuple(self.config["hidden_dims"])
        c.alpha, c.expectile, c.discount = hyper["alpha"], hyper["expectile"], hyper["discount"]
        c.actor_loss, c.lr, c.tau = hyper["actor_loss"], hyper["lr"], hyper["target_rate"]
        return c

    def reference_agent(self, seed: int):
        from agents.gciql import GCIQLAgent

        a = self.train_arrays
        return GCIQLAgent.create(seed, a["observations"][:1], a["actions"][:1], self.reference_config())

    def reference_dataset(self):
        """The reference's compact layout: `valids` masks each episode's final row, `terminals` marks
        its last two rows (so the last transition's index is the trajectory's final goal)."""
        from utils.datasets import Dataset, GCDataset

        raw = self.train_arrays["terminals"].astype(np.float32)
        compact = np.minimum(raw + np.concatenate([raw[1:], [1.0]]), 1.0)
        data = Dataset.create(
            observations=self.train_arrays["observations"],
            actions=self.train_arrays["actions"],
            terminals=compact.astype(np.float32),
            valids=1.0 - raw,
        )
        return GCDataset(data, self.reference_config())

    def batches(self, source: str, seed: int):
        """step -> batch: the reference's GCDataset (numpy's global generator seeded as its main.py
        does), or hiqc's device sampler keyed by the seed and step."""
        if source == "reference":
            random.seed(seed)
            np.random.seed(seed)
            dataset, size = self.reference_dataset(), self.config["batch_size"]
            return lambda step: picked(dataset.sample(size), np.float32)
        from hiqc.data.sampler import sample_batch

        sampler_config, key = self.agent.sampler_config(), jax.random.PRNGKey(10_000 + seed)
        draw = jax.jit(lambda k: picked(sample_batch(k, self.data, sampler_config)))
        return lambda step: draw(jax.random.fold_in(key, step))


def picked(batch: dict, dtype=None) -> dict:
    """The entries of a batch that GCIQL's update reads (both sides read the same names)."""
    return {k: batch[k] if dtype is None else np.asarray(batch[k], dtype) for k in BATCH_KEYS}


# ----- one parameter layout for both sides -----
def reference_to_hiqc(params) -> tuple[dict, dict]:
    """(params, target_params) in hiqc's GCIQL layout from the reference's network params."""
    p = jax.tree_util.tree_map(np.asarray, params)

    def head(tree):
        return {"params": {"MLP_0": dict(tree["value_net"])}}

    actor = {"MLP_0": dict(p["modules_actor"]["actor_net"]), "Dense_0": dict(p["modules_actor"]["mean_net"])}
    return (
        {"value": head(p["modules_value"]), "critic": head(p["modules_critic"]), "actor": {"params": actor}},
        {"critic": head(p["modules_target_critic"])},
    )


def hiqc_to_reference(params, target_params) -> dict:
    p, t = (jax.tree_util.tree_map(np.asarray, tree) for tree in (params, target_params))
    return {
        "modules_value": {"value_net": p["value"]["params"]["MLP_0"]},
        "modules_critic": {"value_net": p["critic"]["params"]["MLP_0"]},
        "modules_target_critic": {"value_net": t["critic"]["params"]["MLP_0"]},
        "modules_actor": {"actor_net": p["actor"]["params"]["MLP_0"], "mean_net": p["actor"]["params"]["Dense_0"]},
    }


def save_snapshot(run_dir: Path, step: int, params, target_params) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / f"params_{step}.pkl").open("wb") as file:
        pickle.dump(jax.tree_util.tree_map(np.asarray, {"params": params, "target": target_params}), file)


def load_snapshot(run_dir: Path, step: int) -> dict:
    path = run_dir / f"params_{step}.pkl"
    if not path.exists():
        have = sorted(int(p.stem.removeprefix("params_")) for p in run_dir.glob("params_*.pkl"))
        fail(f"{path}: no snapshot at step {step}; the run has steps {have}")
    with path.open("rb") as file:
        return pickle.load(file)


def recorded_evaluations(run_dir: Path) -> list[dict]:
    path = run_dir / "evaluations.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


# ----- training -----
def train(harness: Harness, impl: str, batches: str, seed: int, steps: int, snapshots: list[int], run_dir: Path):
    """Train one side; hiqc on its own batches runs its real path (the fused, device-sampled update)."""
    from hiqc.train import gradient_step, init_state, make_update

    snapshots = sorted({s for s in snapshots if s < steps} | {steps})
    agent = harness.agent
    if impl == "hiqc" and batches == "hiqc":
        state, step, updates = init_state(agent, seed), 0, {}
        for target in snapshots:
            while step < target:
                n = min(harness.config["log_every"], target - step)
                if n not in updates:
                    updates[n] = make_update(agent, n)
                state, _ = updates[n](state, harness.data)
                step += n
            save_snapshot(run_dir, step, state.params, state.target_params)
        return
    batch_of = harness.batches(batches, seed)
    if impl == "hiqc":

        def one_step(state, batch):
            rng, _, key_loss = jax.random.split(state.rng, 3)
            return gradient_step(agent, state, batch, key_loss, rng)[0]

        state, update = init_state(agent, seed), jax.jit(one_step)
        for step in range(1, steps + 1):
            state = update(state, batch_of(step))
            if step in snapshots:
                save_snapshot(run_dir, step, state.params, state.target_params)
        return
    reference = harness.reference_agent(seed)
    for step in range(1, steps + 1):
        reference, _ = reference.update(batch_of(step))
        if step in snapshots:
            save_snapshot(run_dir, step, *reference_to_hiqc(reference.network.params))


# ----- evaluation -----
def evaluate(harness: Harness, snapshot: dict, loop: str, seed: int, step: int) -> dict:
    """Success per task and overall at temperature 0, by hiqc's Evaluator or the reference's loop."""
    episodes = harness.episodes_per_task
    if loop == "hiqc":
        from hiqc.evaluate import Evaluator

        with Evaluator(harness.agent, harness.config["env"], episodes, seed=seed) as evaluator:
            return evaluator.evaluate(jax.tree_util.tree_map(jnp.asarray, snapshot["params"]), step=step)
    import ogbench
    from utils.evaluation import evaluate as reference_evaluate

    random.seed(seed)
    np.random.seed(seed)
    agent = harness.reference_agent(seed)
    params = hiqc_to_reference(snapshot["params"], snapshot["target"])
    agent = agent.replace(network=agent.network.replace(params=params))
    env = ogbench.make_env_and_datasets(harness.config["env"], env_only=True)
    results = {}
    for task in range(1, 6):
        stats, _, _ = reference_evaluate(agent, env, task_id=task, config=agent.config, num_eval_episodes=episodes)
        results[f"task{task}"] = float(stats["success"])
    results["overall"] = float(np.mean(list(results.values())))
    return results


# ----- the learned landscape -----
class MazeGrid:
    """Points on the free cells of a maze (a 3x3 sub-grid per cell), each cell's breadth-first distance
    to a task's goal cell, and the unit direction of the shortest path at each point."""

    OFFSETS = (-0.3, 0.0, 0.3)  # of the maze unit, around each cell's centre

    def __init__(self, env_name: str, task: int):
        import ogbench

        env = ogbench.make_env_and_datasets(env_name, env_only=True).unwrapped
        self.env, self.maze = env, env.maze_map
        info = env.task_infos[task - 1]
        self.goal_ij, self.start_ij = tuple(info["goal_ij"]), tuple(info["init_ij"])
        self.goal_xy = np.asarray(info["goal_xy"], np.float32)
        self.distance = bfs_distances(self.maze, self.goal_ij)
        unit = env._maze_unit
        points, cells = [], []
        for cell in self.distance:
            x, y = env.ij_to_xy(cell)
            for dx in self.OFFSETS:
                for dy in self.OFFSETS:
                    points.append((x + dx * unit, y + dy * unit))
                    cells.append(cell)
        self.points, self.cells = np.asarray(points, np.float32), cells
        self.cell_distance = np.asarray([self.distance[c] for c in cells], np.float32)
        self.directions = np.asarray([self.path_direction(p, c) for p, c in zip(self.points, cells)], np.float32)

    def neighbours(self, cell):
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (cell[0] + di, cell[1] + dj)
            if self.maze[n] == 0:
                yield n

    def path_direction(self, point, cell) -> np.ndarray:
        if cell == self.goal_ij:
            target = self.goal_xy
        else:
            nearer = next(n for n in self.neighbours(cell) if self.distance[n] == self.distance[cell] - 1)
            target = np.asarray(self.env.ij_to_xy(nearer), np.float32)
        d = target - point
        return d / (np.linalg.norm(d) + 1e-9)


def landscape(harness: Harness, grid: MazeGrid, snapshot: dict) -> tuple[dict, tuple]:
    agent = harness.agent
    goals = np.repeat(grid.goal_xy[None], len(grid.points), 0)
    params = jax.tree_util.tree_map(jnp.asarray, snapshot["params"])
    v = np.asarray(agent.apply(params, "value", grid.points, goals))
    a = np.asarray(jnp.clip(agent.apply(params, "actor", grid.points, goals), -1.0, 1.0))
    q = np.asarray(agent.apply(params, "critic", grid.points, goals, a).min(0))
    cosine = np.sum(a * grid.directions, -1) / (np.linalg.norm(a, axis=-1) + 1e-9)
    far = grid.cell_distance >= 4
    start = np.asarray([c == grid.start_ij for c in grid.cells])
    measures = {
        "value_rank_corr": float(stats.spearmanr(v, -grid.cell_distance).statistic),
        "value_rank_corr_far": float(stats.spearmanr(v[far], -grid.cell_distance[far]).statistic),
        "value_mean": float(v.mean()),
        "value_at_start": float(v[start].mean()),
        "actor_cosine": float(cosine.mean()),
        "actor_cosine_far": float(cosine[far].mean()),
        "actor_cosine_start": float(cosine[start].mean()),
        "q_of_mean_action": float(q.mean()),
    }
    return measures, (v, a)


def plot_landscapes(grid: MazeGrid, fields: dict, labels: list[str], steps: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(labels), len(steps), figsize=(4.2 * len(steps), 3.8 * len(labels)), squeeze=False)
    unit, centre = grid.env._maze_unit, np.arange(len(grid.points)) % 9 == 4
    walls = [(i, j) for i in range(grid.maze.shape[0]) for j in range(grid.maze.shape[1]) if grid.maze[i, j]]
    for row, label in enumerate(labels):
        for col, step in enumerate(steps):
            ax = axes[row, col]
            ax.set_xticks([])
            ax.set_yticks([])
            if (label, step) not in fields:
                ax.axis("off")
                continue
            v, a = fields[label, step]
            for cell in walls:
                x, y = grid.env.ij_to_xy(cell)
                ax.add_patch(plt.Rectangle((x - unit / 2, y - unit / 2), unit, unit, color="0.3"))
            # Ranks, not values: far from the goal V is nearly flat at these budgets, and only its order
            # tells the way.
            shown = ax.scatter(*grid.points.T, c=stats.rankdata(v) / len(v), s=60, marker="s", cmap="viridis")
            ax.quiver(*grid.points[centre].T, *a[centre].T, scale=8, width=0.008, color="w")
            ax.plot(*grid.goal_xy, "r*", ms=12)
            ax.plot(*grid.env.ij_to_xy(grid.start_ij), "wo", ms=7, mec="k")
            ax.set_title(f"{label}, step {step}: rank of V(s, g), mean action", fontsize=9)
            ax.set_aspect("equal")
            fig.colorbar(shown, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference-impls", type=Path, default=os.environ.get("OGBENCH_IMPLS"))
    parser.add_argument("--data-dir", type=Path, default=Path("~/.cache/hiqc/bench-data").expanduser())
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("train")
    run.add_argument("--impl", choices=("hiqc", "reference"), required=True)
    run.add_argument("--batches", choices=("hiqc", "reference"), required=True)
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--steps", type=int, default=None, help="default: the configuration's budget")
    run.add_argument("--snapshots", type=common.csv_list(int), default=[])
    run.add_argument("--out", type=Path, default=None, help=f"default {RUNS}/<impl>-<batches>-s<seed>")
    ev = commands.add_parser("evaluate")
    ev.add_argument("run_dir", type=Path)
    ev.add_argument("--step", type=int, required=True)
    ev.add_argument("--loop", choices=("hiqc", "reference"), default="hiqc")
    ev.add_argument("--seed", type=int, default=0, help="the evaluation seed")
    land = commands.add_parser("landscape")
    land.add_argument("runs", nargs="+", help="label=RUN_DIR")
    land.add_argument("--steps", type=common.csv_list(int), required=True)
    land.add_argument("--task", type=int, default=5)
    land.add_argument("--plot", type=Path, default=None)
    land.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    try:
        if args.reference_impls is None:
            fail("--reference-impls: give OGBench's impls/ directory (or set OGBENCH_IMPLS)")
        import_reference(args.reference_impls.expanduser())
        harness = Harness.of_configuration(CONFIGURATION, args.data_dir)
        if args.command == "train":
            steps = args.steps or harness.config["steps"]
            out = args.out or RUNS / f"{args.impl}-{args.batches}-s{args.seed}"
            started = time.perf_counter()
            train(harness, args.impl, args.batches, args.seed, steps, args.snapshots, out)
            print(json.dumps({"run": str(out), "steps": steps, "seconds": round(time.perf_counter() - started)}))
        elif args.command == "evaluate":
            started = time.perf_counter()
            results = evaluate(harness, load_snapshot(args.run_dir, args.step), args.loop, args.seed, args.step)
            line = {"step": args.step, "loop": args.loop, "eval_seed": args.seed, **results}
            line["seconds"] = round(time.perf_counter() - started)
            with (args.run_dir / "evaluations.jsonl").open("a") as file:
                file.write(json.dumps(line) + "\n")
            print(json.dumps(line))
        else:
            grid = MazeGrid(harness.config["env"], args.task)
            pairs = [item.split("=", 1) for item in args.runs]
            if any(len(p) != 2 for p in pairs):
                fail("landscape: each run is label=RUN_DIR")
            rows, fields = [], {}
            for step in args.steps:
                for label, run_dir in pairs:
                    if (Path(run_dir) / f"params_{step}.pkl").exists():
                        measures, fields[label, step] = landscape(harness, grid, load_snapshot(Path(run_dir), step))
                        rows.append({"run": label, "step": step, **measures})
            common.print_table(rows, [(k, k, ".3f" if k not in ("run", "step") else "") for k in rows[0]])
            if args.json:
                evaluations = {label: recorded_evaluations(Path(run_dir)) for label, run_dir in pairs}
                document = {"machine": common.machine_info(), "task": args.task, "rows": rows}
                document["evaluations"] = evaluations
                args.json.write_text(json.dumps(document, indent=1) + "\n")
            if args.plot:
                plot_landscapes(grid, fields, [label for label, _ in pairs], args.steps, args.plot)
    except HiqcError as err:
        print(f"side_by_side: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
