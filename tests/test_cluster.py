"""A sweep on a real multi-node cluster without a shared disk, on this machine: a Ray head node, and a
worker node whose `ray start` runs in its own mount namespace, where empty tmpfs mounts cover
everything of this test's files, the OGBench cache and hiqc's caches. The sweep's storage is an
S3-compatible object store (moto's server), its tracking server MLflow on a throwaway PostgreSQL
server, both on loopback ports. Also: the same cluster refuses a local storage path, the cluster
configs pass Ray's validation, and the bad input of storage URIs and of `hiqc tracking serve`.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
from pathlib import Path

import pytest
import yaml
from test_sweep_run import (
    CLUSTER_TOKEN,
    POINTMAZE,
    SWEEP_TIMEOUT_S,
    TINY_OVERRIDES,
    hiqc,
    resumed_steps,
    runs_of,
    steps,
)

from bench.local_cluster import (
    BIN,
    IsolatedCluster,
    ObjectStore,
    Postgres,
    TrackingServer,
    backend_runs,
    base_env,
    free_port,
    isolation_problem,
    postgres_bin,
    trial_worker_pid,
    wait_until,
)
from hiqc.schema import (
    ATTEMPTS_TAG,
    EVAL_OVERALL_METRIC,
    FAILURE_TAG,
    RUN_KEY_TAG,
    STEPS_PER_SECOND_METRIC,
    train_metric,
)
from orchestration.sweep import parse_spec

REPO = Path(__file__).resolve().parent.parent
STITCH = "pointmaze-medium-stitch-v0"
ISOLATED = "isolated_node"
KILLABLE = {"steps": 3000, "log_every": 250, "eval_every": 1000, "eval_episodes": 1, "checkpoint_every": 1000}


def spec_text(name: str, **fields) -> str:
    spec = {
        "name": name,
        "methods": ["gcbc"],
        "seeds": [0],
        "overrides": TINY_OVERRIDES,
        "training": KILLABLE,
        **fields,
    }
    return yaml.safe_dump(spec, sort_keys=False)


@pytest.fixture(scope="module")
def services_starting(tmp_path_factory):
    """The object store and MLflow on PostgreSQL, its artifacts in the object store; the MLflow server
    may still be starting (its database migrations take a while)."""
    if postgres_bin() is None:
        pytest.skip(
            "PostgreSQL's binaries (Debian's postgresql package) are not installed; scripts/setup.sh installs them"
        )
    logs = tmp_path_factory.mktemp("service-logs")
    store = ObjectStore(logs / "moto.log")
    postgres = None
    try:
        postgres = Postgres()
        server = TrackingServer(
            postgres, f"s3://{store.bucket}/mlflow-artifacts", base_env(**store.env), logs / "mlflow.log"
        )
    except BaseException:
        if postgres:
            postgres.stop()
        store.stop()
        raise
    try:
        yield {"store": store, "postgres": postgres, "tracking": server}
    finally:
        server.stop()
        postgres.stop()
        store.stop()


@pytest.fixture(scope="module")
def services(services_starting):
    services_starting["tracking"].wait_until_ready()
    return services_starting


@pytest.fixture(scope="module")
def isolated_cluster(tmp_path_factory, services_starting):
    """A head node, and a worker node (1 CPU, a declared GPU, the custom resource ISOLATED) that sees
    none of the test's files: tmpfs covers pytest's whole temporary root and the home caches there."""
    if (problem := isolation_problem()) is not None:
        pytest.skip(problem)
    cluster = IsolatedCluster(
        services_starting["store"].env,
        CLUSTER_TOKEN,
        tmp_path_factory.mktemp("isolated-ray-logs"),
        hidden=[tmp_path_factory.getbasetemp()],
        isolated=ISOLATED,
    )
    # The driver's scratch (a generated dataset before its upload) is hidden from the worker too.
    driver_tmp = tmp_path_factory.mktemp("driver-tmp")
    try:
        yield {
            "gcs": cluster.gcs,
            "dashboard": cluster.dashboard,
            "token": cluster.token,
            "env": {**cluster.env, "TMPDIR": str(driver_tmp)},
            "hidden": tmp_path_factory.getbasetemp(),
        }
    finally:
        cluster.stop()


@pytest.fixture(scope="module")
def head_only_stitch(tmp_path_factory) -> Path:
    """A small stitch dataset in a directory the isolated worker does not see."""
    from hiqc.data.generate import generate

    directory = tmp_path_factory.mktemp("head-only-stitch")
    generate(STITCH, directory, num_episodes=10, episode_steps=200, seed=0, workers=1, progress=False)
    return directory


def trained_past(tracking_uri: str, run_name: str, step: int) -> bool:
    runs = [run for run in runs_of(tracking_uri, "isolated") if run.info.run_name == run_name]
    return bool(runs) and max(steps(tracking_uri, runs[0].info.run_id, STEPS_PER_SECOND_METRIC), default=0) > step


def test_sweep_on_a_cluster_without_a_shared_disk(tmp_path, isolated_cluster, services, head_only_stitch, monkeypatch):
    """Trials on the isolated worker fetch the generated dataset from the object store and checkpoint to
    it; one trial's process is SIGKILLed after its first checkpoint and is retried from the store; a
    trial whose dataset directory its node lacks fails with the reason while the other goes on."""
    from orchestration.datasets import node_cache_for

    store, tracking, postgres = services["store"], services["tracking"], services["postgres"]
    # This process reads the trials' workers through the cluster's state API, with its token.
    monkeypatch.setenv("RAY_AUTH_MODE", "token")
    monkeypatch.setenv("RAY_AUTH_TOKEN", isolated_cluster["token"])
    storage = f"s3://{store.bucket}/sweeps"
    text = spec_text(
        "isolated",
        storage=storage,
        max_failures=1,
        mlflow={"tracking_uri": tracking.url},
        environments=[
            {"id": POINTMAZE, "source": "generate", "episodes": 20, "episode_steps": 200},
            {"id": STITCH, "source": "directory", "directory": str(head_only_stitch)},
        ],
        # Evaluating beside the training, as a GPU trial does by default.
        resources={"cpu": 1, "eval_in_background": True, "custom": {ISOLATED: 1}},
    )
    spec_path = tmp_path / "isolated.yaml"
    spec_path.write_text(text)
    fetched, missing = parse_spec(text, "isolated").runs
    env = isolated_cluster["env"]
    log = tmp_path / "driver.log"
    with log.open("w") as out:
        driver = subprocess.Popen(
            [str(BIN / "hiqc"), "sweep", "run", str(spec_path), "--address", isolated_cluster["gcs"]],
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        # The trial's worker, found before the moment to kill it comes.
        wait_until(
            lambda: trained_past(tracking.url, fetched.name, 0) or driver.poll() is not None,
            SWEEP_TIMEOUT_S,
            "the trial's first steps",
        )
        worker = wait_until(lambda: trial_worker_pid(isolated_cluster["dashboard"]), 60, "the trial's worker")
        # The driver's event for the checkpoint of step 1000 means it is in the object store (the trial
        # uploads it before Tune hears of it). Metrics past step 1000 do not: the trial reports a checkpoint
        # once its metrics are stored, and may still be uploading it when later metrics are.
        checkpointed = re.compile(rf"checkpointed {re.escape(fetched.name)}\S*  step 1000$", re.M)
        wait_until(
            lambda: checkpointed.search(log.read_text()) or driver.poll() is not None,
            SWEEP_TIMEOUT_S,
            "the checkpoint of step 1000",
        )
        assert driver.poll() is None, log.read_text()[-6000:]
        os.kill(worker, signal.SIGKILL)
        assert driver.wait(SWEEP_TIMEOUT_S) == 1, log.read_text()[-6000:]  # the stitch trial failed
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
    output = log.read_text()
    assert f"running on Ray cluster at {isolated_cluster['gcs']}" in output
    (resumed, *_) = resumed_steps(output, fetched.key)
    assert 1000 <= resumed < KILLABLE["steps"]

    runs = {run.data.tags[RUN_KEY_TAG]: run for run in runs_of(tracking.url, "isolated")}
    assert set(runs) == {fetched.key, missing.key}
    assert {key: len(ids) for key, ids in backend_runs(postgres, "isolated", RUN_KEY_TAG).items()} == {
        fetched.key: 1,
        missing.key: 1,
    }
    good = runs[fetched.key]
    assert good.info.status == "FINISHED", good.data.tags
    for metric, every in (
        (train_metric("total_loss"), 250),
        (STEPS_PER_SECOND_METRIC, 250),
        (EVAL_OVERALL_METRIC, 1000),
    ):
        assert steps(tracking.url, good.info.run_id, metric) == list(range(every, KILLABLE["steps"] + 1, every)), metric
    failure = runs[missing.key].data.tags[FAILURE_TAG]
    assert runs[missing.key].info.status == "FAILED"
    assert failure.startswith("errored: HiqcError: dataset file") and str(head_only_stitch) in failure, failure

    # Everything of the sweep is in the object store, nothing on the driver's disk or its node cache.
    keys = store.keys(f"{store.bucket}/sweeps/isolated")
    prefix = f"{store.bucket}/sweeps/isolated"
    generated = f"{prefix}/data/{POINTMAZE}-20x200-seed0"
    assert {
        f"{prefix}/spec.yaml",
        f"{prefix}/sweep.json",
        f"{generated}/checksums.json",
        f"{generated}/{POINTMAZE}.npz",
        f"{generated}/{POINTMAZE}-val.npz",
    } <= set(keys)
    assert any(key.startswith(f"{prefix}/tune/") and "/checkpoint_" in key for key in keys), keys
    assert not node_cache_for(parse_spec(text, "isolated").data_directory / f"{POINTMAZE}-20x200-seed0").exists()
    secrets_held = (postgres.password, store.env["AWS_SECRET_ACCESS_KEY"], isolated_cluster["token"])
    assert not any(secret in output or secret in tracking.log.read_text() for secret in secrets_held)
    for run in runs.values():
        assert not any(
            secret in value for secret in secrets_held for value in [*run.data.params.values(), *run.data.tags.values()]
        )

    # From any machine that reaches the store: the sweep's state, and a resume that reruns nothing.
    status = hiqc("sweep", "status", "isolated", "--storage", storage, env=env)
    assert status.returncode == 0 and "sweep isolated: 1 finished, 0 running, 0 pending, 1 failed" in status.stdout, (
        status.stdout + status.stderr
    )
    resumed_run = hiqc(
        "sweep", "resume", "isolated", "--storage", storage, "--address", isolated_cluster["gcs"], env=env
    )
    assert resumed_run.returncode == 1 and "resuming from its checkpoint" not in resumed_run.stdout + resumed_run.stderr
    assert steps(tracking.url, good.info.run_id, train_metric("total_loss")) == list(
        range(250, KILLABLE["steps"] + 1, 250)
    )

    report = hiqc(
        "report", "--experiment", "isolated", "--tracking-uri", tracking.url, "--out", str(tmp_path / "report"), env=env
    )
    assert report.returncode == 0, report.stdout + report.stderr
    assert "Runs: 2 expected; 1 used, 1 failed." in report.stdout, report.stdout
    assert (tmp_path / "report" / "report.html").is_file()
    # By the sweep's name from the store, as `hiqc sweep status` finds it: its record names the server.
    by_name = hiqc("report", "isolated", "--storage", storage, "--out", str(tmp_path / "by-name"), env=env)
    assert by_name.returncode == 0, by_name.stdout + by_name.stderr
    assert "Runs: 2 expected; 1 used, 1 failed." in by_name.stdout, by_name.stdout
    assert (tmp_path / "by-name" / "report.html").is_file()
    # The sweep has one method: comparing it with another one reads its runs, then says what it has.
    compare = hiqc("compare", "isolated", "--storage", storage, "--methods", "gcbc,hiql", env=env)
    assert compare.returncode == 2 and compare.stderr == (
        "hiqc: error: method 'hiql' has no default runs in this sweep (methods: gcbc)\n"
    ), compare.stdout + compare.stderr


def test_a_gpu_trial_where_jax_sees_no_gpu_fails_at_once_without_a_retry(
    tmp_path, isolated_cluster, services, head_only_stitch
):
    """The worker node advertises a GPU (`ray start --num-gpus 1`) that JAX in its trials does not see (a
    CPU-only JAX, as on a node without JAX's CUDA wheels): a trial with a fraction of it fails before it
    trains, with one reason (the node, JAX's version and backend, what to install) and no retry."""
    import jax

    tracking = services["tracking"]
    text = spec_text(
        "no-gpu",
        storage=f"s3://{services['store'].bucket}/sweeps",
        max_failures=2,
        mlflow={"tracking_uri": tracking.url},
        environments=[{"id": STITCH, "source": "directory", "directory": str(head_only_stitch)}],
        resources={"cpu": 1, "gpu": 0.25, "custom": {ISOLATED: 1}},
    )
    spec_path = tmp_path / "no-gpu.yaml"
    spec_path.write_text(text)
    (run_spec,) = parse_spec(text, "no-gpu").runs
    result = hiqc("sweep", "run", str(spec_path), "--address", isolated_cluster["gcs"], env=isolated_cluster["env"])
    output = result.stdout + result.stderr
    assert result.returncode == 1, output[-6000:]
    # The memory share of a 0.25 GPU trial, set (and printed) by the trial's process before the check.
    assert f"trial {run_spec.name}: XLA_PYTHON_CLIENT_MEM_FRACTION=0.225" in output
    assert " retried " not in output and re.search(
        rf"failed +{re.escape(run_spec.name)}\S*  after 1 failure$", output, re.M
    ), output[-6000:]
    (run,) = runs_of(tracking.url, "no-gpu")
    failure = run.data.tags[FAILURE_TAG]
    assert run.info.status == "FAILED" and run.data.tags[ATTEMPTS_TAG] == "1", run.data.tags
    node = rf"on node \S+ \([0-9a-f]{{8}}, host {re.escape(socket.gethostname())}\), "
    assert re.match(rf"errored: NoGpuError: resources.gpu 0.25: {node}", failure), failure
    assert f"JAX {jax.__version__} (jaxlib " in failure and "runs on its cpu backend, not a GPU" in failure, failure
    assert "'.[gpu]'" in failure and "'.[gpu-cuda13]'" in failure, failure
    assert "Traceback" not in failure and "\n" not in failure, failure
    assert not steps(tracking.url, run.info.run_id, STEPS_PER_SECOND_METRIC)


def doctor_lines(isolated_cluster, *options: str) -> tuple[int, list[str]]:
    """`hiqc doctor --address` on the isolated cluster: its status and its lines."""
    result = hiqc("doctor", "--address", isolated_cluster["gcs"], *options, env=isolated_cluster["env"])
    lines = [line for line in result.stdout.splitlines() if line.startswith(("ok  ", "FAIL"))]
    return result.returncode, lines


def test_doctor_checks_every_node_of_the_cluster(tmp_path, isolated_cluster, services, monkeypatch):
    """`hiqc doctor --address` runs the same checks on each node, as one Ray task pinned to it: all ok;
    with the tracking server stopped, each node's tracking line names the server; with a storage directory
    the worker does not see (its own mount namespace), the worker's storage line names that node."""
    from ray.util.state import list_nodes

    tracking = services["tracking"]
    storage = f"s3://{services['store'].bucket}/doctor"
    monkeypatch.setenv("RAY_AUTH_MODE", "token")
    monkeypatch.setenv("RAY_AUTH_TOKEN", isolated_cluster["token"])
    nodes = list_nodes(address=isolated_cluster["dashboard"], detail=True)
    (worker,) = [f"node {node.node_ip} ({node.node_id[:8]})" for node in nodes if ISOLATED in node.resources_total]
    (head,) = [f"node {node.node_ip} ({node.node_id[:8]})" for node in nodes if ISOLATED not in node.resources_total]

    status, lines = doctor_lines(isolated_cluster, "--storage", storage, "--tracking-uri", tracking.url)
    assert status == 0 and not [line for line in lines if line.startswith("FAIL")], "\n".join(lines)
    assert lines[0].startswith("ok    cluster: Ray token: accepted by the Ray cluster at "), lines[0]
    checks = {}
    for line in lines[1:]:
        node, check = re.match(r"ok    (node \S+ \(\w+\)): (.+?): ", line).groups()
        checks.setdefault(node, []).append(check)
    assert set(checks) == {head, worker} and checks[head] == checks[worker], checks
    for check in ("versions", "JAX devices", "MuJoCo", "OGBench dataset cache", "hiqc dataset cache"):
        assert check in checks[worker], checks[worker]
    assert f"storage {storage}" in checks[worker] and "tracking server" in checks[worker]
    assert any(check.startswith("matmul on cpu:0") for check in checks[worker])

    tracking.stop()
    try:
        status, lines = doctor_lines(isolated_cluster, "--tracking-uri", tracking.url)
    finally:
        tracking.start()
    assert status == 1, "\n".join(lines)
    failed = [line for line in lines if line.startswith("FAIL")]
    assert len(failed) == 2 and {line.split(": tracking server: ")[0] for line in failed} == {
        f"FAIL  {head}",
        f"FAIL  {worker}",
    }, failed
    assert all(f"no MLflow tracking server answers at {tracking.url}" in line for line in failed), failed

    hidden = tmp_path / "doctor-storage"  # under pytest's temporary root, which the worker does not see
    status, lines = doctor_lines(isolated_cluster, "--storage", str(hidden))
    assert status == 1, "\n".join(lines)
    (failed,) = [line for line in lines if line.startswith("FAIL")]
    assert failed.startswith(f"FAIL  {worker}: storage {hidden}: this node does not see the directory"), failed
    assert f"ok    {head}: storage {hidden}: writable, the directory the driver writes" in lines, lines
    tracking.wait_until_ready()


def test_local_storage_on_a_cluster_without_a_shared_disk_is_refused(tmp_path, isolated_cluster, services):
    tracking = services["tracking"]
    storage = tmp_path / "sweeps"  # under pytest's temporary root, which the worker does not see
    spec_path = tmp_path / "local.yaml"
    spec_path.write_text(
        spec_text(
            "local-storage",
            storage=str(storage),
            mlflow={"tracking_uri": tracking.url},
            environments=[{"id": POINTMAZE, "source": "generate", "episodes": 20, "episode_steps": 200}],
            resources={"cpu": 1, "custom": {ISOLATED: 1}},
        )
    )
    result = hiqc("sweep", "run", str(spec_path), "--address", isolated_cluster["gcs"], env=isolated_cluster["env"])
    assert result.returncode == 2 and result.stderr.count("hiqc: error:") == 1, result.stdout + result.stderr
    error = result.stderr.splitlines()[-1]
    assert error.startswith(f"hiqc: error: storage: 1 of the cluster's 2 nodes do not see {storage}"), error
    assert "s3://BUCKET/PREFIX" in error
    assert not (storage / "local-storage" / "tune").exists() and not (storage / "local-storage" / "data").exists()
    assert runs_of(tracking.url, "local-storage") == []


def hiqc_here(*args: str, capsys) -> tuple[int, str, str]:
    """The `hiqc` command in this process (bad input returns before anything starts): (status, out, err)."""
    from hiqc.cli import main

    capsys.readouterr()
    status = main(list(args))
    out, err = capsys.readouterr()
    return status, out, err


def test_storage_uri_that_cannot_be_reached_is_one_line_before_anything_starts(tmp_path, services, capsys, monkeypatch):
    store = services["store"]
    cases = {
        "wrong endpoint": (
            {**store.env, "AWS_ENDPOINT_URL": f"http://127.0.0.1:{free_port()}"},
            f"s3://{store.bucket}/s",
            "cannot be reached",
        ),
        "missing bucket": (store.env, "s3://no-such-bucket/s", "the bucket 'no-such-bucket' does not exist"),
    }
    for case, (store_env, storage, expected) in cases.items():
        spec_path = tmp_path / f"{case.replace(' ', '-')}.yaml"
        spec_path.write_text(
            spec_text(
                "unreachable",
                storage=storage,
                mlflow={"tracking_uri": services["tracking"].url},
                environments=[{"id": POINTMAZE, "source": "generate"}],
            )
        )
        for name, value in store_env.items():
            monkeypatch.setenv(name, value)
        status, out, err = hiqc_here("sweep", "run", str(spec_path), capsys=capsys)
        assert status == 2 and err.count("\n") == 1 and out == "", (case, out + err)
        assert err.startswith(f"hiqc: error: storage {storage}") and expected in err, (case, err)
    # An object-store sweep needs a tracking server every node reaches.
    spec_path.write_text(
        spec_text("untracked", storage=f"s3://{store.bucket}/s", environments=[{"id": POINTMAZE, "source": "generate"}])
    )
    status, out, err = hiqc_here("sweep", "run", str(spec_path), capsys=capsys)
    assert status == 2 and "set mlflow.tracking_uri (or --tracking-uri)" in err and out == "", err
    for command in (["sweep", "status"], ["report"], ["compare", "--methods", "gcbc,hiql"]):
        status, out, err = hiqc_here(*command, "nothing-here", "--storage", f"s3://{store.bucket}/s", capsys=capsys)
        assert status == 2 and f"no sweep named 'nothing-here' in s3://{store.bucket}/s" in err, (command, err)


def test_datasets_published_to_the_store_are_fetched_once_and_a_damaged_copy_is_replaced(
    tmp_path, services, head_only_stitch, monkeypatch
):
    from orchestration import datasets, object_store

    store = services["store"]
    for name, value in store.env.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setattr(datasets, "NODE_CACHE", tmp_path / "node-cache")
    location = object_store.StoreLocation(f"s3://{store.bucket}/published/{secrets.token_hex(4)}")
    files = sorted(head_only_stitch.glob("*.npz"))
    datasets.publish(files, location)
    checksums = json.loads((location / datasets.CHECKSUMS_FILE).read_text())
    from hiqc.data.cache import sha256_of

    assert checksums == {path.name: sha256_of(path) for path in files}

    local = Path(datasets.on_this_node(str(location)))
    assert local.parent == tmp_path / "node-cache"
    assert all((local / path.name).read_bytes() == path.read_bytes() for path in files)
    damaged = local / files[0].name
    damaged.write_bytes(
        damaged.read_bytes()[:1000]
    )  # a truncated copy, as a killed copier would leave without the rename
    assert datasets.on_this_node(str(location)) == str(local)
    assert damaged.read_bytes() == files[0].read_bytes()
    assert sorted(path.name for path in local.iterdir() if not path.name.endswith(".lock")) == [
        path.name for path in files
    ]

    # A stored file that no longer matches its checksum fails the fetch with one line, and leaves nothing.
    (location / files[1].name).upload(files[0])
    shutil.rmtree(local)
    with pytest.raises(Exception, match=r"cannot be fetched .*the stored file is damaged or was replaced") as err:
        datasets.on_this_node(str(location))
    assert "\n" not in str(err.value) and not (local / files[1].name).exists()
    assert not any(path.name.endswith(".part") for path in local.iterdir())


def test_a_fetch_into_a_full_node_cache_fails_with_one_reason(tmp_path, services_starting, head_only_stitch):
    """A node whose dataset cache is on a full filesystem (a tiny tmpfs in a mount namespace of its own): the
    fetch fails with one line, the system's reason and the free space, and leaves no partial file."""
    if (problem := isolation_problem()) is not None:
        pytest.skip(problem)
    from orchestration import datasets, object_store

    store = services_starting["store"]
    location = object_store.StoreLocation(f"s3://{store.bucket}/published/{secrets.token_hex(4)}")
    env = base_env(HOME=str(tmp_path / "home"), **store.env)
    with pytest.MonkeyPatch.context() as patch:
        for name, value in store.env.items():
            patch.setenv(name, value)
        datasets.publish(sorted(head_only_stitch.glob("*.npz")), location)
    cache = tmp_path / "home" / ".cache" / "hiqc" / "datasets"  # the node cache under that HOME
    cache.mkdir(parents=True)
    fetch = (
        "import json, os, sys\n"
        "from orchestration.datasets import node_cache_for, on_this_node\n"
        "from orchestration.object_store import StoreLocation\n"
        "try:\n"
        "    on_this_node(sys.argv[1])\n"
        "except Exception as err:\n"
        "    left = sorted(os.listdir(node_cache_for(StoreLocation(sys.argv[1]))))\n"
        "    print(json.dumps({'error': f'{type(err).__name__}: {err}', 'left': left}))\n"
    )
    done = subprocess.run(
        ["unshare", "--mount", "--propagation", "private", "--", "sh", "-c"]
        + [f'mount -t tmpfs -o size=8k tmpfs {cache} && exec "$@"', "sh", str(BIN / "python"), "-c", fetch]
        + [str(location)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0 and done.stdout, done.stdout + done.stderr
    result = json.loads(done.stdout.splitlines()[-1])  # (after a line for each file that fitted)
    error = result["error"]
    assert error.startswith(f"HiqcError: dataset {location}: cannot be fetched into {cache}/"), error
    full = r": No space left on device \([\d,]+ bytes free on the filesystem of the node's dataset cache\)$"
    assert re.search(full, error), error
    assert error.count("No space left") == 1 and "Errno" not in error, error
    assert not [name for name in result["left"] if name.endswith(".part")], result["left"]


def test_tunes_object_store_reaches_the_trials_with_its_retries():
    """Ray Tune's storage filesystem, pickled to a trial's process (another Python here), is rebuilt by
    orchestration.object_store with its many attempts: pyarrow's own pickle of an S3 filesystem drops its
    retry strategy, and the trials would restore their checkpoints with three."""
    import cloudpickle

    from orchestration import object_store

    endpoint = f"http://127.0.0.1:{free_port()}"
    show = (
        "import pickle, sys\n"
        "store = pickle.loads(sys.stdin.buffer.read())\n"
        "build, args = store.__reduce__()\n"
        "print(type(store).__name__, build.__module__, build.__qualname__, *args)\n"
    )
    rebuilt = subprocess.run(
        [str(BIN / "python"), "-c", show],
        input=cloudpickle.dumps(object_store.tune_filesystem_for(endpoint)),
        capture_output=True,
        timeout=60,
    )
    assert rebuilt.returncode == 0, rebuilt.stderr.decode()[-2000:]
    assert rebuilt.stdout.decode().split() == [
        "TuneObjectStore",
        "orchestration.object_store",
        "tune_filesystem_for",
        endpoint,
    ]


def test_concurrent_fetches_on_one_node_copy_once(tmp_path):
    """Three fetchers at once, each opening the lock file itself (an flock belongs to an open file, so
    they exclude each other as trial processes do): one copies, the others find its file."""
    import time
    from concurrent.futures import ThreadPoolExecutor

    from hiqc.data.cache import fetch_verified, sha256_of

    source = tmp_path / "source.npz"
    source.write_bytes(os.urandom(1 << 20))
    destination, copies = tmp_path / "cache" / "source.npz", []

    def copy(temporary: Path) -> None:
        copies.append(temporary)
        time.sleep(0.5)  # long enough for the other fetchers to reach the lock
        shutil.copyfile(source, temporary)

    with ThreadPoolExecutor(3) as pool:
        fetched = list(pool.map(lambda _: fetch_verified(destination, sha256_of(source), copy), range(3)))
    assert sorted(fetched) == [False, False, True] and len(copies) == 1
    assert destination.read_bytes() == source.read_bytes()


def test_stage_datasets_copies_the_driver_files_into_the_storage_with_checksums(tmp_path, head_only_stitch):
    from hiqc.data.cache import sha256_of
    from orchestration import datasets

    text = spec_text(
        "staged",
        storage=str(tmp_path / "sweeps"),
        stage_datasets=True,
        environments=[{"id": STITCH, "source": "directory", "directory": str(head_only_stitch)}],
    )
    sweep = parse_spec(text, "staged")
    staged = sweep.directory / "data" / STITCH
    assert sweep.runs[0].config["dataset_dir"] == str(staged)
    datasets.prepare(sweep, workers=1)
    files = sorted(head_only_stitch.glob("*.npz"))
    assert all((staged / path.name).read_bytes() == path.read_bytes() for path in files)
    assert json.loads((staged / "checksums.json").read_text()) == {path.name: sha256_of(path) for path in files}
    unstaged = parse_spec(text.replace("stage_datasets: true", "stage_datasets: false"), "unstaged")
    assert unstaged.runs[0].config["dataset_dir"] == str(head_only_stitch)


@pytest.mark.parametrize(
    "field, value, message",
    [
        (
            "storage",
            "gs://bucket/prefix",
            "storage: expected a directory path or an object-store URI s3://BUCKET/PREFIX",
        ),
        ("storage", "s3://AKIAKEY:hunter2@bucket/prefix", "storage: holds credentials"),
        ("storage", "s3:///prefix", "storage: expected s3://BUCKET/PREFIX"),
        ("resources", {"custom": {"GPU": 1}}, "resources.custom: 'GPU' is one of Ray's own resources"),
        ("resources", {"custom": {"a100": 0}}, "resources.custom: 'a100' needs a positive amount"),
    ],
)
def test_bad_storage_and_custom_resources_are_one_line(field, value, message):
    from hiqc.errors import HiqcError

    with pytest.raises(HiqcError) as err:
        parse_spec(spec_text("bad", **{field: value}, environments=[POINTMAZE]), "bad.yaml")
    assert str(err.value).startswith(f"bad.yaml: {message}"), str(err.value)
    assert "hunter2" not in str(err.value)


def test_tracking_serve_bad_input_is_one_line(tmp_path, capsys):
    cases = {
        "postgresql://alice:hunter2@127.0.0.1/mlflow": "--backend-store: holds a password",
        "sqlite:///mlflow.db": "--backend-store: expected postgresql://[USER@]HOST[:PORT]/DATABASE",
        f"postgresql://alice@127.0.0.1:{free_port()}/mlflow": "--backend-store: PostgreSQL at 127.0.0.1 cannot be used",
    }
    for uri, message in cases.items():
        status, out, err = hiqc_here(
            "tracking", "serve", "--backend-store", uri, "--artifacts-destination", str(tmp_path), capsys=capsys
        )
        assert status == 2 and err.startswith(f"hiqc: error: {message}") and out == "", (uri, err)
        assert err.count("\n") == 1 and "hunter2" not in err


def test_tracking_serve_refuses_more_server_processes_than_postgres_takes_connections(
    tmp_path, services_starting, capsys, monkeypatch
):
    postgres = services_starting["postgres"]
    monkeypatch.setenv("PGPASSWORD", postgres.password)
    # The throwaway server takes PostgreSQL's default of 100 connections, 3 of them reserved; each server
    # process may open 41 (40 requests at once, plus one).
    workers = 3
    status, out, err = hiqc_here(
        "tracking",
        "serve",
        "--backend-store",
        postgres.uri,
        "--artifacts-destination",
        str(tmp_path),
        "--workers",
        str(workers),
        capsys=capsys,
    )
    assert status == 2 and out == "" and err.count("\n") == 1, out + err
    assert err.startswith(f"hiqc: error: --workers: {workers} server processes may open 123 connections")
    assert "which takes 97 (max_connections 100, 3 reserved); lower --workers to 2 or raise max_connections" in err


def test_cluster_configs_install_the_gpu_extra():
    """The cluster launcher's config passes Ray's own schema validation; the KubeRay manifest has a
    head and a GPU worker group whose pods install the project with the gpu extra."""
    from ray.autoscaler._private.util import prepare_config, validate_config

    launcher = yaml.safe_load((REPO / "cluster" / "ray-cluster.yaml").read_text())
    validate_config(prepare_config(launcher))
    assert any('[gpu]"' in command and "pip install" in command for command in launcher["setup_commands"])
    gpu_types = [node for node in launcher["available_node_types"].values() if node.get("max_workers", 0) > 0]
    assert gpu_types and launcher["docker"]["image"].endswith("-gpu")

    manifest = yaml.safe_load((REPO / "cluster" / "kuberay-raycluster.yaml").read_text())
    assert (manifest["apiVersion"], manifest["kind"]) == ("ray.io/v1", "RayCluster")
    spec = manifest["spec"]
    head = spec["headGroupSpec"]["template"]["spec"]
    (workers,) = spec["workerGroupSpecs"]
    pods = [head, workers["template"]["spec"]]
    assert all(pod["containers"][0]["image"].startswith("rayproject/ray:") for pod in pods)
    assert workers["template"]["spec"]["containers"][0]["resources"]["limits"]["nvidia.com/gpu"] >= 1
    for pod in pods:
        (install,) = pod["initContainers"]
        assert 'pip install -q -e "/opt/hiqc/src[gpu]"' in " ".join(install["args"])
        mounted = {mount["name"] for mount in pod["containers"][0]["volumeMounts"]}
        assert {volume["name"] for volume in pod["volumes"]} == mounted == {"hiqc-source", "hiqc-venv"}
    assert spec["rayVersion"] == __import__("ray").__version__


def test_cluster_configs_say_which_cuda_extra_they_install():
    """Both configs install the gpu extra (JAX's CUDA 12 wheels) and name the CUDA 13 one, and both extras
    are the project's, each bringing its JAX CUDA plugin."""
    import tomllib

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert extras["gpu"][0].startswith("jax[cuda12]") and extras["gpu-cuda13"][0].startswith("jax[cuda13]")
    for config in ("ray-cluster.yaml", "kuberay-raycluster.yaml"):
        text = (REPO / "cluster" / config).read_text()
        assert "CUDA 12 wheels" in text and "[gpu-cuda13] instead of [gpu]" in text, config
