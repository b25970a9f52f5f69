"""Sweeps run for real: the `hiqc sweep` command on a local Ray with its embedded MLflow server, and on
a two-node Ray cluster started here with token authentication (through its address, and as a Ray Job);
a trial worker and a sweep driver killed mid-run; a trial whose loss goes NaN.

Tiny networks, a tiny offline-generated pointmaze dataset, one evaluation episode per task. Every Ray
node and MLflow server started here is stopped by its process id, and the tests check that the
sweep command leaves none of its own behind.
"""

from __future__ import annotations

import html
import json
import os
import re
import secrets
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

from bench.local_cluster import BIN, RayNode, base_env, free_port, trial_worker_pid, wait_until
from dashboards.names import env_name
from hiqc.schema import (
    EVAL_OVERALL_METRIC,
    FAILURE_TAG,
    OVERALL_RESULT,
    RUN_KEY_TAG,
    SEED_TAG,
    STEPS_PER_SECOND_METRIC,
    TASK_IDS,
    VARIANT_TAG,
    axis_tag,
    eval_metric,
    task_result,
    train_metric,
)
from orchestration.driver import CHECKPOINTS_KEPT
from orchestration.sweep import load_spec

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
POINTMAZE = "pointmaze-medium-navigate-v0"
TINY_OVERRIDES = {"hidden_dims": [32, 32], "batch_size": 64}
TINY_TRAINING = {"steps": 1000, "log_every": 250, "eval_every": 1000, "eval_episodes": 1, "checkpoint_every": 500}
# Long enough (an evaluation every 1000 steps) for a test to kill a process between two checkpoints.
KILLABLE_TRAINING = {"steps": 5000, "log_every": 250, "eval_every": 1000, "eval_episodes": 1, "checkpoint_every": 1000}
SWEEP_TIMEOUT_S = 400
# One token for every test cluster of the session: Ray keeps the first token a process loads, so an
# in-process client of a later cluster with another token would be refused.
CLUSTER_TOKEN = secrets.token_hex(32)


def write_spec(directory: Path, name: str, **fields) -> Path:
    spec = {
        "name": name,
        "methods": ["gcbc"],
        "seeds": [0],
        "overrides": TINY_OVERRIDES,
        "training": TINY_TRAINING,
        "storage": str(directory / "sweeps"),
        **fields,
    }
    path = directory / f"{name}.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def hiqc(*args: str, env: dict, timeout: float = SWEEP_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "hiqc"), *args], env=env, capture_output=True, text=True, timeout=timeout)


def processes_mentioning(text: str) -> list[int]:
    """Live processes (other than this one) whose command line contains `text`."""
    import psutil

    found = []
    for process in psutil.process_iter(["pid", "cmdline"]):
        if process.info["pid"] != os.getpid() and text in " ".join(process.info["cmdline"] or []):
            found.append(process.info["pid"])
    return found


def runs_of(tracking_uri: str, experiment: str) -> list:
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri)
    found = client.get_experiment_by_name(experiment)
    return client.search_runs([found.experiment_id]) if found else []


def steps(tracking_uri: str, run_id: str, metric: str) -> list[int]:
    from mlflow import MlflowClient

    return [point.step for point in MlflowClient(tracking_uri).get_metric_history(run_id, metric)]


def assert_every_run_finished_once(tracking_uri: str, spec_path: Path) -> dict:
    """Exactly one FINISHED MLflow run per run of the sweep, each with every step logged once; returns them by
    run key."""
    sweep = load_spec(spec_path)
    runs = runs_of(tracking_uri, sweep.experiment)
    by_key = {run.data.tags[RUN_KEY_TAG]: run for run in runs}
    assert len(runs) == len(by_key) == len(sweep.runs) and set(by_key) == {run_spec.key for run_spec in sweep.runs}
    for run_spec in sweep.runs:
        every, evals, total = run_spec.config["log_every"], run_spec.config["eval_every"], run_spec.config["steps"]
        run = by_key[run_spec.key]
        assert run.info.status == "FINISHED", (run_spec.name, run.info.status, run.data.tags.get(FAILURE_TAG))
        assert steps(tracking_uri, run.info.run_id, train_metric("total_loss")) == list(range(every, total + 1, every))
        assert steps(tracking_uri, run.info.run_id, STEPS_PER_SECOND_METRIC) == list(range(every, total + 1, every))
        for task in (*map(task_result, TASK_IDS), OVERALL_RESULT):
            assert steps(tracking_uri, run.info.run_id, eval_metric(task)) == list(range(evals, total + 1, evals))
    return by_key


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> Path:
    from hiqc.data.generate import generate

    directory = tmp_path_factory.mktemp("sweep-data")
    generate(POINTMAZE, directory, num_episodes=20, episode_steps=200, seed=0, workers=2, progress=False)
    return directory


