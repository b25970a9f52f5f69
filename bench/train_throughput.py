"""Training throughput of every method in the registry, two paths measured in the same run:

- fused: `hiqc.train.make_update`, many gradient steps per jitted call (lax.scan, donated state),
  batches sampled on the device inside the scan, metrics averaged on the device and fetched once;
- per call: the public reference implementations' loop, one jitted gradient step per call on a batch
  sampled with numpy on the host (bench/host_sampler.py) and transferred with the call.

At the paper's size (batch 1024, hidden 512x3) and a small size (batch 256, hidden 256x2), with FLOPs
per step from XLA's cost analysis, XLA's peak memory of the fused call, and the fused path's achieved
fraction of the dense float32 matmul rate timed in the same rounds. Then S vmapped seeds in one call
(`make_update(..., vmap_seeds=True)`, the path of `train_seeds`): seed-steps/s for each S.

    python -m bench.train_throughput                                  # all methods, CPU-sized defaults
    python -m bench.train_throughput --methods hiql,hiqc --sizes small --seeds 1,2,4,8
    python -m bench.train_throughput --paper-steps 200 --small-steps 1000 --rounds 5   # on a GPU

Targets (checked and recorded, not asserted): at the paper size the fused path reaches >= 85% of the
matmul rate on a CPU and is never slower than the per-call path; at the small size it is >= 1.5x the
per-call path.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import time

import jax
import numpy as np

from bench import common
from bench.host_sampler import host_dataset
from bench.host_sampler import sample_batch as host_sample_batch
from hiqc.compilation_cache import enable_compilation_cache
from hiqc.data.dataset import to_device
from hiqc.registry import METHODS, resolve
from hiqc.train import gradient_step, init_state, init_states, make_agent, make_update

SIZES = {"paper": (1024, [512, 512, 512]), "small": (256, [256, 256])}
TARGETS = {"paper_matmul_fraction": 0.85, "paper_speedup": 1.0, "small_speedup": 1.5}


def build_agent(method: str, size: str, env: str, dims: tuple[int, int]):
    batch_size, hidden = SIZES[size]
    return make_agent(resolve(method, env, {"batch_size": batch_size, "hidden_dims": hidden}), *dims)


def per_call_step(agent):
    """The reference's jitted train step: the batch comes in as an argument (no donation, as there)."""

    def step(state, batch):
        rng, _, key_loss = jax.random.split(state.rng, 3)
        return gradient_step(agent, state, batch, key_loss, rng)

    return jax.jit(step)


def timed_compile(lowered):
    started = time.perf_counter()
    return lowered.compile(), time.perf_counter() - started


def compile_paths(agent, data, steps: int) -> dict:
    """The fused update and the per-call step of one agent, compiled (run in a compile thread)."""
    host_data = host_dataset(data)
    example = host_sample_batch(np.random.default_rng(0), host_data, agent.sampler_config())
    fused, fused_s = timed_compile(make_update(agent, steps).lower(init_state(agent, 0), data))
    single, single_s = timed_compile(per_call_step(agent).lower(init_state(agent, 0), example))
    return {
        "fused": fused,
        "single": single,
        "host_data": host_data,
        "compile_s": {"fused": fused_s, "per_call": single_s},
    }


def compile_seeds(agent, data, steps: int, counts: list[int]) -> dict:
    """The update of S vmapped seeds for each S (S = 1: the unvmapped update, as `train_seeds` runs it)."""
    compiled = {}
    for count in counts:
        state = init_states(agent, list(range(count))) if count > 1 else init_state(agent, 0)
        compiled[count] = make_update(agent, steps, vmap_seeds=count > 1).lower(state, data).compile()
    return compiled


