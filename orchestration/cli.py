"""`hiqc sweep ...`: validate, run, submit, inspect and continue sweeps.

Plugged into the `hiqc` command through the `hiqc.commands` entry point. Bad input (a malformed spec,
a wrong address) is one line on stderr and exit status 2, raised before Ray or MLflow is started.
"""

from __future__ import annotations

from hiqc.errors import fail
from orchestration.spec import DEFAULT_STORAGE, tracking_uri_problem
from orchestration.storage import storage_problem


def checked_tracking_uri(uri: str | None) -> str | None:
    if uri is not None:
        problem = tracking_uri_problem(uri)
        if problem:
            fail(f"--tracking-uri: {problem}")  # the URI itself is not repeated: it may hold credentials
    return uri


def checked_storage(storage: str) -> str:
    if (problem := storage_problem(storage)) is not None:
        fail(f"--storage: {problem}")
    return storage


def add_storage_option(parser) -> None:
    """`--storage`, where a command finds a sweep by its name (`hiqc sweep status`, `hiqc report`, ...)."""
    parser.add_argument(
        "--storage",
        default=DEFAULT_STORAGE,
        help=f"where the sweep's directory is, as the spec's `storage`: a directory or "
        f"s3://BUCKET/PREFIX (default {DEFAULT_STORAGE})",
    )


def cmd_validate(args) -> int:
    from orchestration.sweep import load_spec
    from orchestration.validate import print_trial_table

    print_trial_table(load_spec(args.spec))
    return 0


def cmd_run(args) -> int:
    from orchestration import cluster
    from orchestration.driver import run_sweep
    from orchestration.sweep import load_spec

    tracking_uri = checked_tracking_uri(args.tracking_uri)
    address = cluster.check_ray_address(args.address, "--address") if args.address else None
    mode = "extend" if args.extend else "run"
    return run_sweep(load_spec(args.spec), mode, address, tracking_uri, verbose=args.verbose)


def cmd_continue(args) -> int:
    from orchestration import cluster
    from orchestration.driver import run_sweep
    from orchestration.sweep_files import find_sweep

    tracking_uri = checked_tracking_uri(args.tracking_uri)
    address = cluster.check_ray_address(args.address, "--address") if args.address else None
    return run_sweep(find_sweep(args.name, checked_storage(args.storage)), args.mode, address, tracking_uri)


def cmd_submit(args) -> int:
    from orchestration import cluster
    from orchestration.job import submit_sweep
    from orchestration.sweep import load_spec

    tracking_uri = checked_tracking_uri(args.tracking_uri)
    address = cluster.check_dashboard_address(args.address)
    return submit_sweep(load_spec(args.spec), address, tracking_uri)


def cmd_plan(args) -> int:
    import json

    from orchestration.plan import plan as plan_of
    from orchestration.plan import print_plan
    from orchestration.sweep import load_spec

    tracking_uri = checked_tracking_uri(args.tracking_uri)
    storage = checked_storage(args.storage) if args.storage else None
    sweeps = [load_spec(path, storage) for path in args.specs]
    figures = plan_of(sweeps, tracking_uri, args.device or this_device())
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        print_plan(figures)
    return 0


def this_device() -> str:
    import jax

    return jax.devices()[0].device_kind


def cmd_status(args) -> int:
    from orchestration.status import show_status
    from orchestration.sweep_files import find_sweep

    return show_status(find_sweep(args.name, checked_storage(args.storage)), checked_tracking_uri(args.tracking_uri))


def add_subcommands(subparsers) -> None:
    sweep = subparsers.add_parser("sweep", help="YAML sweep specs run as Ray Tune trials, tracked in MLflow")
    commands = sweep.add_subparsers(dest="sweep_command", required=True)

    def tracking_option(parser):
        parser.add_argument(
            "--tracking-uri",
            dest="tracking_uri",
            default=None,
            help="an MLflow tracking server http(s)://HOST:PORT (default: the spec's, else a server "
            "started for the sweep over an SQLite file in its directory)",
        )

    def address_option(parser):
        parser.add_argument(
            "--address",
            default=None,
            help="an existing Ray cluster HOST:6379 (default: $RAY_ADDRESS, else a local Ray started for the sweep)",
        )

    validate = commands.add_parser("validate", help="check a spec and list its trials and runs, starting nothing")
    validate.add_argument("spec")
    validate.set_defaults(func=cmd_validate)

    run = commands.add_parser("run", help="run a sweep's trials with Ray Tune and track them in MLflow")
    run.add_argument("spec")
    address_option(run)
    tracking_option(run)
    run.add_argument(
        "--verbose",
        action="store_true",
        help="show Ray Tune's progress tables instead of one line per trial event (a resumed sweep "
        "keeps the choice it was run with)",
    )
    run.add_argument(
        "--extend",
        action="store_true",
        help="grow a sweep that ran under this name with its edited spec (more seeds, methods, environments "
        "or grid values): only runs of new identities train; runs it no longer lists leave its report",
    )
    run.set_defaults(func=cmd_run)

    plan = commands.add_parser(
        "plan",
        help="count the runs specs would train and reuse, and project their device-hours, starting nothing",
    )
    plan.add_argument("specs", nargs="+", metavar="SPEC", help="specs, as run one after another")
    plan.add_argument(
        "--storage", default=None, help="where the sweeps' directories are (default: each spec's own storage)"
    )
    tracking_option(plan)
    plan.add_argument(
        "--device",
        default=None,
        help="the device the trials train on, as JAX names it (`cpu`, `NVIDIA H100 80GB HBM3`; default: this "
        "machine's), whose measured steps/s project the hours",
    )
    plan.add_argument("--json", action="store_true", help="print the plan's figures as JSON")
    plan.set_defaults(func=cmd_plan)

    submit = commands.add_parser("submit", help="submit a sweep to a Ray cluster as a Ray Job and print the job id")
    submit.add_argument("spec")
    submit.add_argument("--address", required=True, help="the cluster's dashboard, http://HEAD:8265")
    tracking_option(submit)
    submit.set_defaults(func=cmd_submit)

    status = commands.add_parser("status", help="show a sweep's runs by state (and its job, if submitted)")
    status.add_argument("name")
    add_storage_option(status)
    tracking_option(status)
    status.set_defaults(func=cmd_status)

    for mode, help_text in (
        ("resume", "continue an interrupted sweep: only its unfinished trials run, from their last checkpoints"),
        ("rerun-failed", "continue a sweep and run its errored trials again, from their last checkpoints"),
    ):
        parser = commands.add_parser(mode, help=help_text)
        parser.add_argument("name")
        add_storage_option(parser)
        address_option(parser)
        tracking_option(parser)
        parser.set_defaults(func=cmd_continue, mode=mode)
