"""Learning comparison on a generated pointmaze dataset: methods trained with the same seeds, steps,
batch and network size, evaluated in the real env (five tasks), success per task and overall.

The paper's claim checked here is HiQC >= HIQL on pointmaze (its Table: 87 vs 47 on pointmaze-large at
10^6 steps, 512x3 networks, batch 1024). This is a small-compute version of that comparison: a dataset
generated offline with the package's scripted oracle, and far fewer steps and smaller networks, so the
numbers say which method learns faster under the same small budget, not what either reaches at the
paper's budget. Every method keeps its own per-domain hyperparameters from the registry (HIQL: c = 25,
expectile 0.7; HiQC: c = 25, k = 5, expectile 0.5).

    python -m bench.learning_pointmaze                                  # HIQL vs HiQC, defaults below
    python -m bench.learning_pointmaze --methods hiql,hiqc,hgcbcac --seeds 0,1,2,3 --steps 20000

The seeds of a method train together in one process (`hiqc.train.train_seeds`, vmapped).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import common
from hiqc.data import load_arrays
from hiqc.data.generate import generate
from hiqc.registry import resolve
from hiqc.train import train_seeds

TASKS = [f"task{t}" for t in range(1, 6)]
# What each method's row says about its own hyperparameters (resolved for the dataset).
REPORTED_KEYS = ("subgoal_steps", "chunk_size", "expectile", "high_expectile", "low_expectile", "discount")


def dataset(env: str, episodes: int, episode_steps: int, data_dir: Path) -> Path:
    """The directory holding the generated dataset, generating it once (it is reused across runs)."""
    directory = data_dir / f"{env}-{episodes}x{episode_steps}"
    if not (directory / f"{env}.npz").exists():
        started = time.perf_counter()
        generate(env, directory, num_episodes=episodes, episode_steps=episode_steps, seed=0, workers=2, progress=False)
        print(
            f"generated {env}: {episodes} episodes x {episode_steps} steps in {time.perf_counter() - started:.0f} s",
            flush=True,
        )
    return directory


def run_method(method: str, args, arrays, run_dir: Path) -> dict:
    overrides = {
        "steps": args.steps,
        "log_every": args.steps,
        "eval_every": args.steps,
        "checkpoint_every": args.steps,
        "batch_size": args.batch_size,
        "hidden_dims": args.hidden_dims,
        "eval_episodes": args.eval_episodes,
    }
    config = resolve(method, args.env, overrides)
    started = time.perf_counter()
    results = train_seeds(
        config,
        args.seeds,
        [run_dir / f"{method}-s{seed}" for seed in args.seeds],
        arrays=arrays,
        progress=False,
        checkpoint_dir=run_dir / f"{method}-checkpoint",
    )
    seconds = time.perf_counter() - started
    per_task = {task: float(np.mean([r[task] for r in results])) for task in TASKS}
    overall = [r["overall"] for r in results]
    return {
        "method": method,
        "seeds": len(args.seeds),
        **per_task,
        "overall": float(np.mean(overall)),
        "overall_std": float(np.std(overall)),
        "per_seed_overall": overall,
        "seconds": seconds,
        "hyperparameters": {key: config[key] for key in REPORTED_KEYS if key in config},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", type=common.csv_list(), default=["hiql", "hiqc"])
    parser.add_argument("--env", default="pointmaze-medium-navigate-v0")
    parser.add_argument("--episodes", type=int, default=300, help="training episodes to generate")
    parser.add_argument("--episode-steps", dest="episode_steps", type=int, default=1000)
    parser.add_argument("--seeds", type=common.csv_list(int), default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--batch-size", dest="batch_size", type=int, default=256)
    parser.add_argument("--hidden-dims", dest="hidden_dims", type=common.csv_list(int), default=[64, 64])
    parser.add_argument("--eval-episodes", dest="eval_episodes", type=int, default=10, help="per task")
    parser.add_argument("--data-dir", dest="data_dir", type=Path, default=Path("~/.cache/hiqc/bench-data").expanduser())
    parser.add_argument("--out", default=None, help="JSON path (default bench/results/learning_pointmaze.json)")
    args = parser.parse_args()

    arrays = load_arrays(args.env, dataset(args.env, args.episodes, args.episode_steps, args.data_dir))
    rows = []
    with tempfile.TemporaryDirectory(prefix="learning-pointmaze-") as run_dir:
        for method in args.methods:
            rows.append(run_method(method, args, arrays, Path(run_dir)))
            print(f"{method}: overall {rows[-1]['overall']:.3f} ({rows[-1]['seconds']:.0f} s)", flush=True)

    columns = [
        ("method", "method", ""),
        *[(t, t, ".2f") for t in TASKS],
        ("overall", "overall", ".3f"),
        ("overall_std", "std", ".3f"),
        ("seeds", "seeds", ""),
        ("seconds", "seconds", ".0f"),
    ]
    print(
        f"\n{args.env}, {args.episodes} generated episodes x {args.episode_steps} steps; {args.steps} steps, "
        f"batch {args.batch_size}, hidden {args.hidden_dims}, {args.eval_episodes} episodes per task per seed\n"
    )
    common.print_table(rows, columns)
    payload = {
        "setup": {
            "env": args.env,
            "episodes": args.episodes,
            "episode_steps": args.episode_steps,
            "seeds": args.seeds,
            "steps": args.steps,
            "batch_size": args.batch_size,
            "hidden_dims": args.hidden_dims,
            "eval_episodes_per_task": args.eval_episodes,
        },
        "results": rows,
    }
    path = common.write_results("learning_pointmaze", payload, args.out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
