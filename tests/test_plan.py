"""`hiqc sweep plan`: the runs specs would train and reuse, and their projected hours, starting nothing.
MLflow stores are SQLite files written here; no Ray, no server."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from hiqc.cli import main
from hiqc.schema import DEVICE_TAG, STEPS_PER_SECOND_METRIC
from orchestration.identity import sweep_identities
from orchestration.sweep import load_spec

REPO = Path(__file__).resolve().parent.parent
PAPER_SWEEPS = [
    REPO / "sweeps" / f"{name}.yaml"
    for name in ("paper_main", "ablation_flow", "sensitivity_chunk", "sensitivity_subgoal")
]
POINTMAZE = "pointmaze-medium-navigate-v0"


def plan_json(capsys, *args: str) -> dict:
    assert main(["sweep", "plan", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_paper_sweeps_train_each_distinct_run_once(tmp_path, capsys):
    """Run one after another, the four paper sweeps train their distinct resolved configurations: counted
    here from the expanded runs, with no identity."""
    import ray

    runs = [run for path in PAPER_SWEEPS for run in load_spec(path).runs]
    distinct = {json.dumps(run.config, sort_keys=True) for run in runs}
    storage = tmp_path / "sweeps"
    figures = plan_json(capsys, *map(str, PAPER_SWEEPS), "--storage", str(storage), "--device", "cpu")
    assert (figures["runs_asked"], figures["runs_to_train"]) == (len(runs), len(distinct)) == (436, 392)
    assert figures["runs_reused"] == len(runs) - len(distinct)
    by_name = {sweep["name"]: sweep for sweep in figures["sweeps"]}
    assert by_name["paper_main"]["runs_reused"] == 0 and by_name["ablation_flow"]["runs_to_train"] == 36
    # bench/results has this machine's speeds of every method at the paper's size.
    assert figures["device_hours"] > 0 and figures["device_hours_reused"] > 0 and not figures["unmeasured"]
    assert not ray.is_initialized() and not storage.exists()
    # Nothing measured on a device: unknown, and the command that measures it.
    assert main(["sweep", "plan", str(PAPER_SWEEPS[2]), "--storage", str(storage), "--device", "TPU v9"]) == 0
    out = capsys.readouterr().out
    assert "20 runs asked, 0 reused, 20 to train (unknown device-hours" in out
    assert "unknown steps/s of hiqc at batch 1024, hidden_dims [512, 512, 512] on 'TPU v9'" in out
    assert "python -m bench.train_throughput --methods hiqc" in out


def write_spec(tmp_path: Path, name: str, **fields) -> Path:
    spec = {
        "name": name,
        "methods": ["gcbc"],
        "environments": [{"id": POINTMAZE, "source": "generate", "episodes": 10, "episode_steps": 100}],
        "seeds": [0, 1],
        "storage": str(tmp_path / "sweeps"),
        **fields,
    }
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def finished_run(tmp_path: Path, sweep_name: str, identity_tags: dict[str, str], status: str = "FINISHED") -> str:
    """A run of an earlier sweep's embedded store, as its trial leaves it; returns the store."""
    from mlflow import MlflowClient
    from mlflow.entities import Metric, Param

    database = tmp_path / "sweeps" / sweep_name / "mlflow" / "mlflow.db"
    database.parent.mkdir(parents=True, exist_ok=True)
    client = MlflowClient(f"sqlite:///{database}")
    experiment = client.get_experiment_by_name(sweep_name) or client.get_experiment(
        client.create_experiment(sweep_name)
    )
    run = client.create_run(experiment.experiment_id, tags={**identity_tags, DEVICE_TAG: "cpu"})
    params = {"method": "gcbc", "batch_size": "1024", "hidden_dims": "[512, 512, 512]"}
    client.log_batch(
        run.info.run_id,
        params=[Param(key, value) for key, value in params.items()],
        metrics=[Metric(STEPS_PER_SECOND_METRIC, 500.0, 0, 1000)],
    )
    client.set_terminated(run.info.run_id, status)
    return f"sqlite:///{database}"


def test_a_finished_run_in_reach_is_reused_and_its_speed_used(tmp_path, capsys):
    spec = write_spec(tmp_path, "later", overrides={"batch_size": 1024, "hidden_dims": [512, 512, 512]})
    sweep = load_spec(spec)
    first, second = (sweep_identities(sweep)[run.key] for run in sweep.runs)
    finished_run(tmp_path, "earlier", first.tags())
    finished_run(tmp_path, "earlier", second.tags(), status="FAILED")  # never reused
    figures = plan_json(capsys, str(spec), "--device", "cpu")
    assert (figures["runs_asked"], figures["runs_reused"], figures["runs_to_train"]) == (2, 1, 1)
    steps = sweep.runs[0].config["steps"]
    assert figures["device_hours"] == steps / 500.0 / 3600  # the earlier run's speed, not the benchmark's
    never = write_spec(tmp_path, "never", reuse="never", overrides={"batch_size": 1024, "hidden_dims": [512, 512, 512]})
    assert plan_json(capsys, str(never), "--device", "cpu")["runs_to_train"] == 2
    # any-code: the run trained by other library code (its identity with the source differs) is taken.
    other_code = {**first.tags(), "hiqc.identity": "0" * 64}
    finished_run(tmp_path, "older", {**other_code, "hiqc.identity_any_code": second.any_code})
    any_code = write_spec(
        tmp_path, "any", reuse="any-code", overrides={"batch_size": 1024, "hidden_dims": [512, 512, 512]}
    )
    assert plan_json(capsys, str(any_code), "--device", "cpu")["runs_reused"] == 2


def test_a_store_that_cannot_be_read_is_one_line(tmp_path, capsys):
    spec = write_spec(tmp_path, "after-a-broken-one")
    broken = tmp_path / "sweeps" / "broken" / "mlflow" / "mlflow.db"
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"not a database")
    assert main(["sweep", "plan", str(spec)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "reuse: the tracking store sqlite:///" in err and "set reuse: never" in err, err