def measure_paths(method: str, size: str, agent, data, compiled: dict, steps: int, rounds: int, dot) -> dict:
    fused, single, host_data = compiled["fused"], compiled["single"], compiled["host_data"]
    sampler, rng = agent.sampler_config(), np.random.default_rng(0)
    states = {"fused": init_state(agent, 0), "per_call": init_state(agent, 0)}

    def run_fused():
        states["fused"], metrics = fused(states["fused"], data)
        jax.device_get(metrics)  # the train loop's one fetch per call
        return steps

    def run_per_call():
        state = states["per_call"]
        for _ in range(steps):
            state, _ = single(state, host_sample_batch(rng, host_data, sampler))
        states["per_call"] = jax.block_until_ready(state)
        return steps

    run_fused(), run_per_call()  # warm up: first-call allocations and caches
    rates = common.interleaved_rates({"fused": run_fused, "per_call": run_per_call, "matmul": dot}, rounds)
    step_flops = common.flops(single)
    memory = common.memory_bytes(fused)
    return {
        "method": method,
        "size": size,
        "batch_size": SIZES[size][0],
        "hidden_dims": SIZES[size][1],
        "fused_steps_per_call": steps,
        "fused_steps_per_s": rates["fused"],
        "per_call_steps_per_s": rates["per_call"],
        "speedup": rates["fused"] / rates["per_call"],
        "flops_per_step": step_flops,
        "achieved_flops_per_s": step_flops * rates["fused"],
        "matmul_flops_per_s": rates["matmul"],
        "matmul_fraction": step_flops * rates["fused"] / rates["matmul"],
        "peak_bytes": memory.get("peak"),
        "memory": memory,
        "compile_s": compiled["compile_s"],
    }


def measure_seeds(method: str, size: str, agent, data, compiled: dict, steps: int, rounds: int) -> list[dict]:
    counts = list(compiled)
    states = {count: init_states(agent, list(range(count))) if count > 1 else init_state(agent, 0) for count in counts}

    def runner(count):
        def run():
            states[count], metrics = compiled[count](states[count], data)
            jax.device_get(metrics)
            return steps * count

        return run

    paths = {count: runner(count) for count in counts}
    for run in paths.values():
        run()
    rates = common.interleaved_rates(paths, rounds)
    return [
        {
            "method": method,
            "size": size,
            "seeds": count,
            "seed_steps_per_s": rates[count],
            "steps_per_s_each": rates[count] / count,
            "scaling": rates[count] / rates[counts[0]],
            "peak_bytes": common.memory_bytes(compiled[count]).get("peak"),
        }
        for count in counts
    ]


