"""Compile once: the first-call time of a second identical trial (a fresh process) against the first,
with JAX's persistent compilation cache on (`hiqc.compilation_cache.enable_compilation_cache`, which `train`
calls). Each trial is a fresh Python process that builds the agent and the device dataset and then
times the initialization of its train state (eager ops, each a small executable of its own) and the
first and second call of what a trial compiles: the fused update, the validation loss and the
evaluation policy. The first call's excess over the second is compilation (plus tracing, which the
cache cannot skip).

    python -m bench.compile_cache                                    # hiql and hiqc, small size
    python -m bench.compile_cache --methods gcbc,crl,gciql,hiql,qc,dqc,hgcbc,hgcbcac,hiqc --size paper
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time

from bench import common
from bench.train_throughput import SIZES


def timed(fn, *args):
    import jax

    started = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - started, out


def trial(method: str, size: str, steps: int, cache_dir: str, env: str, rows: int) -> dict:
    """One trial's compiled functions, first and second calls timed (runs in a fresh process)."""
    started = time.perf_counter()
    import jax
    import numpy as np

    from hiqc.compilation_cache import enable_compilation_cache
    from hiqc.data.dataset import to_device
    from hiqc.evaluate import Evaluator
    from hiqc.registry import resolve
    from hiqc.train import init_state, make_agent, make_update, make_validation_loss

    enable_compilation_cache(cache_dir)
    batch_size, hidden = SIZES[size]
    config = resolve(method, env, {"batch_size": batch_size, "hidden_dims": hidden})
    dims = common.env_dims(env)
    agent = make_agent(config, *dims)
    data = to_device(common.synthetic_arrays(rows, *dims), agent.start_horizon, agent.narrow_goal_rows)
    imported = time.perf_counter() - started

    update, validation = make_update(agent, steps), make_validation_loss(agent)
    evaluator = Evaluator(agent, env, 1)
    observations = np.zeros((8, dims[0]), np.float32)
    keys = evaluator.keys(jax.random.PRNGKey(0), np.arange(8), np.zeros(8, np.int32))
    init_s, state = timed(init_state, agent, 0)  # eager ops, one small executable each
    result = {"setup_s": imported, "init_s": init_s}
    for call in ("first", "second"):
        seconds, (state, metrics) = timed(update, state, data)
        result[f"update_{call}_s"] = seconds
        result[f"validation_{call}_s"], _ = timed(validation, state, data)
        result[f"policy_{call}_s"], _ = timed(evaluator.policy, state.params, observations, observations, keys)
        result[f"total_loss_{call}"] = float(metrics["total_loss"])
    result["first_s"] = sum(result[f"{part}_first_s"] for part in ("update", "validation", "policy"))
    result["second_s"] = sum(result[f"{part}_second_s"] for part in ("update", "validation", "policy"))
    return result


def run_trial_process(method, size, steps, cache_dir, env, rows) -> dict:
    command = [
        sys.executable,
        "-m",
        "bench.compile_cache",
        "--child",
        json.dumps([method, size, steps, cache_dir, env, rows]),
    ]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--methods", type=common.csv_list(), default=["hiql", "hiqc"])
    parser.add_argument("--size", default="small", choices=list(SIZES))
    parser.add_argument("--steps", type=int, default=10, help="gradient steps per fused call")
    parser.add_argument("--env", default="pointmaze-large-navigate-v0")
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--out", default=None)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(trial(*json.loads(args.child))))
        return

    rows = []
    for method in args.methods:
        with tempfile.TemporaryDirectory(prefix="hiqc-jax-cache-") as cache_dir:
            first = run_trial_process(method, args.size, args.steps, cache_dir, args.env, args.rows)
            second = run_trial_process(method, args.size, args.steps, cache_dir, args.env, args.rows)
        row = {
            "method": method,
            "size": args.size,
            "trial1_init_s": first["init_s"],
            "trial2_init_s": second["init_s"],
            "trial1_first_call_s": first["first_s"],
            "trial2_first_call_s": second["first_s"],
            "steady_call_s": (first["second_s"] + second["second_s"]) / 2,
            "compile_s_trial1": first["first_s"] - first["second_s"],
            "compile_s_trial2": second["first_s"] - second["second_s"],
            "same_losses": first["total_loss_first"] == second["total_loss_first"],
            "trials": [first, second],
        }
        row["compile_saved"] = 1 - row["compile_s_trial2"] / row["compile_s_trial1"]
        rows.append(row)
        print(
            f"  {method}: first call {first['first_s']:.1f} s in trial 1, {second['first_s']:.1f} s in trial 2",
            flush=True,
        )
    print()
    for row in rows:
        row["saved_pct"] = 100 * row["compile_saved"]
    common.print_table(
        rows,
        [
            ("method", "method", ""),
            ("size", "size", ""),
            ("trial1_init_s", "trial 1 init s", ".1f"),
            ("trial2_init_s", "trial 2 init s", ".1f"),
            ("trial1_first_call_s", "trial 1 first call s", ".1f"),
            ("trial2_first_call_s", "trial 2 first call s", ".1f"),
            ("steady_call_s", "steady call s", ".2f"),
            ("saved_pct", "compile saved %", ".0f"),
            ("same_losses", "same losses", ""),
        ],
    )
    path = common.write_results("compile_cache", {"steps_per_call": args.steps, "rows": rows}, args.out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
