"""`hiqc report` and `hiqc compare`.

:func:`add_subcommands` registers both on the `hiqc` command's subparsers (through the `hiqc.commands`
entry-point group); each parser's `func(args)` returns the exit status and raises HiqcError on bad
input, which the `hiqc` command prints as one line with exit status 2. `python -m dashboards.cli
report ...` runs the same commands on their own, with the same error handling.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from hiqc.errors import HiqcError, fail

PAPER = "paper"

if TYPE_CHECKING:  # imported only when a command runs (the aggregation pulls in scipy)
    from dashboards.aggregate import StepSelection
    from orchestration.embedded_tracking import EmbeddedTracking


def parse_step(text: str) -> "StepSelection":
    """`final`, `best` or a non-negative step number."""
    if text in ("final", "best"):
        return text
    if text.isdigit():
        return int(text)
    raise argparse.ArgumentTypeError(f"expected final, best or a step number, got {text!r}")


def add_subcommands(subparsers) -> None:
    """Register `report` and `compare` on an argparse subparsers object."""
    report = subparsers.add_parser(
        "report",
        help="tables, plots and an HTML report of a sweep from MLflow",
        description="Aggregate every run of a sweep into the paper's table (table.md/.csv/.tex), plots "
        "(PNG and SVG) and one self-contained report.html.",
    )
    _add_source_arguments(report)
    report.add_argument(
        "--out", type=Path, default=None, help="output directory (default: reports/<sweep name or experiment>)"
    )
    report.add_argument(
        "--against",
        choices=[PAPER],
        default=None,
        help="set the measured table beside the paper's main table (its values, the differences, "
        "CIs that do not overlap, a verdict per method)",
    )
    report.add_argument(
        "--export",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write the raw data there: scores.csv (every evaluation of every task of every run), "
        "runs.csv, and scores.npz (final scores per method, runs x tasks, as rliable takes them)",
    )
    report.add_argument(
        "--force", action="store_true", help="replace the --export directory if it exists and holds anything"
    )
    report.set_defaults(func=run_report)

    compare = subparsers.add_parser(
        "compare",
        help="two sweeps side by side (hiqc compare A B), or two methods of one sweep (--methods A,B)",
        description="With two sweep names A and B: pair their runs by method, environment, resolved config "
        "and seed, and print each cell's means and B - A with a 95% paired-bootstrap CI and a verdict. With "
        "--methods A,B (and at most one sweep name): print mean(A) - mean(B) per task and overall, with 95% "
        "bootstrap CIs.",
    )
    _add_source_arguments(compare, positional=False)
    compare.add_argument(
        "names", nargs="*", metavar="NAME", help="two sweeps (A B) to compare, or the one sweep of --methods"
    )
    compare.add_argument(
        "--methods", default=None, metavar="A,B", help="two registry method names (default variants), e.g. hiqc,hiql"
    )
    compare.add_argument(
        "--fail-on-drop",
        dest="fail_on_drop",
        type=float,
        default=None,
        metavar="PTS",
        help="A B only: exit 1 when a cell of B is below A by more than PTS percentage points, its CI excluding 0",
    )
    compare.add_argument("--out", type=Path, default=None, help="A B only: also write compare.md and compare.csv here")
    compare.set_defaults(func=run_compare)


def run_report(args: argparse.Namespace) -> int:
    from dashboards.report import generate_report
    from dashboards.tables import status_text

    if args.force and args.export is None:
        fail("--force replaces an --export directory; give --export DIR with it")
    experiment, tracking_uri, sweep, cache_dir, embedded = runs_source(args)
    out_dir = args.out or Path("reports") / _safe_name(args.name or experiment)
    report = generate_report(
        experiment,
        out_dir,
        tracking_uri=tracking_uri,
        step=args.step,
        sweep=sweep,
        against_paper=args.against == PAPER,
        cache_dir=cache_dir,
        export=args.export,
        force=args.force,
        embedded=embedded,
    )
    main_table, n_variants = report.main, len(report.table.columns) - len(report.main.columns)
    print(
        f"wrote {report.html_path} and the tables in {report.out_dir} ({len(main_table.envs)} tasks x "
        f"{len(main_table.columns)} methods"
        + (f", {n_variants} variants" if n_variants else "")
        + f"; figures: {', '.join(report.figures) or 'none'})"
    )
    print(status_text(report.table))
    if args.export is not None:
        print(f"wrote the raw data (scores.csv, runs.csv, scores.npz) to {args.export}")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    if args.methods is None:
        return run_sweep_comparison(args)
    if len(args.names) > 1 or args.fail_on_drop is not None or args.out is not None:
        fail(
            "--methods compares two methods of one sweep (at most one NAME, no --fail-on-drop or --out); "
            "to compare two sweeps, give their names without --methods: hiqc compare A B"
        )
    args.name = args.names[0] if args.names else None
    from dashboards.aggregate import Column, build_table
    from dashboards.compare import compare_columns, format_comparison
    from dashboards.fetch import load_runs

    methods = [name.strip() for name in args.methods.split(",")]
    if len(methods) != 2 or not all(methods) or methods[0] == methods[1]:
        fail(f"--methods takes two different method names separated by a comma, got {args.methods!r}")
    table = build_table(load_runs(*runs_source(args)), args.step)
    print(format_comparison(compare_columns(table, Column(methods[0]), Column(methods[1]))))
    return 0


def run_sweep_comparison(args: argparse.Namespace) -> int:
    """`hiqc compare A B`: exit 1 when --fail-on-drop finds a cell that dropped, else 0."""
    if len(args.names) != 2:
        fail(
            "give two sweep names to compare two sweeps (hiqc compare A B), or --methods A,B to compare two "
            "methods of one sweep"
        )
    if args.fail_on_drop is not None and not args.fail_on_drop >= 0:
        fail(f"--fail-on-drop: expected a non-negative number of percentage points, got {args.fail_on_drop:g}")
    if args.experiment is not None or args.sweep is not None:
        fail("--experiment and --sweep pick the runs of one sweep; hiqc compare A B finds each sweep by its name")
    first_name, second_name = args.names
    if first_name == second_name:
        fail(f"sweep {first_name!r} compared with itself: give two different sweeps")
    from dashboards.aggregate import build_table
    from dashboards.fetch import load_runs
    from dashboards.sweep_compare import compare_sweeps, drop_line, format_sweep_comparison, to_csv, to_markdown

    sides = []
    for name in (first_name, second_name):
        runs = load_runs(*runs_source(argparse.Namespace(**{**vars(args), "name": name})))
        sides.append((runs, build_table(runs, args.step)))
    comparison = compare_sweeps(first_name, sides[0], second_name, sides[1])
    print(format_sweep_comparison(comparison))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "compare.md").write_text(to_markdown(comparison), encoding="utf-8")
        (args.out / "compare.csv").write_text(to_csv(comparison), encoding="utf-8")
        print(f"wrote {args.out / 'compare.md'} and {args.out / 'compare.csv'}")
    if args.fail_on_drop is None:
        return 0
    dropped = [cell for cell in comparison.cells if cell.drops_below(args.fail_on_drop)]
    for cell in dropped:
        print(drop_line(cell, args.fail_on_drop))
    return 1 if dropped else 0


def runs_source(
    args: argparse.Namespace,
) -> tuple[str, str | None, str | None, Path | None, EmbeddedTracking | None]:
    """(experiment, tracking URI, sweep filter, results cache folder, embedded tracking) of the command, as
    `load_runs` takes them: the sweep NAME's, from its record under --storage (its tracking server, else
    its embedded tracking; the cache in its directory when that is on this machine), or --experiment's
    (the cache folder: None, for the default)."""
    if args.name is None:
        if args.experiment is None:
            fail(
                "give the sweep's NAME (found under --storage), or --experiment (with --tracking-uri) for runs "
                "tracked elsewhere"
            )
        return args.experiment, args.tracking_uri, args.sweep, None, None
    from orchestration.cli import checked_storage
    from orchestration.sweep_files import RESULTS_CACHE_DIR, answering_tracking_uri_of, embedded_tracking_of, find_sweep

    # The storage as given: a Path would turn s3://BUCKET/PREFIX into s3:/BUCKET/PREFIX.
    record = find_sweep(args.name, checked_storage(args.storage))
    uri = answering_tracking_uri_of(record, args.tracking_uri)
    embedded = None if uri else embedded_tracking_of(record)
    if uri is None and (embedded is None or not embedded.recorded()):
        fail(f"sweep {args.name!r} has recorded no run yet (nothing in {record.directory})")
    cache_dir = record.storage.local_directory(record.directory / RESULTS_CACHE_DIR)
    return args.experiment or record.experiment, uri, args.sweep or record.name, cache_dir, embedded


def _add_source_arguments(parser: argparse.ArgumentParser, positional: bool = True) -> None:
    from orchestration.cli import add_storage_option

    if positional:
        parser.add_argument(
            "name", nargs="?", default=None, help="the sweep's name: its runs are found from its record under --storage"
        )
    add_storage_option(parser)
    parser.add_argument(
        "--experiment",
        default=None,
        help="MLflow experiment (default: the sweep's); without NAME, the experiment to read",
    )
    parser.add_argument(
        "--tracking-uri",
        dest="tracking_uri",
        default=None,
        help="MLflow tracking URI (default: the sweep's; without NAME, MLFLOW_TRACKING_URI or MLflow's default)",
    )
    parser.add_argument(
        "--sweep", default=None, help="only runs tagged hiqc.sweep=SWEEP (for an experiment shared by several sweeps)"
    )
    parser.add_argument(
        "--step",
        type=parse_step,
        default="final",
        metavar="final|best|N",
        help="which evaluation of each run: the final one (default), the best one (optimistic), or the one at step N",
    )


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "experiment"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dashboards.cli", description=__doc__.splitlines()[0])
    add_subcommands(parser.add_subparsers(dest="command", required=True))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse printed the usage error
        return int(exit_.code or 0)
    try:
        return int(args.func(args))
    except HiqcError as err:
        print(f"hiqc {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
