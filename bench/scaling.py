"""How the cost of training grows: steps/s, FLOPs per step and memory of the fused update along four
axes (batch size, network width, dataset size, vmapped seeds), each from a base size, with the points
of an axis timed in interleaved rounds so that drift does not bend the curve. Memory is XLA's peak of
one fused call (dataset and train state included, donated buffers counted once) and the byte sizes of
the device dataset and the train state.

    python -m bench.scaling                                          # hiql, CPU-sized points
    python -m bench.scaling --method hiqc --batch 256,1024,4096 --width 256,512,1024 --rows 1e6,1e7 --steps 50
"""

from __future__ import annotations

import argparse

import jax

from bench import common
from hiqc.compilation_cache import enable_compilation_cache
from hiqc.data.dataset import to_device
from hiqc.registry import resolve
from hiqc.train import init_state, init_states, make_agent, make_update


def tree_bytes(tree) -> int:
    return sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree_util.tree_leaves(tree))


def build_point(method: str, env: str, dims, batch: int, width: int, depth: int, rows: int, seeds: int, steps: int):
    config = resolve(method, env, {"batch_size": batch, "hidden_dims": [width] * depth})
    agent = make_agent(config, *dims)
    data = to_device(common.synthetic_arrays(rows, *dims), agent.start_horizon, agent.narrow_goal_rows)
    state = init_states(agent, list(range(seeds))) if seeds > 1 else init_state(agent, 0)
    compiled = make_update(agent, steps, vmap_seeds=seeds > 1).lower(state, data).compile()
    # XLA counts a loop body once, so the fused call's FLOPs are one step's (for every seed).
    step_flops = common.flops(compiled) / seeds
    point = {
        "batch_size": batch,
        "width": width,
        "depth": depth,
        "dataset_rows": int(data.size),
        "seeds": seeds,
        "flops_per_step": step_flops,
        "dataset_bytes": tree_bytes(data),
        "state_bytes": tree_bytes(state),
        "peak_bytes": common.memory_bytes(compiled).get("peak"),
    }
    box = {"state": state}

    def run():
        box["state"], metrics = compiled(box["state"], data)
        jax.device_get(metrics)
        return steps * seeds

    run()
    return point, run


def measure_axis(axis: str, values: list, base: dict, args, dims) -> list[dict]:
    points, runs = [], {}
    for value in values:
        settings = {**base, axis: value}
        point, run = build_point(
            args.method,
            args.env,
            dims,
            settings["batch"],
            settings["width"],
            args.depth,
            settings["rows"],
            settings["seeds"],
            args.steps,
        )
        point["axis"] = axis
        points.append(point)
        runs[value] = run
    rates = common.interleaved_rates(runs, args.rounds)
    for point, value in zip(points, values):
        point["seed_steps_per_s"] = rates[value]
        point["steps_per_s"] = rates[value] / point["seeds"]
        point["achieved_flops_per_s"] = point["flops_per_step"] * rates[value]
    reference = points[values.index(base[axis])] if base[axis] in values else points[0]
    for point in points:
        point["relative_time_per_step"] = reference["seed_steps_per_s"] / point["seed_steps_per_s"]
        point["relative_flops"] = point["flops_per_step"] / reference["flops_per_step"]
    print(f"  {axis}: done", flush=True)
    return points


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--method", default="hiql")
    parser.add_argument("--env", default="pointmaze-large-navigate-v0")
    parser.add_argument(
        "--base",
        type=common.csv_list(int),
        default=[256, 256, 1_000_000],
        help="batch, width, dataset rows of the base point (seeds 1)",
    )
    parser.add_argument("--depth", type=int, default=2, help="hidden layers")
    parser.add_argument("--batch", type=common.csv_list(int), default=[64, 256, 1024])
    parser.add_argument("--width", type=common.csv_list(int), default=[128, 256, 512])
    parser.add_argument(
        "--rows", type=common.csv_list(lambda text: int(float(text))), default=[10_000, 1_000_000, 4_000_000]
    )
    parser.add_argument("--seeds", type=common.csv_list(int), default=[1, 2, 4, 8])
    parser.add_argument("--steps", type=int, default=5, help="gradient steps per timed call")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    enable_compilation_cache()  # reruns load compiled executables, as sweep trials do; steady calls are timed

    dims = common.env_dims(args.env)
    base = {"batch": args.base[0], "width": args.base[1], "rows": args.base[2], "seeds": 1}
    points = []
    for axis, values in (("batch", args.batch), ("width", args.width), ("rows", args.rows), ("seeds", args.seeds)):
        if values:
            points += measure_axis(axis, values, base, args, dims)

    print()
    for point in points:
        point["gflop"] = point["flops_per_step"] / 1e9
        point["value"] = {
            "batch": point["batch_size"],
            "width": point["width"],
            "rows": point["dataset_rows"],
            "seeds": point["seeds"],
        }[point["axis"]]
        point.update(
            peak_mib=common.mib(point["peak_bytes"]),
            dataset_mib=common.mib(point["dataset_bytes"]),
            state_mib=common.mib(point["state_bytes"]),
        )
    common.print_table(
        points,
        [
            ("axis", "axis", ""),
            ("value", "value", ""),
            ("seed_steps_per_s", "seed-steps/s", ".1f"),
            ("relative_time_per_step", "time/step (rel)", ".2f"),
            ("gflop", "GFLOP/step", ".3f"),
            ("relative_flops", "FLOPs (rel)", ".2f"),
            ("peak_mib", "peak MiB", ".0f"),
            ("dataset_mib", "dataset MiB", ".0f"),
            ("state_mib", "state MiB", ".1f"),
        ],
    )
    path = common.write_results(
        "scaling",
        {
            "method": args.method,
            "env": args.env,
            "base": base,
            "depth": args.depth,
            "steps_per_call": args.steps,
            "points": points,
            "process_peak": common.process_peak_bytes(),
        },
        args.out,
    )
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
