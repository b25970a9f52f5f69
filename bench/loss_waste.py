"""FLOPs a method's loss spends twice: the same network evaluated again on the same inputs.

The loss is traced to a jaxpr and common subexpressions are looked for with `stop_gradient` seen
through (frozen parameters are the online ones under stop-gradient, so φ(s, g) with frozen and with
online parameters is one computation). XLA does not merge such pairs once the gradient is taken (one
copy sits inside the linearization), so every duplicate is executed. Counted are the matmul FLOPs of
the duplicated forward passes (their backward, when one copy has a gradient, is not duplicated).

    python -m bench.loss_waste                      # every registered method at the paper's size
    python -m bench.loss_waste --set low_value_goals=subgoal --methods hiqc
"""

from __future__ import annotations

import argparse
import math

import jax
from jax.extend import core as jcore

from bench import common
from hiqc.data.dataset import to_device
from hiqc.data.sampler import sample_batch
from hiqc.registry import METHODS, parse_overrides, resolve
from hiqc.train import init_state, make_agent


def dot_flops(eqn) -> int:
    (lhs_contracting, _), _ = eqn.params["dimension_numbers"]
    lhs = eqn.invars[0].aval.shape
    return 2 * math.prod(eqn.outvars[0].aval.shape) * math.prod(lhs[i] for i in lhs_contracting)


def sub_jaxprs(eqn):
    for value in eqn.params.values():
        if isinstance(value, jcore.ClosedJaxpr):
            yield value.jaxpr
        elif isinstance(value, jcore.Jaxpr):
            yield value


def matmul_flops(jaxpr) -> int:
    return sum(
        (dot_flops(e) if e.primitive.name == "dot_general" else 0) + sum(matmul_flops(j) for j in sub_jaxprs(e))
        for e in jaxpr.eqns
    )


def duplicated_flops(jaxpr) -> int:
    """Matmul FLOPs of equations that repeat an earlier one on the same (stop-gradient-stripped) inputs."""
    canonical: dict = {}

    def name(var):
        return ("literal", repr(var.val)) if isinstance(var, jcore.Literal) else canonical.get(var, var)

    seen, wasted = {}, 0
    for eqn in jaxpr.eqns:
        inputs = tuple(name(v) for v in eqn.invars)
        if eqn.primitive.name == "stop_gradient":
            canonical[eqn.outvars[0]] = inputs[0]
            continue
        params = tuple(
            sorted(
                (k, id(v) if isinstance(v, (jcore.ClosedJaxpr, jcore.Jaxpr)) else repr(v))
                for k, v in eqn.params.items()
            )
        )
        key = (eqn.primitive.name, inputs, params)
        if key in seen:
            for out, first in zip(eqn.outvars, seen[key].outvars):
                canonical[out] = name(first)
            wasted += (
                dot_flops(eqn) if eqn.primitive.name == "dot_general" else sum(matmul_flops(j) for j in sub_jaxprs(eqn))
            )
        else:
            seen[key] = eqn
    return wasted


def loss_waste(agent, data) -> dict:
    """{forward matmul FLOPs of the loss, of them duplicated, the duplicated fraction}."""
    state = init_state(agent, 0)
    batch = sample_batch(jax.random.PRNGKey(0), data, agent.sampler_config())
    jaxpr = jax.make_jaxpr(agent.loss)(state.params, state.target_params, batch, jax.random.PRNGKey(1)).jaxpr
    total, wasted = matmul_flops(jaxpr), duplicated_flops(jaxpr)
    return {
        "loss_forward_matmul_flops": total,
        "duplicated_flops": wasted,
        "duplicated_fraction": wasted / max(total, 1),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--methods", type=common.csv_list(), default=list(METHODS))
    parser.add_argument("--env", default="pointmaze-large-navigate-v0")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (all methods)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    dims = common.env_dims(args.env)
    arrays = common.synthetic_arrays(100_000, *dims)
    rows = []
    for method in args.methods:
        agent = make_agent(resolve(method, args.env, parse_overrides(args.set)), *dims)
        row = {"method": method, **loss_waste(agent, to_device(arrays, agent.start_horizon, agent.narrow_goal_rows))}
        row.update(
            gflop=row["loss_forward_matmul_flops"] / 1e9,
            dup_gflop=row["duplicated_flops"] / 1e9,
            dup_pct=100 * row["duplicated_fraction"],
        )
        rows.append(row)
    common.print_table(
        rows,
        [
            ("method", "method", ""),
            ("gflop", "loss fwd matmul GFLOP", ".2f"),
            ("dup_gflop", "duplicated GFLOP", ".2f"),
            ("dup_pct", "duplicated %", ".1f"),
        ],
    )
    path = common.write_results("loss_waste", {"env": args.env, "overrides": args.set, "methods": rows}, args.out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