def two_node_cluster(tmp_path_factory):
    """A head and a worker node on this machine, 1 CPU each, with token authentication."""
    logs = tmp_path_factory.mktemp("ray-logs")
    token = CLUSTER_TOKEN
    env = base_env(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token)
    gcs_port, dashboard_port = free_port(), free_port()
    head = RayNode(
        ["--head", f"--port={gcs_port}", "--dashboard-host=127.0.0.1", f"--dashboard-port={dashboard_port}"],
        env,
        logs / "head.log",
    )
    try:
        # Its own temp dir too: nodes sharing one would unpack a job's working directory over each other.
        worker = RayNode([f"--address=127.0.0.1:{gcs_port}"], env, logs / "worker.log")
    except BaseException:
        head.stop()
        raise
    try:
        yield {
            "gcs": f"127.0.0.1:{gcs_port}",
            "dashboard": f"http://127.0.0.1:{dashboard_port}",
            "env": env,
            "token": token,
        }
    finally:
        worker.stop()
        head.stop()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """One two-node cluster for the tests that share it (tests/conftest.py keeps them on one worker)."""
    yield from two_node_cluster(tmp_path_factory)


@pytest.fixture(scope="module")
def cluster_of_its_own(tmp_path_factory):
    """A two-node cluster for the longest cluster test alone, so that it runs beside those sharing
    `cluster` rather than after them."""
    yield from two_node_cluster(tmp_path_factory)


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """A real MLflow tracking server that the cluster tests pass as --tracking-uri."""
    from orchestration.embedded_tracking import MlflowServer

    server = MlflowServer(tmp_path_factory.mktemp("mlflow"))
    server.start()
    try:
        server.wait_until_ready()
        yield server.url
    finally:
        server.stop()


@pytest.fixture
def token_in_env(monkeypatch):
    """This test process talks to the test clusters (state API, Jobs API) with their token."""
    monkeypatch.setenv("RAY_AUTH_MODE", "token")
    monkeypatch.setenv("RAY_AUTH_TOKEN", CLUSTER_TOKEN)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """sweeps/smoke.yaml, reduced (two of its methods, one seed, a smaller dataset, tiny networks, fewer
    steps), run as the README runs it: a local Ray and the embedded MLflow server. Its trials checkpoint
    often enough for Tune to save its experiment state twice within seconds. Yields (spec path, sweep,
    its output)."""
    tmp_path = tmp_path_factory.mktemp("smoke")
    smoke = yaml.safe_load((REPO / "sweeps" / "smoke.yaml").read_text())
    # Two trials at a time on the local Ray's two CPUs: the method the report compares against, and HiQC.
    assert {"gcbc", "hiqc"} <= set(smoke["methods"])
    smoke.update(
        methods=["gcbc", "hiqc"],
        seeds=[0],
        overrides=TINY_OVERRIDES,
        training={**TINY_TRAINING, "checkpoint_every": TINY_TRAINING["log_every"]},
        storage=str(tmp_path / "sweeps"),
        environments=[{**smoke["environments"][0], "episodes": 20, "episode_steps": 200}],
    )
    spec_path = tmp_path / "smoke.yaml"
    spec_path.write_text(yaml.safe_dump(smoke, sort_keys=False))
    sweep = load_spec(spec_path)
    return spec_path, sweep, hiqc("sweep", "run", str(spec_path), env=base_env())


