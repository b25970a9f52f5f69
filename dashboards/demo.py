"""A realistic synthetic sweep in an MLflow store, written exactly as docs/tracking.md specifies.

For trying the dashboards out before a real sweep exists, and for the README's example image::

    python -m dashboards.demo --tracking-uri sqlite:///demo/mlflow.db
    python -m dashboards.cli report --experiment hiqc-demo --tracking-uri sqlite:///demo/mlflow.db --out demo/report

The final success of each method on each task is drawn around the paper's main table
(dashboards/paper_main_results.csv), per seed and per evaluation task, in steps of 1/50 (50 episodes
per task). Learning curves approach it exponentially. The sweep also has HiQC with a Gaussian policy on every task (the
policy ablation), chunk-size and subgoal-steps grids on scene-play (the sensitivity study), one run still
running, one failed run and one run missing (never started).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import dataclass

import numpy as np

from dashboards.names import ENV_DISPLAY_NAMES, METHOD_DISPLAY_NAMES
from dashboards.paper import load_paper_table
from hiqc.schema import (
    CONFIG_ARTIFACT,
    EVAL_OVERALL_METRIC,
    EVAL_TASK_METRICS,
    FAILURE_TAG,
    PROGRESS_METRIC,
    SPEC_ARTIFACT,
    hiqc_tags,
    run_name,
    train_metric,
    variant_label,
)
from orchestration.store_reads import sqlite_database_path

EPISODES_PER_TASK = 50
GAUSSIAN_POLICY_FACTOR = 0.6  # the paper: the flow policy beats a Gaussian one on every task
SENSITIVITY_ENV = "scene-play-v0"
# Relative success at each grid value: rises to k = 5 then falls past 10; an interior optimum for c.
CHUNK_SIZE_PROFILE = {"1": 0.55, "5": 1.0, "10": 0.95, "25": 0.5}
SUBGOAL_STEPS_PROFILE = {"10": 0.7, "25": 1.0, "50": 0.85, "100": 0.45}
VERSIONS = {
    "jax": "0.7.2",
    "flax": "0.11.2",
    "optax": "0.2.6",
    "ogbench": "1.2.2",
    "mujoco": "3.3.7",
    "ray": "2.52.0",
    "mlflow": "3.18.0",
    "hiqc": "0.1.0",
}
GIT_COMMIT = "0123456789abcdef0123456789abcdef01234567"
METRICS_PER_BATCH = 1000  # MLflow's log_batch limit


@dataclass(frozen=True)
class DemoSweep:
    """What to write; the defaults are the paper's full study plus ablation and sensitivity runs."""

    experiment: str = "hiqc-demo"
    methods: tuple[str, ...] = tuple(METHOD_DISPLAY_NAMES)
    envs: tuple[str, ...] = tuple(ENV_DISPLAY_NAMES)
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    total_steps: int = 1_000_000
    eval_every: int = 100_000
    log_every: int = 50_000
    policy_ablation: bool = True
    sensitivity: bool = True
    rng_seed: int = 0
    # (method, env, seed) of the runs that are left running, failed, or never started.
    running: tuple[tuple[str, str, int], ...] = (("crl", "humanoidmaze-giant-navigate-v0", 3),)
    failed: tuple[tuple[str, str, int], ...] = (("gciql", "cube-triple-play-v0", 2),)
    missing: tuple[tuple[str, str, int], ...] = (("qc", "puzzle-4x6-play-v0", 3),)


