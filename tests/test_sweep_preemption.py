"""A trial preempted for real: its worker SIGTERMed mid-interval on a local Ray (embedded MLflow). It
checkpoints where it stopped, Tune retries it from there without counting a failure, and its losses are
an uninterrupted run's, bit for bit."""

from __future__ import annotations

import re
import signal
import subprocess

import pytest
from test_sweep_run import BIN, SWEEP_TIMEOUT_S, hiqc, resumed_steps, runs_of, write_spec

from bench.local_cluster import base_env, wait_until
from hiqc.schema import FAILURE_TAG, PREEMPTIONS_TAG, train_metric

pytestmark = pytest.mark.slow

GENERATED = {"id": "pointmaze-medium-navigate-v0", "source": "generate", "episodes": 20, "episode_steps": 200}
# Slow enough on a CPU (networks of 256) for the SIGTERM to land between two checkpoints.
TRAINING = {"steps": 6000, "log_every": 250, "eval_every": 2000, "eval_episodes": 1, "checkpoint_every": 2000}
SIZE = {"hidden_dims": [256, 256], "batch_size": 256}


def losses(store: str, run_id: str) -> list[tuple[int, float]]:
    from mlflow import MlflowClient

    return sorted((m.step, m.value) for m in MlflowClient(store).get_metric_history(run_id, train_metric("total_loss")))


def trial_process(driver: subprocess.Popen):
    """The trial's worker: the Ray worker running a Tune trial under this test's driver. The driver
    starts its local Ray, so the worker is one of its descendants, whatever else runs on the machine."""
    import psutil

    for process in psutil.Process(driver.pid).children(recursive=True):
        try:
            if "ImplicitFunc" in " ".join(process.cmdline()):
                return process
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return None


def test_a_sigtermed_trial_checkpoints_and_retries_from_where_it_stopped(tmp_path):
    fields = dict(environments=[GENERATED], overrides=SIZE, training=TRAINING, max_failures=0, reuse="never")
    spec = write_spec(tmp_path, "preempted", **fields)
    log = tmp_path / "driver.log"
    with log.open("w") as out:
        driver = subprocess.Popen(
            [str(BIN / "hiqc"), "sweep", "run", str(spec)], env=base_env(), stdout=out, stderr=subprocess.STDOUT
        )
    try:
        server = wait_until(
            lambda: re.search(r"^MLflow: (http://\S+)", log.read_text(), re.MULTILINE) or driver.poll() is not None,
            SWEEP_TIMEOUT_S,
            "the embedded MLflow server",
        ).group(1)

        def past_the_first_checkpoint():
            runs = runs_of(server, "preempted")
            return runs and max((step for step, _ in losses(server, runs[0].info.run_id)), default=0) > 2000

        wait_until(past_the_first_checkpoint, SWEEP_TIMEOUT_S, "step 2250", interval=0.05)
        wait_until(lambda: trial_process(driver), 30, "the trial's worker").send_signal(signal.SIGTERM)
        assert driver.wait(SWEEP_TIMEOUT_S) == 0, log.read_text()[-6000:]  # max_failures 0: not a failure
    finally:
        if driver.poll() is None:
            driver.kill()
    output = log.read_text()
    store = f"sqlite:///{tmp_path / 'sweeps' / 'preempted' / 'mlflow' / 'mlflow.db'}"
    (run,) = runs_of(store, "preempted")
    (resumed,) = resumed_steps(output, run.data.tags["hiqc.run_key"])
    assert 2000 < resumed < 4000 and resumed % TRAINING["log_every"] == 0, output[-4000:]
    assert re.search(r"retried +\S+  after a preemption \(not counted as a failure\)", output), output[-4000:]
    assert not re.search(r"^\S+ failed ", output, re.MULTILINE)  # the event log's: no trial failed
    assert "Traceback" not in output, output[-4000:]
    assert run.info.status == "FINISHED" and FAILURE_TAG not in run.data.tags
    assert run.data.tags[PREEMPTIONS_TAG] == "1"
    status = hiqc("sweep", "status", "preempted", "--storage", str(tmp_path / "sweeps"), env=base_env())
    assert "preempted 1x" in status.stdout, status.stdout

    straight_spec = write_spec(tmp_path, "straight", **fields)
    straight = hiqc("sweep", "run", str(straight_spec), env=base_env())
    assert straight.returncode == 0, straight.stdout[-4000:] + straight.stderr[-4000:]
    straight_store = f"sqlite:///{tmp_path / 'sweeps' / 'straight' / 'mlflow' / 'mlflow.db'}"
    (uninterrupted,) = runs_of(straight_store, "straight")
    assert losses(store, run.info.run_id) == losses(straight_store, uninterrupted.info.run_id)
    assert [step for step, _ in losses(store, run.info.run_id)] == list(range(250, 6001, 250))
