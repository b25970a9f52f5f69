"""The `hiqc` command.

The library's own subcommands are `train`, `config` and `data generate`. The layers above (`sweep`
from orchestration, `report`/`compare` from dashboards) plug in through the `hiqc.commands` entry-point
group, so this package never imports them. Bad input is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator
from importlib.metadata import entry_points

from hiqc.errors import HiqcError
from hiqc.schema import OVERALL_RESULT, STEPS_PER_SECOND_METRIC


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def cmd_config(args) -> int:
    from hiqc.registry import explain, parse_overrides, resolution, to_json

    resolved = resolution(args.method, args.env, parse_overrides(args.set))
    print(explain(resolved) if args.explain else to_json(resolved.config))
    return 0


def cmd_train(args) -> int:
    from hiqc.registry import parse_overrides, resolve
    from hiqc.train import train

    if args.require_gpu:
        from hiqc.devices import require_gpu

        require_gpu("--require-gpu")
    overrides = parse_overrides(args.set)
    for key in ("dataset_dir", "steps", "eval_every", "eval_episodes", "seed"):
        value = getattr(args, key)
        if value is not None:
            overrides[key] = value
    config = resolve(args.method, args.env, overrides)
    from hiqc.data import load_arrays

    arrays = load_arrays(config["env"], config["dataset_dir"])  # a missing dataset fails before any output
    out = args.out or f"runs/{config['method']}-{config['env']}-s{config['seed']}"
    with progress_bar(config["steps"]) as callbacks:
        results = train(config, out, callbacks=callbacks, progress=False, arrays=arrays)
    print(
        f"final success: overall {results.get(OVERALL_RESULT, float('nan')):.3f} "
        + " ".join(f"{k} {v:.2f}" for k, v in results.items() if k != OVERALL_RESULT)
    )
    print(f"checkpoint and metrics in {out}")
    return 0


@contextlib.contextmanager
def progress_bar(total: int) -> Iterator:
    """Training callbacks that drive a tqdm bar: steps done of `total`, ETA, the trainer's own steps/s
    and the last evaluation's success. The bar appears with the first logged interval, so a run refused
    before it trains prints its one error line and nothing else."""
    from tqdm import tqdm

    from hiqc.train import Callbacks

    postfix = {}
    bars = []

    def bar():
        if not bars:
            bars.append(tqdm(total=total, unit="step", dynamic_ncols=True))
        return bars[0]

    def on_metrics(step: int, metrics: dict) -> None:
        postfix["train"] = f"{metrics[STEPS_PER_SECOND_METRIC]:.0f} steps/s"
        bar().set_postfix(postfix, refresh=False)
        bar().update(step - bar().n)

    def on_eval(step: int, results: dict) -> None:
        postfix["eval"] = f"{results[OVERALL_RESULT]:.2f} at {step}"
        bar().set_postfix(postfix)

    try:
        yield Callbacks(on_metrics=on_metrics, on_eval=on_eval)
    finally:
        for opened in bars:
            opened.close()


def cmd_generate(args) -> int:
    from hiqc.data import DEFAULT_DATASET_DIR
    from hiqc.data.generate import generate

    train_path, val_path = generate(
        args.dataset_id,
        args.out or DEFAULT_DATASET_DIR,
        num_episodes=args.episodes,
        episode_steps=args.episode_steps,
        seed=args.seed,
        workers=args.workers,
    )
    print(f"wrote {train_path} and {val_path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hiqc", description="HiQC and baselines on OGBench: train, sweep, report.")
    sub = parser.add_subparsers(dest="command", required=True)

    config = sub.add_parser("config", help="print the fully resolved config of a method on a dataset as JSON")
    config.add_argument("--method", required=True)
    config.add_argument("--env", required=True, help="OGBench dataset id, e.g. pointmaze-large-navigate-v0")
    config.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    config.add_argument(
        "--explain", action="store_true", help="a table instead: each key's value, where it was set, and its meaning"
    )
    config.set_defaults(func=cmd_config)

    train = sub.add_parser("train", help="train one run, evaluating in the real environment")
    train.add_argument("--method", required=True)
    train.add_argument("--env", required=True, help="OGBench dataset id")
    train.add_argument("--dataset-dir", dest="dataset_dir", default=None)
    train.add_argument("--steps", type=positive_int)
    train.add_argument("--eval-every", dest="eval_every", type=positive_int)
    train.add_argument("--eval-episodes", dest="eval_episodes", type=positive_int, help="episodes per task")
    train.add_argument("--seed", type=int)
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    train.add_argument("--out", default=None, help="run directory (checkpoint, metrics.jsonl, config.json)")
    train.add_argument(
        "--require-gpu",
        dest="require_gpu",
        action="store_true",
        help="refuse to start unless JAX's default backend is a GPU (a CPU-only JAX would train on the CPU)",
    )
    train.set_defaults(func=cmd_train)

    data = sub.add_parser("data", help="datasets").add_subparsers(dest="data_command", required=True)
    gen = data.add_parser("generate", help="generate an OGBench dataset offline with the package's oracles")
    gen.add_argument("dataset_id")
    gen.add_argument(
        "--episodes", type=positive_int, default=None, help="training episodes (default: the published size)"
    )
    gen.add_argument("--episode-steps", dest="episode_steps", type=positive_int, default=None)
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--out", default=None, help="output directory (default ~/.ogbench/data)")
    gen.add_argument("--workers", type=positive_int, default=1)
    gen.set_defaults(func=cmd_generate)

    for plugin in entry_points(group="hiqc.commands"):
        plugin.load()(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse already printed a one-line usage error
        return int(exit_.code or 0)
    try:
        return int(args.func(args) or 0)
    except HiqcError as err:
        print(f"hiqc: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