def test_smoke_sweep_end_to_end_on_local_ray(smoke):
    """The smoke sweep's runs, tags, params, artifacts and dataset inputs, its compact event log, and
    the local Ray and MLflow server gone afterwards."""
    # The tags, metrics and artifacts by their persisted names (docs/tracking.md), written out: a renamed
    # constant in hiqc/schema.py must not change what the stores hold.
    spec_path, sweep, result = smoke
    tmp_path = spec_path.parent
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    database = sweep.directory / "mlflow" / "mlflow.db"
    assert f"browse the results: mlflow server --backend-store-uri sqlite:///{database}" in result.stdout
    assert processes_mentioning(str(sweep.directory)) == []  # the MLflow server and Ray are gone

    store = f"sqlite:///{database}"
    by_key = assert_every_run_finished_once(store, spec_path)
    for run_spec in sweep.runs:
        run = by_key[run_spec.key]
        tags = run.data.tags
        assert run.info.run_name == run_spec.name == f"{run_spec.method}/{POINTMAZE}/s0"
        assert (tags["hiqc.sweep"], tags["hiqc.method"], tags["hiqc.env"], tags["hiqc.seed"]) == (
            "smoke",
            run_spec.method,
            POINTMAZE,
            "0",
        )
        assert tags["hiqc.variant"] == "default" and json.loads(tags["hiqc.overrides"]) == run_spec.overrides
        assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?", tags["hiqc.git_commit"])
        assert set(json.loads(tags["hiqc.versions"])) == {
            "jax",
            "flax",
            "optax",
            "ogbench",
            "mujoco",
            "ray",
            "mlflow",
            "hiqc",
        }
        assert "hiqc.failure" not in tags
        assert run.data.params == {
            key: value if isinstance(value, str) else json.dumps(value) for key, value in run_spec.config.items()
        }
        artifacts = sweep.directory / "mlflow" / "artifacts" / run.info.experiment_id / run.info.run_id / "artifacts"
        assert json.loads((artifacts / "config.json").read_text()) == run_spec.config
        assert (artifacts / "spec.yaml").read_text() == spec_path.read_text()
        # The final evaluation's pictures, one per task, and the numbers they are drawn from.
        assert sorted(p.name for p in (artifacts / "episode_paths").iterdir()) == [
            "paths.npz",
            *(f"task{task}.png" for task in range(1, 6)),
        ]
        assert 0.0 <= run.data.metrics["eval/overall_success"] <= 1.0
        assert tags["mlflow.source.name"] == "orchestration/trainable.py" and tags["mlflow.source.type"] == "JOB"
        assert tags["mlflow.source.git.commit"] == tags["hiqc.git_commit"].removesuffix("-dirty")
        (dataset,) = [item.dataset for item in run.inputs.dataset_inputs]
        source = json.loads(dataset.source)
        assert (dataset.name, dataset.source_type, source["episodes"], source["episode_steps"], source["seed"]) == (
            POINTMAZE,
            "generated",
            20,
            200,
            0,
        )
        assert re.fullmatch(r"[0-9a-f]{16}", dataset.digest)
    from mlflow import MlflowClient

    experiment = MlflowClient(store).get_experiment_by_name("smoke")
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"
    # One line per trial event by default, none of Ray Tune's tables.
    for trial in sweep.trials:
        for event in ("started", "evaluated", "checkpointed", "finished"):
            assert re.search(rf"^\d\d:\d\d:\d\d {event} +{re.escape(trial.name)}", result.stdout, re.MULTILINE), (
                event,
                result.stdout[-3000:],
            )
    # Nor Tune's three-line warning that its experiment state is saved often (the event log's settings).
    for ray_output in (
        "Trial status",
        "Configuration for experiment",
        "Checkpoint successfully created",
        "Experiment state snapshotting",
    ):
        assert ray_output not in result.stdout + result.stderr, ray_output

    status = hiqc("sweep", "status", "smoke", "--storage", str(tmp_path / "sweeps"), env=base_env())
    assert status.returncode == 0 and f"sweep smoke: {len(sweep.runs)} finished" in status.stdout, (
        status.stdout + status.stderr
    )
    again = hiqc("sweep", "run", str(spec_path), env=base_env())
    assert again.returncode == 2 and "already ran" in again.stderr and "hiqc sweep resume smoke" in again.stderr


