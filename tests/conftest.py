"""Shared fixtures: a small pointmaze-medium-navigate dataset generated offline with the package's
scripted oracle (once per test session), tiny-network config overrides for learning tests, and JAX's
persistent compilation cache in every test process."""

from __future__ import annotations

import os
import tempfile

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The dashboards' results cache of stores read without a sweep: one per test process, never the user's.
os.environ.setdefault("HIQC_RESULTS_CACHE", tempfile.mkdtemp(prefix="hiqc-results-cache-"))

POINTMAZE = "pointmaze-medium-navigate-v0"
# Enough data for tiny networks to learn goal reaching in the medium maze in well under a minute.
POINTMAZE_EPISODES = 100
POINTMAZE_EPISODE_STEPS = 500

# Overrides that make any method small and fast; learning tests add their own `steps`.
TINY = {
    "hidden_dims": [64, 64],
    "batch_size": 256,
    "log_every": 500,
    "eval_every": 500,
    "checkpoint_every": 500,
    "eval_episodes": 4,
}


def small_config(method="hiql", **overrides):
    """A resolved config of `method` on the pointmaze dataset, as small as training and evaluating get:
    for tests of the training loop's bookkeeping (intervals, checkpoints, resumes), not of learning."""
    from hiqc.registry import resolve

    return resolve(
        method,
        POINTMAZE,
        {
            **TINY,
            "hidden_dims": [32, 32],
            "batch_size": 64,
            "log_every": 20,
            "eval_every": 40,
            "checkpoint_every": 20,
            "eval_episodes": 1,
            **overrides,
        },
    )


def untrained_and_trained(method, steps, overrides, arrays, out_dir):
    """(untrained, trained) overall success of one run of a learning test: `steps` gradient steps with
    TINY and `overrides`, evaluated at step 0 and at the end."""
    import json

    from hiqc.registry import resolve
    from hiqc.train import train

    every = {"log_every": steps, "eval_every": steps, "checkpoint_every": steps}
    config = resolve(method, POINTMAZE, {**TINY, **every, **overrides, "steps": steps, "eval_at_start": True})
    train(config, out_dir, arrays=arrays, progress=False)
    lines = [json.loads(line) for line in (out_dir / "metrics.jsonl").read_text().splitlines()]
    evals = {line["step"]: line["overall"] for line in lines if line["kind"] == "eval"}
    return evals[0], evals[steps]


@pytest.fixture(scope="session", autouse=True)
def compilation_cache():
    """Each test process compiles through JAX's persistent compilation cache from its first program on,
    as every `train` call turns it on: a later run of the suite loads what an earlier one compiled, the
    eager ops of the tests that never train included, whichever test a process happens to run first."""
    from hiqc.compilation_cache import enable_compilation_cache

    enable_compilation_cache()


@pytest.fixture(scope="session")
def pointmaze_dir(tmp_path_factory, worker_id):
    """A directory holding pointmaze-medium-navigate-v0.npz and -val.npz, generated offline once per test
    session: the pytest-xdist workers share pytest's temporary root, and the first one to take the lock
    writes it there."""
    import fcntl

    from hiqc.data.generate import generate

    root = tmp_path_factory.getbasetemp()
    directory = (root if worker_id == "master" else root.parent) / "ogbench-data"
    done = directory / "generated"
    with open(f"{directory}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.is_file():
            generate(
                POINTMAZE,
                directory,
                num_episodes=POINTMAZE_EPISODES,
                episode_steps=POINTMAZE_EPISODE_STEPS,
                seed=0,
                workers=2,
                progress=False,
            )
            done.touch()
    return directory


@pytest.fixture(scope="session")
def pointmaze_arrays(pointmaze_dir):
    """(train, val) host arrays of the generated pointmaze dataset."""
    from hiqc.data import load_arrays

    return load_arrays(POINTMAZE, pointmaze_dir)


# The suite runs on two pytest-xdist workers (scripts/test.sh): much of its time is spent waiting on
# subprocesses (Ray nodes, MLflow servers, sweeps), so a second worker fills it. Tests that share one of
# these module-scoped fixtures run on one worker, so that each is started once.
SHARED_FIXTURES = {
    "smoke": "smoke-sweep",
    "cluster": "ray-cluster",
    "mlflow_server": "ray-cluster",
    "isolated_cluster": "isolated-cluster",
    "services": "isolated-cluster",
    "services_starting": "isolated-cluster",
    "walked_to_goal": "episode-paths",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        groups = {SHARED_FIXTURES[name] for name in item.fixturenames if name in SHARED_FIXTURES}
        if groups:
            (group,) = groups  # a test that needs two of them would start one twice
            item.add_marker(pytest.mark.xdist_group(group))
