"""What identity-based reuse saves on the paper's four sweeps, from `hiqc sweep plan`'s own figures: the
runs asked for, the runs trained and the device-hours the reused runs would have taken, for a study
started from nothing (an empty storage), the sweeps run one after another.

    python -m bench.reuse [--device cpu] [--paper-steps-per-s 185]

Device-hours are the plan's: measured steps/s of each method at the paper's size on `--device`
(bench/results). The paper's GPUs are not among them, so the GPU-hours saved are also given at the
paper's own rate (`--paper-steps-per-s`, its ~1.5 h per 10^6-step run), from the plan's count of reused
runs and their steps.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bench import common

REPO = Path(__file__).resolve().parent.parent
PAPER_SWEEPS = ("paper_main", "ablation_flow", "sensitivity_chunk", "sensitivity_subgoal")
# The paper's rate: its implementation details give ~1.5 h per run of 10^6 steps (docs/performance.md,
# On a GPU).
PAPER_STEPS_PER_S = 185.0


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", help="the device whose measured steps/s project the hours")
    parser.add_argument("--paper-steps-per-s", type=float, default=PAPER_STEPS_PER_S)
    parser.add_argument("--out", default=None, help="JSON path (default bench/results/reuse.json)")
    args = parser.parse_args(argv)

    from orchestration.plan import plan
    from orchestration.sweep import load_spec

    with tempfile.TemporaryDirectory(prefix="hiqc-bench-reuse-") as empty:
        sweeps = [load_spec(REPO / "sweeps" / f"{name}.yaml", storage=empty) for name in PAPER_SWEEPS]
        figures = plan(sweeps, None, args.device)
    steps_by_sweep = {sweep.name: {run.config["steps"] for run in sweep.runs} for sweep in sweeps}
    rows = []
    for sweep_plan in [*figures["sweeps"], {"name": "total", **figures}]:
        (steps,) = (
            set.union(*steps_by_sweep.values()) if sweep_plan["name"] == "total" else steps_by_sweep[sweep_plan["name"]]
        )
        paper_hours = steps / args.paper_steps_per_s / 3600
        rows.append(
            {
                "sweep": sweep_plan["name"],
                "runs_asked": sweep_plan["runs_asked"],
                "runs_reused": sweep_plan["runs_reused"],
                "runs_to_train": sweep_plan["runs_to_train"],
                "device_hours": sweep_plan["device_hours"],
                "device_hours_saved": sweep_plan["device_hours_reused"],
                "paper_gpu_hours": sweep_plan["runs_to_train"] * paper_hours,
                "paper_gpu_hours_saved": sweep_plan["runs_reused"] * paper_hours,
            }
        )
    common.print_table(
        rows,
        [
            ("sweep", "sweep", ""),
            ("runs_asked", "asked", "d"),
            ("runs_reused", "reused", "d"),
            ("runs_to_train", "trained", "d"),
            ("device_hours", f"{args.device}-h", ",.0f"),
            ("device_hours_saved", f"{args.device}-h saved", ",.0f"),
            ("paper_gpu_hours", "GPU-h (paper rate)", ",.1f"),
            ("paper_gpu_hours_saved", "saved", ",.1f"),
        ],
    )
    path = common.write_results(
        "reuse",
        {
            "device": args.device,
            "paper_steps_per_s": args.paper_steps_per_s,
            "rows": rows,
            "unmeasured": figures["unmeasured"],
        },
        args.out,
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