def write_demo_sweep(tracking_uri: str, demo: DemoSweep = DemoSweep(), artifact_location: str | None = None) -> str:
    """Write the sweep's runs into a new experiment; returns its id."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    experiment_id = client.create_experiment(
        demo.experiment, artifact_location=artifact_location or _artifact_root(tracking_uri)
    )
    rng = np.random.default_rng(demo.rng_seed)
    spec = _spec_yaml(demo)
    for method in demo.methods:
        for env in demo.envs:
            for seed in demo.seeds:
                identity = (method, env, seed)
                if identity in demo.missing:
                    continue
                status = "RUNNING" if identity in demo.running else "FAILED" if identity in demo.failed else "FINISHED"
                _write_run(
                    client, experiment_id, demo, spec, rng, method, env, seed, {}, status, _paper_success(method, env)
                )
    if demo.policy_ablation and "hiqc" in demo.methods:
        for env in demo.envs:
            for seed in demo.seeds:
                _write_run(
                    client,
                    experiment_id,
                    demo,
                    spec,
                    rng,
                    "hiqc",
                    env,
                    seed,
                    {"policy": "gaussian"},
                    "FINISHED",
                    GAUSSIAN_POLICY_FACTOR * _paper_success("hiqc", env),
                )
    if demo.sensitivity and "hiqc" in demo.methods and SENSITIVITY_ENV in demo.envs:
        for key, profile in (("chunk_size", CHUNK_SIZE_PROFILE), ("subgoal_steps", SUBGOAL_STEPS_PROFILE)):
            for value, factor in profile.items():
                for seed in demo.seeds:
                    _write_run(
                        client,
                        experiment_id,
                        demo,
                        spec,
                        rng,
                        "hiqc",
                        SENSITIVITY_ENV,
                        seed,
                        {key: int(value)},
                        "FINISHED",
                        factor * _paper_success("hiqc", SENSITIVITY_ENV),
                        axis=(key, value),
                    )
    return experiment_id


def _paper_success(method: str, env: str) -> float:
    cell = load_paper_table().cells.get((env, method))
    return 0.3 if cell is None else cell.value


def _write_run(
    client,
    experiment_id: str,
    demo: DemoSweep,
    spec: str,
    rng: np.random.Generator,
    method: str,
    env: str,
    seed: int,
    overrides: dict,
    status: str,
    target: float,
    axis: tuple[str, str] | None = None,
) -> None:
    from mlflow.entities import Metric, Param

    overrides_json = json.dumps(overrides, sort_keys=True)
    variant = variant_label({key: str(value) for key, value in overrides.items()})
    run_key = hashlib.sha256(json.dumps([demo.experiment, method, env, seed, overrides_json]).encode()).hexdigest()
    tags = hiqc_tags(
        sweep=demo.experiment,
        method=method,
        env=env,
        seed=seed,
        key=run_key,
        variant=variant,
        overrides=overrides,
        axes=dict([axis] if axis is not None else []),
        git_commit=GIT_COMMIT,
        versions=VERSIONS,
    )
    if status == "FAILED":
        tags[FAILURE_TAG] = "loss became NaN at step 412000"
    run = client.create_run(experiment_id, tags=tags, run_name=run_name(method, env, [seed], variant))

    last_step = demo.total_steps if status == "FINISHED" else demo.total_steps * 2 // 5
    seed_level = float(np.clip(target + rng.normal(0, 0.03 + 0.1 * target * (1 - target)), 0, 1))
    task_levels = np.clip(seed_level + rng.normal(0, 0.05, size=len(EVAL_TASK_METRICS)), 0, 1)
    eval_steps = [1, *range(demo.eval_every, last_step + 1, demo.eval_every)]
    metrics = []
    for step in eval_steps:
        progress = 1 - np.exp(-step / (0.25 * demo.total_steps))
        rates = rng.binomial(EPISODES_PER_TASK, np.clip(task_levels * progress, 0, 1)) / EPISODES_PER_TASK
        metrics += [Metric(key, float(rate), 0, step) for key, rate in zip(EVAL_TASK_METRICS, rates)]
        metrics.append(Metric(EVAL_OVERALL_METRIC, float(np.mean(rates)), 0, step))
    for step in range(demo.log_every, last_step + 1, demo.log_every):
        loss = float(np.exp(-step / demo.total_steps) + rng.normal(0, 0.01))
        metrics.append(Metric(train_metric("value_loss"), loss, 0, step))
        metrics.append(Metric(PROGRESS_METRIC, float(rng.normal(900, 30)), 0, step))
    config = {
        "method": method,
        "env": env,
        "seed": seed,
        "steps": demo.total_steps,
        "eval_every": demo.eval_every,
        "eval_episodes": EPISODES_PER_TASK,
        **overrides,
    }
    client.log_batch(run.info.run_id, params=[Param(key, str(value)) for key, value in sorted(config.items())])
    for start in range(0, len(metrics), METRICS_PER_BATCH):
        client.log_batch(run.info.run_id, metrics=metrics[start : start + METRICS_PER_BATCH])
    client.log_text(run.info.run_id, json.dumps(config, indent=2, sort_keys=True), CONFIG_ARTIFACT)
    client.log_text(run.info.run_id, spec, SPEC_ARTIFACT)
    if status != "RUNNING":
        client.set_terminated(run.info.run_id, status=status)


def _spec_yaml(demo: DemoSweep) -> str:
    lines = [
        "# synthetic demo sweep written by dashboards.demo",
        f"name: {demo.experiment}",
        f"methods: [{', '.join(demo.methods)}]",
        f"envs: [{', '.join(demo.envs)}]",
        f"seeds: [{', '.join(map(str, demo.seeds))}]",
        f"steps: {demo.total_steps}",
        f"eval_every: {demo.eval_every}",
        f"eval_episodes: {EPISODES_PER_TASK}",
    ]
    if demo.policy_ablation:
        lines += ["variants:", "  - {method: hiqc, set: {policy: gaussian}}"]
    if demo.sensitivity:
        lines += [
            "grids:",
            f"  - {{method: hiqc, env: {SENSITIVITY_ENV}, axis: chunk_size, "
            f"values: [{', '.join(CHUNK_SIZE_PROFILE)}]}}",
            f"  - {{method: hiqc, env: {SENSITIVITY_ENV}, axis: subgoal_steps, "
            f"values: [{', '.join(SUBGOAL_STEPS_PROFILE)}]}}",
        ]
    return "\n".join(lines) + "\n"


def _artifact_root(tracking_uri: str) -> str | None:
    """Next to the database for sqlite stores (MLflow's default is ./mlruns under the working directory)."""
    database = sqlite_database_path(tracking_uri)
    return None if database is None else (database.resolve().parent / "artifacts").as_uri()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dashboards.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--tracking-uri", required=True, help="e.g. sqlite:///demo/mlflow.db (created if needed)")
    parser.add_argument("--experiment", default=DemoSweep.experiment)
    args = parser.parse_args(argv)
    database = sqlite_database_path(args.tracking_uri)
    if database is not None:
        database.parent.mkdir(parents=True, exist_ok=True)
    experiment_id = write_demo_sweep(args.tracking_uri, DemoSweep(experiment=args.experiment))
    print(f"wrote experiment {args.experiment!r} ({experiment_id}) to {args.tracking_uri}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