def check_targets(row: dict) -> dict:
    if row["size"] == "paper":
        checks = {"never_slower_than_per_call": row["speedup"] >= TARGETS["paper_speedup"]}
        if jax.devices()[0].platform == "cpu":
            checks["matmul_fraction_at_least_85pct"] = row["matmul_fraction"] >= TARGETS["paper_matmul_fraction"]
        return checks
    return {"speedup_at_least_1.5x": row["speedup"] >= TARGETS["small_speedup"]}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--methods", type=common.csv_list(), default=list(METHODS), help="default: every registered method"
    )
    parser.add_argument("--sizes", type=common.csv_list(), default=list(SIZES), help="paper, small")
    parser.add_argument("--paper-steps", type=int, default=2, help="gradient steps per timed call at the paper size")
    parser.add_argument("--small-steps", type=int, default=50, help="gradient steps per timed call at the small size")
    parser.add_argument("--rounds", type=int, default=4, help="timed rounds per path (median reported)")
    parser.add_argument("--seeds", type=common.csv_list(int), default=[1, 2, 4, 8], help="vmapped seed counts")
    parser.add_argument(
        "--seed-methods",
        type=common.csv_list(),
        default=["gcbc", "hiql"],
        help="methods of the seed sweep ('' for none)",
    )
    parser.add_argument("--seed-size", default="small", choices=list(SIZES))
    parser.add_argument("--seed-steps", type=int, default=10, help="gradient steps per timed call of the seed sweep")
    parser.add_argument(
        "--env", default="pointmaze-large-navigate-v0", help="dataset id whose shapes and domain defaults are used"
    )
    parser.add_argument("--rows", type=int, default=1_000_000, help="rows of the synthetic dataset")
    parser.add_argument("--matmul-size", type=int, default=None)
    parser.add_argument(
        "--compile-threads", type=int, default=min(8, os.cpu_count() or 1), help="programs compiled at once"
    )
    parser.add_argument("--out", default=None, help="JSON path (default bench/results/train_throughput.json)")
    args = parser.parse_args(argv)
    enable_compilation_cache()  # reruns load compiled executables, as sweep trials do; steady calls are timed
    unknown = [m for m in args.methods + args.seed_methods if m not in METHODS]
    bad_sizes = [s for s in args.sizes if s not in SIZES]
    if unknown or bad_sizes:
        parser.error(
            f"unknown methods {unknown} or sizes {bad_sizes}; methods: {', '.join(METHODS)}; sizes: {', '.join(SIZES)}"
        )

    dims = common.env_dims(args.env)
    arrays = common.synthetic_arrays(args.rows, *dims)
    size = args.matmul_size or common.default_matmul_size()
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size))

    def dot():
        (a @ a).block_until_ready()
        return 2 * size**3

    # One device dataset per start-row rule; every method's programs compile at once in threads (XLA
    # compiles without the GIL), then the timing runs one path at a time.
    datasets: dict[tuple, object] = {}

    def dataset_for(agent):
        key = (agent.start_horizon, agent.narrow_goal_rows)
        if key not in datasets:
            datasets[key] = to_device(arrays, *key)
        return datasets[key]

    steps_of = {"paper": args.paper_steps, "small": args.small_steps}
    jobs = [("paths", method, size_name) for size_name in args.sizes for method in args.methods]
    jobs += [("seeds", method, args.seed_size) for method in args.seed_methods if args.seeds]
    agents = {(method, size_name): build_agent(method, size_name, args.env, dims) for _, method, size_name in jobs}
    for agent in agents.values():
        dataset_for(agent)

    def compile_job(job):
        kind, method, size_name = job
        agent = agents[method, size_name]
        if kind == "paths":
            return compile_paths(agent, dataset_for(agent), steps_of[size_name])
        return compile_seeds(agent, dataset_for(agent), args.seed_steps, args.seeds)

    started = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(args.compile_threads) as pool:
        compiled = dict(zip(jobs, pool.map(compile_job, jobs)))
    print(f"  compiled {len(jobs)} jobs in {time.perf_counter() - started:.0f} s", flush=True)

    rows, seed_rows = [], []
    for job in jobs:
        kind, method, size_name = job
        agent = agents[job[1:]]
        if kind == "seeds":
            seed_rows += measure_seeds(
                method, size_name, agent, dataset_for(agent), compiled[job], args.seed_steps, args.rounds
            )
            continue
        row = measure_paths(
            method, size_name, agent, dataset_for(agent), compiled[job], steps_of[size_name], args.rounds, dot
        )
        row["targets"] = check_targets(row)
        rows.append(row)
        print(
            f"  {method} {size_name}: fused {row['fused_steps_per_s']:.1f} steps/s, per call "
            f"{row['per_call_steps_per_s']:.1f} steps/s, {row['matmul_fraction']:.0%} of matmul",
            flush=True,
        )

    print()
    for row in rows:
        row["peak_mib"] = common.mib(row["peak_bytes"])
        row["gflop"] = row["flops_per_step"] / 1e9
        row["pct_matmul"] = 100 * row["matmul_fraction"]
        row["ok"] = "yes" if all(row["targets"].values()) else "NO"
    common.print_table(
        rows,
        [
            ("method", "method", ""),
            ("size", "size", ""),
            ("fused_steps_per_s", "fused steps/s", ".1f"),
            ("per_call_steps_per_s", "per-call steps/s", ".1f"),
            ("speedup", "speedup", ".2f"),
            ("gflop", "GFLOP/step", ".2f"),
            ("pct_matmul", "% matmul", ".0f"),
            ("peak_mib", "peak MiB", ".0f"),
            ("ok", "targets", ""),
        ],
    )
    if seed_rows:
        print()
        for row in seed_rows:
            row["peak_mib"] = common.mib(row["peak_bytes"])
        common.print_table(
            seed_rows,
            [
                ("method", "method", ""),
                ("size", "size", ""),
                ("seeds", "seeds", ""),
                ("seed_steps_per_s", "seed-steps/s", ".1f"),
                ("steps_per_s_each", "steps/s each", ".1f"),
                ("scaling", "vs 1 seed", ".2f"),
                ("peak_mib", "peak MiB", ".0f"),
            ],
        )
    path = common.write_results(
        "train_throughput",
        {
            "env": args.env,
            "dataset_rows": len(arrays["terminals"]),
            "obs_dim": dims[0],
            "action_dim": dims[1],
            "sizes": SIZES,
            "targets": TARGETS,
            "paths": rows,
            "seeds": seed_rows,
            "process_peak": common.process_peak_bytes(),
        },
        args.out,
    )
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
