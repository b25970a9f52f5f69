"""The cost of a run's pictures (hiqc.episode_paths): what the final evaluation's paths add to a run's
evaluation time, on a maze, in one process that has not drawn before (matplotlib's import counted).

    python -m bench.episode_paths             # pointmaze-medium, the paper's 50 episodes per task
    python -m bench.episode_paths --envs antmaze-large-navigate-v0 --episodes 10

For each maze: one evaluation without paths and one with them (the same params and seed, so the same
episodes), alternated over rounds; then the cold layout build and the cold drawing of the five pictures.
The policy is the method's paper-size network, freshly initialized, so episodes run to the time limit:
the evaluation is as long as a run's ever is, and the pictures cost the same whatever the policy does.
Target: the pictures add under 2% to a run's evaluation time at the paper's schedule (it evaluates
steps / eval_every times and draws once); the share of the final evaluation alone is printed too.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time

from bench import common
from hiqc.compilation_cache import enable_compilation_cache
from hiqc.episode_paths import EPISODES_PER_TASK, maze_layout
from hiqc.evaluate import Evaluator
from hiqc.registry import resolve
from hiqc.train import init_state, make_agent

TARGET_SHARE = 0.02


def measure(method: str, dataset_id: str, episodes: int, rounds: int) -> dict:
    config = resolve(method, dataset_id, {"eval_episodes": episodes})
    agent = make_agent(config, *common.env_dims(dataset_id))
    params = init_state(agent, 0).params
    matplotlib_loaded = "matplotlib" in sys.modules
    with Evaluator(agent, dataset_id, episodes, seed=0) as evaluator:
        evaluator.evaluate(params)  # builds the envs and compiles every call size
        started = time.perf_counter()
        layout = maze_layout(dataset_id)
        layout_s = time.perf_counter() - started
        plain, traced = [], []
        for _ in range(rounds):
            started = time.perf_counter()
            results = evaluator.evaluate(params)
            plain.append(time.perf_counter() - started)
            started = time.perf_counter()
            evaluation = evaluator.evaluation(params, paths_per_task=EPISODES_PER_TASK)
            traced.append(time.perf_counter() - started)
            assert evaluation.results == results and layout is not None
    with tempfile.TemporaryDirectory() as directory:
        started = time.perf_counter()
        evaluation.paths.save(directory)
        draw_s = time.perf_counter() - started
    eval_s, traced_s = statistics.median(plain), statistics.median(traced)
    added_s = max(traced_s - eval_s, 0.0) + layout_s + draw_s
    evaluations = config["steps"] // config["eval_every"] + int(config["eval_at_start"])
    return {
        "env": dataset_id,
        "episodes": 5 * episodes,
        "env_steps": evaluator.env_steps // (rounds * 2 + 1),
        "eval_s": eval_s,
        "traced_eval_s": traced_s,
        "tracing_s": traced_s - eval_s,
        "layout_s": layout_s,
        "draw_s": draw_s,
        "matplotlib_loaded_before": matplotlib_loaded,
        "added_s": added_s,
        "evaluations_per_run": evaluations,
        "share_of_final_eval": added_s / eval_s,
        "share_of_run_evals": added_s / (evaluations * eval_s),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--method", default="gciql", help="whose policy acts (paper-size network)")
    parser.add_argument("--envs", type=common.csv_list(), default=["pointmaze-medium-navigate-v0"])
    parser.add_argument("--episodes", type=int, default=50, help="episodes per task (the paper: 50)")
    parser.add_argument("--rounds", type=int, default=2, help="evaluations of each kind, alternated")
    parser.add_argument("--out", default=None, help="JSON path (default bench/results/episode_paths.json)")
    args = parser.parse_args(argv)
    enable_compilation_cache()
    rows = []
    for dataset_id in args.envs:
        rows.append(measure(args.method, dataset_id, args.episodes, args.rounds))
        print(
            f"  {dataset_id}: {rows[-1]['added_s']:.2f} s added to a {rows[-1]['eval_s']:.1f} s evaluation", flush=True
        )
    for row in rows:
        row["final_pct"], row["run_pct"] = 100 * row["share_of_final_eval"], 100 * row["share_of_run_evals"]
    print()
    common.print_table(
        rows,
        [
            ("env", "env", ""),
            ("episodes", "episodes", ""),
            ("eval_s", "eval s", ".1f"),
            ("tracing_s", "tracing s", ".2f"),
            ("layout_s", "layout s", ".2f"),
            ("draw_s", "draw s", ".2f"),
            ("added_s", "added s", ".2f"),
            ("final_pct", "% of final eval", ".2f"),
            ("evaluations_per_run", "evals/run", ""),
            ("run_pct", "% of run's evals", ".2f"),
        ],
    )
    met = all(row["share_of_run_evals"] < TARGET_SHARE for row in rows)
    print(f"\npictures under {TARGET_SHARE:.0%} of a run's evaluation time: " + ("met" if met else "NOT met"))
    payload = {"method": args.method, "runs": rows, "targets": {"under_2pct_of_run_evaluation": met}}
    print(f"wrote {common.write_results('episode_paths', payload, args.out)}")


if __name__ == "__main__":
    main()