def test_report_finds_the_sweep_by_name_and_sets_it_beside_the_paper(smoke, tmp_path, capsys):
    """`hiqc report NAME` after the sweep (its server stopped: read from the SQLite file), spec included;
    the smoke sweep's task is not in the paper, which the report says instead of failing."""
    spec_path, sweep, result = smoke
    assert result.returncode == 0
    out = tmp_path / "report"
    report = hiqc(
        "report",
        "smoke",
        "--storage",
        str(sweep.directory.parent),
        "--against",
        "paper",
        "--out",
        str(out),
        env=base_env(),
    )
    assert report.returncode == 0, report.stdout + report.stderr
    page = (out / "report.html").read_text()
    assert html.escape(spec_path.read_text()) in page and "could not be read" not in page
    for label in ("GCBC", "HiQC"):  # seed 0's pictures of each method, task by task
        for task in range(1, 6):
            assert f'alt="{label}, {env_name(POINTMAZE)}, task {task}"' in page, label
    assert "No pictures for" not in page
    assert f"The paper has no results on {POINTMAZE}: not compared." in (out / "table.md").read_text()
    compare = hiqc(
        "compare", "smoke", "--storage", str(sweep.directory.parent), "--methods", "hiqc,gcbc", env=base_env()
    )
    assert compare.returncode == 0 and "HiQC - GCBC" in compare.stdout, compare.stdout + compare.stderr
    from hiqc.cli import main

    assert main(["report", "no-such-sweep", "--storage", str(sweep.directory.parent)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no sweep named 'no-such-sweep'" in err
    assert main(["report", "smoke", "--storage", str(sweep.directory.parent), "--against", "arxiv"]) == 2
    assert "invalid choice: 'arxiv'" in capsys.readouterr().err and not (REPO / "reports" / "smoke").exists()


def test_mlflow_ui_opens_the_sweep_on_its_training_runs(smoke, tmp_path):
    """The MLflow UI, as a user opens it on the sweep's results, shows the training runs (not its GenAI
    page) with their dataset."""
    from mlflow import MlflowClient

    from dashboards.browser import CHROMIUM, open_in_chromium
    from orchestration.embedded_tracking import MlflowServer
    from orchestration.tracking import experiment_page

    if not CHROMIUM.is_file():
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    _, sweep, result = smoke
    assert result.returncode == 0
    server = MlflowServer(sweep.directory / "mlflow")
    server.start()
    try:
        server.wait_until_ready()
        experiment = MlflowClient(server.url).get_experiment_by_name("smoke")
        screenshot = tmp_path / "mlflow.png"
        run_name = sweep.runs[0].name
        # The page the sweep's last line says to open, on this server's port.
        page = re.search(r"then open (\S+)\)", result.stdout).group(1).replace("127.0.0.1:5000", server.url[7:])
        assert page == experiment_page(server.url, experiment.experiment_id)
        check = open_in_chromium(page, screenshot, wait_for_text=run_name)
    finally:
        server.stop()
    assert all(run_spec.name in check.page_text for run_spec in sweep.runs)
    assert f"{POINTMAZE} (" in check.page_text and "orchestration/trainable.py" in check.page_text  # Dataset, Source
    assert "Send your first trace" not in check.page_text
    assert screenshot.stat().st_size > 10_000


def test_embedded_ray_refuses_a_client_without_its_token_and_impossible_resources(tmp_path):
    """The local Ray a sweep starts has token authentication on (its ports listen on every interface); a
    trial asking for more CPUs than the node has is one line naming the resource."""
    starter = (
        "import sys\n"
        "from orchestration import cluster\n"
        "from hiqc.errors import HiqcError\n"
        "with cluster.ray_connection(None) as where:\n"
        "    try:\n"
        "        cluster.check_trial_fits(1000, 0)\n"
        "    except HiqcError as err:\n"
        "        print('refused:', err, flush=True)\n"
        "    print(where, flush=True)\n"
        "    sys.stdin.read()\n"
    )
    embedded = subprocess.Popen(
        [sys.executable, "-c", starter],
        env=base_env(),
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "ray.log").open("w"),
        text=True,
    )
    try:
        refused = embedded.stdout.readline()
        where = embedded.stdout.readline()
        assert refused.startswith("refused: resources.cpu: a trial asks for 1000 CPUs and no node"), (
            tmp_path / "ray.log"
        ).read_text()[-3000:]
        gcs = re.search(r"a local Ray instance at (\S+)", where).group(1)
        client = f"import ray\nray.init(address={gcs!r})\n"
        # A client that sends no token (its own auth mode off), and one that sends another token.
        for extra in (
            {"RAY_AUTH_MODE": "disabled"},
            {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)},
        ):
            refused = subprocess.run(
                [sys.executable, "-c", client],
                env=base_env(HOME=str(tmp_path), **extra),
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert refused.returncode != 0 and "uthenticat" in refused.stderr, (extra, refused.stderr[-3000:])
    finally:
        embedded.stdin.close()
        embedded.wait(120)


def test_two_node_cluster_runs_a_sweep_and_a_diverged_trial_is_not_retried(
    tmp_path, dataset_dir, cluster, mlflow_server
):
    source = {"id": POINTMAZE, "source": "directory", "directory": str(dataset_dir)}
    # lr 1e30 makes the loss non-finite within the first log interval.
    # Evaluation as a GPU trial's "auto" runs it: env worker processes, in a thread beside training.
    spec_path = write_spec(
        tmp_path,
        "two-node",
        environments=[source],
        grid={"lr": [0.0003, 1.0e30]},
        max_failures=2,
        resources={"cpu": 1, "eval_workers": 1, "eval_in_background": True},
    )
    sweep = load_spec(spec_path)
    # Credentials in the tracking URI (this server ignores them) must never be printed, logged or stored.
    password = secrets.token_hex(8)
    with_credentials = mlflow_server.replace("http://", f"http://alice:{password}@")
    result = hiqc(
        "sweep",
        "run",
        str(spec_path),
        "--address",
        cluster["gcs"],
        "--tracking-uri",
        with_credentials,
        env=cluster["env"],
    )
    output = result.stdout + result.stderr
    assert result.returncode == 1, output[-6000:]  # not every run finished
    assert f"running on Ray cluster at {cluster['gcs']}" in output
    assert cluster["token"] not in output and password not in output and "MLflow: http://***@127.0.0.1:" in output
    for path in sweep.directory.rglob("*"):
        assert not path.is_file() or password.encode() not in path.read_bytes(), path
    assert json.loads((sweep.directory / "sweep.json").read_text())["tracking_uri"] == mlflow_server

    runs = {run.data.tags[RUN_KEY_TAG]: run for run in runs_of(mlflow_server, "two-node")}
    assert len(runs) == 2
    for run in runs.values():
        assert not any(password in value for value in [*run.data.params.values(), *run.data.tags.values()])
    good, diverged = sorted(sweep.runs, key=lambda run_spec: run_spec.config["lr"])
    assert runs[good.key].info.status == "FINISHED"
    assert steps(mlflow_server, runs[good.key].info.run_id, EVAL_OVERALL_METRIC) == [1000]
    assert runs[diverged.key].info.status == "FAILED" and runs[diverged.key].data.tags[VARIANT_TAG] == "lr=1e+30"
    assert runs[diverged.key].data.tags[axis_tag("lr")] == "1e+30"
    assert runs[diverged.key].data.tags[FAILURE_TAG].startswith("diverged: loss became non-finite at step 250")
    # One attempt only: a retry would have printed its own line (or Ray's "[repeated ...]" count).
    lines = [line for line in output.splitlines() if f"({diverged.key}) diverged" in line]
    assert len(lines) == 1 and "repeated" not in lines[0], lines
    assert steps(mlflow_server, runs[diverged.key].info.run_id, STEPS_PER_SECOND_METRIC) == []

    # A client without the cluster's token is refused, with one line and nothing started.
    no_token = base_env(RAY_AUTH_MODE="token", HOME=str(tmp_path))  # no RAY_AUTH_TOKEN, no ~/.ray/auth_token
    other = write_spec(tmp_path, "refused", environments=[source])
    refused = hiqc(
        "sweep", "run", str(other), "--address", cluster["gcs"], "--tracking-uri", mlflow_server, env=no_token
    )
    # (Ray logs its connection attempt on stderr before the error line.)
    assert refused.returncode == 2 and refused.stderr.count("hiqc: error:") == 1, refused.stderr
    error = refused.stderr.splitlines()[-1]
    assert error.startswith("hiqc: error: cannot connect to the Ray cluster") and "Token authentication" in error
    refused = hiqc("sweep", "submit", str(other), "--address", cluster["dashboard"], env=no_token)
    assert refused.returncode == 2 and "cannot reach the Ray dashboard" in refused.stderr, refused.stderr
    wrong = hiqc(
        "sweep",
        "submit",
        str(other),
        "--address",
        cluster["dashboard"],
        env={**no_token, "RAY_AUTH_TOKEN": secrets.token_hex(32)},
    )
    assert wrong.returncode == 2 and "Invalid authentication token" in wrong.stderr, wrong.stderr
    assert runs_of(mlflow_server, "refused") == []


def test_submitted_sweep_runs_as_a_ray_job(tmp_path, dataset_dir, cluster, mlflow_server, token_in_env):
    from ray.job_submission import JobStatus, JobSubmissionClient

    source = {"id": POINTMAZE, "source": "directory", "directory": str(dataset_dir)}
    spec_path = write_spec(tmp_path, "submitted", environments=[source])
    result = hiqc(
        "sweep",
        "submit",
        str(spec_path),
        "--address",
        cluster["dashboard"],
        "--tracking-uri",
        mlflow_server,
        env=cluster["env"],
    )
    assert result.returncode == 0, result.stderr[-4000:]
    job_id = result.stdout.splitlines()[0]
    client = JobSubmissionClient(cluster["dashboard"])
    final = {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED}
    status = wait_until(lambda: (s := client.get_job_status(job_id)) in final and s, SWEEP_TIMEOUT_S, f"job {job_id}")
    logs = client.get_job_logs(job_id)
    assert status == JobStatus.SUCCEEDED, logs[-6000:]
    assert cluster["token"] not in logs
    assert_every_run_finished_once(mlflow_server, spec_path)

    shown = hiqc(
        "sweep",
        "status",
        "submitted",
        "--storage",
        str(tmp_path / "sweeps"),
        "--tracking-uri",
        mlflow_server,
        env=cluster["env"],
    )
    assert f"job {job_id} at {cluster['dashboard']}: SUCCEEDED" in shown.stdout, shown.stdout + shown.stderr
    assert "sweep submitted: 1 finished" in shown.stdout


def eval_step_reached(tracking_uri: str, experiment: str, step: int, run_name: str) -> bool:
    """Whether the run has logged its evaluation at `step` or a later one."""
    return any(
        max(steps(tracking_uri, run.info.run_id, EVAL_OVERALL_METRIC), default=0) >= step
        for run in runs_of(tracking_uri, experiment)
        if run.info.run_name == run_name
    )


def scratch_dir(trial_key: str) -> Path:
    """Where a trial's worker keeps its run directory while it trains."""
    return Path(tempfile.gettempdir()) / "hiqc-trials" / trial_key


def checkpointed_steps(driver_log: Path, trial_name: str) -> list[int]:
    """The steps of the trial's checkpoints the driver registered (its event log), in order."""
    line = rf"^\S+ checkpointed +{re.escape(trial_name)}  step (\d+)$"
    return [int(step) for step in re.findall(line, driver_log.read_text(), re.MULTILINE)]


def resumed_steps(output: str, run_key: str) -> list[int]:
    """The steps a run said it resumed from, in order."""
    return [int(step) for step in re.findall(rf"\({run_key}\): resuming from its checkpoint at step (\d+)", output)]


def test_killed_trial_and_killed_driver_each_continue_from_their_checkpoints(
    tmp_path, dataset_dir, cluster_of_its_own, token_in_env
):
    """Two trials of two seeds each, one at a time: a short one, then a long one. The long trial's worker
    is killed; with no retries (max_failures 0) it fails, and `hiqc sweep rerun-failed` resumes both its
    seeds from their checkpoints. That driver (with its embedded MLflow server) is killed in turn, and
    `hiqc sweep resume` finishes the trial from a later checkpoint. The short trial is left alone
    throughout: one MLflow run per seed, its own tags, every step logged once. (Tune's own retry of a
    killed worker, on another node, is in test_cluster.py.)"""
    cluster = cluster_of_its_own
    source = {"id": POINTMAZE, "source": "directory", "directory": str(dataset_dir)}
    spec_path = write_spec(
        tmp_path,
        "killed",
        environments=[source],
        seeds=[0, 1],
        seeds_per_trial=2,
        training=KILLABLE_TRAINING,
        grid={"steps": [1000, 6000]},
        max_concurrent_trials=1,
        max_failures=0,
    )
    sweep = load_spec(spec_path)
    short, long = sweep.trials
    assert [run_spec.config["steps"] for run_spec in (*short.runs, *long.runs)] == [1000, 1000, 6000, 6000]
    validated = hiqc("sweep", "validate", str(spec_path), env=base_env())
    assert "4 runs = 1 method x 1 environment x 2 grid points x 2 seeds, in 2 trials of 2 seeds" in validated.stdout
    storage = str(tmp_path / "sweeps")
    store = f"sqlite:///{sweep.directory / 'mlflow' / 'mlflow.db'}"

    def start_driver(*command: str, log: Path) -> tuple[subprocess.Popen, str]:
        """The driver, and the URL of its embedded MLflow server: while the sweep runs, its runs are read
        through it (the SQLite file's one writer)."""
        with log.open("w") as out:
            driver = subprocess.Popen(
                [str(BIN / "hiqc"), "sweep", *command, "--address", cluster["gcs"]],
                env=cluster["env"],
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        server = wait_until(
            lambda: re.search(r"^MLflow: (http://\S+)", log.read_text(), re.MULTILINE) or driver.poll() is not None,
            SWEEP_TIMEOUT_S,
            "the embedded MLflow server",
        )
        assert driver.poll() is None, log.read_text()[-6000:]
        return driver, server.group(1)

    def resumed_together(log: Path) -> list[int]:
        """The steps both seeds of the long trial resumed from (they resume at the same step)."""
        first, second = (resumed_steps(log.read_text(), run_spec.key) for run_spec in long.runs)
        assert first == second[: len(first)] or second == first[: len(second)], (first, second)
        return first if len(first) == len(second) else []

    def stop(driver: subprocess.Popen) -> None:
        if driver.poll() is None:
            driver.kill()
            driver.wait()

    # The long trial's worker killed after its second evaluation (Tune holds the checkpoint of step 1000).
    first_log = tmp_path / "run.log"
    driver, server = start_driver("run", str(spec_path), log=first_log)
    try:
        # One driver per sweep: a second one would run the same trials again at the same time.
        second_driver = hiqc(
            "sweep", "resume", "killed", "--storage", storage, "--address", cluster["gcs"], env=cluster["env"]
        )
        assert second_driver.returncode == 2, second_driver.stdout + second_driver.stderr
        assert f"is being run by another driver (pid {driver.pid})" in second_driver.stderr
        wait_until(lambda: eval_step_reached(server, "killed", 2000, long.runs[0].name), SWEEP_TIMEOUT_S, "step 2000")
        os.kill(wait_until(lambda: trial_worker_pid(cluster["dashboard"]), 60, "the trial's worker"), signal.SIGKILL)
        assert driver.wait(SWEEP_TIMEOUT_S) == 1, first_log.read_text()[-6000:]  # no retries
    finally:
        stop(driver)
    failed = {run.info.run_name: run for run in runs_of(store, "killed")}
    for run_spec in long.runs:
        assert failed[run_spec.name].info.status == "FAILED", failed[run_spec.name].info
        # Ray's first line and the worker's exit type, not its paragraph of possible causes.
        reason = failed[run_spec.name].data.tags[FAILURE_TAG]
        assert re.fullmatch(r"errored: [^()]{10,100} \(worker exit type SYSTEM_ERROR\)", reason), reason
    short_runs = {run_spec.name: failed[run_spec.name] for run_spec in short.runs}
    assert all(run.info.status == "FINISHED" for run in short_runs.values())
    short_histories = {
        name: steps(store, run.info.run_id, train_metric("total_loss")) for name, run in short_runs.items()
    }

    # rerun-failed resumes the long trial; its driver is killed once the trial has checkpointed
    # CHECKPOINTS_KEPT times more, after a `hiqc sweep status` that reads while the trial's worker is
    # stopped (so that its runs are running). Tune saves its experiment state at the end of the step
    # that registers a trial's CHECKPOINTS_KEPT-th checkpoint since the last save, if not earlier (it
    # also saves every 10 s or more), so the killed driver's state holds a checkpoint after the rerun's.
    rerun_log = tmp_path / "rerun.log"
    driver, _ = start_driver("rerun-failed", "killed", "--storage", storage, log=rerun_log)
    try:
        (rerun,) = wait_until(lambda: resumed_together(rerun_log), SWEEP_TIMEOUT_S, "the rerun")
        assert 1000 <= rerun < 6000
        checkpoint_every = KILLABLE_TRAINING["checkpoint_every"]
        wait_until(
            lambda: (
                max(checkpointed_steps(rerun_log, long.name), default=0) >= rerun + CHECKPOINTS_KEPT * checkpoint_every
            ),
            SWEEP_TIMEOUT_S,
            f"{CHECKPOINTS_KEPT} more checkpoints",
        )
        worker = wait_until(lambda: trial_worker_pid(cluster["dashboard"]), 60, "the rerun trial's worker")
        os.kill(worker, signal.SIGSTOP)
        try:
            live = hiqc("sweep", "status", "killed", "--storage", storage, env=cluster["env"])
        finally:
            os.kill(worker, signal.SIGCONT)
    finally:
        stop(driver)
    # The embedded server went with its driver.
    wait_until(
        lambda: not processes_mentioning(str(sweep.directory / "mlflow")), 60, "the embedded MLflow server to stop"
    )
    # While it ran: each seed's step of its total, its speed and ETA, and the sweep's projection.
    assert live.returncode == 0, live.stdout + live.stderr
    for run_spec in long.runs:
        line = next(line for line in live.stdout.splitlines() if run_spec.name in line)
        assert line.split()[0] == "running" and re.search(r" \d+/6000 +\d+ +\S+ +", line), live.stdout
    assert "sweep killed: 2 finished, 2 running, 0 pending, 0 failed; projected finish" in live.stdout, live.stdout
    shown = hiqc("sweep", "status", "killed", "--storage", storage, env=cluster["env"])
    for run_spec in long.runs:
        line = next(line for line in shown.stdout.splitlines() if run_spec.name in line)
        assert line.split()[:3] == ["interrupted", "(no", "driver)"], shown.stdout

    result = hiqc("sweep", "resume", "killed", "--storage", storage, "--address", cluster["gcs"], env=cluster["env"])
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-6000:]
    resumed = [resumed_steps(output, run_spec.key) for run_spec in long.runs]
    assert resumed[0] == resumed[1] and len(resumed[0]) == 1 and rerun < resumed[0][0] < 6000, resumed
    # No error from Tune's bookkeeping of the checkpoints the killed driver had deleted.
    assert "ERROR" not in output and "Traceback" not in output, output[-6000:]
    assert all(
        resumed_steps(first_log.read_text() + rerun_log.read_text() + output, run_spec.key) == []
        for run_spec in short.runs
    )
    by_key = assert_every_run_finished_once(store, spec_path)
    for run_spec in sweep.runs:
        run = by_key[run_spec.key]
        assert run.info.run_name == run_spec.name
        assert (run.data.tags[SEED_TAG], run.data.tags[RUN_KEY_TAG]) == (str(run_spec.seed), run_spec.key)
        assert FAILURE_TAG not in run.data.tags
    for run_spec in short.runs:
        run = by_key[run_spec.key]
        assert run.info.end_time == short_runs[run_spec.name].info.end_time
        assert steps(store, run.info.run_id, train_metric("total_loss")) == short_histories[run_spec.name]
    status = hiqc("sweep", "status", "killed", "--storage", storage, env=cluster["env"])
    assert status.returncode == 0 and "sweep killed: 4 finished" in status.stdout, status.stdout + status.stderr
    assert processes_mentioning(str(sweep.directory)) == []
    # The killed attempts' scratch went with the last attempt.
    assert not any(scratch_dir(trial.key).exists() for trial in sweep.trials)
