"""Sweep specs: validation with one-line errors naming the field, expansion into trials and runs, run keys,
and the repository's sweeps. Nothing here starts Ray or MLflow."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from hiqc.cli import main
from orchestration.sweep import load_spec
from orchestration.tracking import redact_uri

REPO = Path(__file__).resolve().parent.parent
POINTMAZE = "pointmaze-medium-navigate-v0"
VALID = {
    "name": "spec-test",
    "methods": ["gcbc", "hiql"],
    "environments": [{"id": POINTMAZE, "source": "generate", "episodes": 10, "episode_steps": 100}],
    "seeds": [0, 1],
}


def write_spec(tmp_path: Path, spec: dict | str) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(spec if isinstance(spec, str) else yaml.safe_dump({"storage": str(tmp_path / "sweeps"), **spec}))
    return path


def with_fields(**fields) -> dict:
    return {**VALID, **fields}


def without(field: str) -> dict:
    return {key: value for key, value in VALID.items() if key != field}


MALFORMED = [
    ("yaml-syntax", "name: x\nmethods: [gcbc\n", "YAML syntax error at line"),
    ("not-a-mapping", "- gcbc\n", "a spec is a YAML mapping"),
    ("unknown-method", with_fields(methods=["gcbc", "nosuch"]), "methods[1]: unknown method 'nosuch'"),
    ("unknown-env", with_fields(environments=["pointmaze-huge-navigate-v0"]), "environments[0].id: unknown dataset id"),
    ("wrong-type-seed", with_fields(seeds=[0, "one"]), "seeds[1]: Input should be a valid integer"),
    ("wrong-type-methods", with_fields(methods="gcbc"), "methods: Input should be a valid list"),
    ("missing-methods", without("methods"), "methods: is required"),
    ("missing-name", without("name"), "name: is required"),
    ("empty-seeds", with_fields(seeds=[]), "seeds: List should have at least 1 item"),
    ("negative-steps", with_fields(training={"steps": -5}), "training.steps: Input should be greater than 0"),
    ("gpu-over-one", with_fields(resources={"gpu": 1.5}), "resources.gpu: Input should be less than or equal to 1"),
    (
        "eval-workers-negative",
        with_fields(resources={"eval_workers": -1}),
        "resources.eval_workers: expected a number of env worker processes (0 or more) or 'auto', got -1",
    ),
    (
        "eval-background-word",
        with_fields(resources={"eval_in_background": "sometimes"}),
        "resources.eval_in_background: expected true, false or 'auto', got 'sometimes'",
    ),
    ("duplicate-method", with_fields(methods=["gcbc", "gcbc"]), "methods: 'gcbc' is listed twice"),
    ("duplicate-seed", with_fields(seeds=[3, 3]), "seeds: 3 is listed twice"),
    ("unknown-override", with_fields(overrides={"hidden_dim": [64]}), "overrides.hidden_dim: unknown config key"),
    (
        "bad-override-value",
        with_fields(overrides={"batch_size": "big"}),
        "overrides.batch_size: config key 'batch_size': expected an integer",
    ),
    ("bad-choice", with_fields(method_overrides={"hiql": {"awr_form": "add"}}), "method_overrides.hiql.awr_form:"),
    (
        "method-only-key-global",
        with_fields(overrides={"expectile": 0.8}),
        "overrides.expectile: unknown config key for method 'gcbc'",
    ),
    (
        "override-for-absent-method",
        with_fields(method_overrides={"crl": {"alpha": 1.0}}),
        "method_overrides: names 'crl', which is not in methods",
    ),
    ("reserved-seed", with_fields(overrides={"seed": 3}), "overrides.seed: set through the spec's 'seeds'"),
    ("unknown-field", with_fields(sead=[0]), "sead: is not a field here; allowed: name, methods"),
    (
        "unknown-env-field",
        with_fields(environments=[{"id": POINTMAZE, "sorce": "generate"}]),
        "environments[0].sorce: is not a field here; allowed: id, source",
    ),
    (
        "directory-missing",
        with_fields(environments=[{"id": POINTMAZE, "source": "directory"}]),
        "environments[0]: source 'directory' needs a 'directory' field",
    ),
    (
        "not-generable",
        with_fields(environments=[{"id": "antmaze-large-navigate-v0", "source": "generate"}]),
        "environments[0].source: antmaze-large-navigate-v0 cannot be generated offline",
    ),
    ("empty-grid-axis", with_fields(grid={"lr": []}), "grid: axis 'lr' needs at least one value"),
    ("grid-unknown-key", with_fields(grid={"chunk": [1, 2]}), "grid.chunk: unknown config key"),
    (
        "seeds-per-trial-zero",
        with_fields(seeds_per_trial=0),
        "seeds_per_trial: Input should be greater than or equal to 1",
    ),
    (
        "cross-key-constraint",
        with_fields(training={"log_every": 300, "eval_every": 1000}),
        "config key 'eval_every' (1000) must be a multiple of 'log_every'",
    ),
    (
        "sqlite-tracking",
        with_fields(mlflow={"tracking_uri": "sqlite:///x.db"}),
        "mlflow.tracking_uri: expected an MLflow tracking server address",
    ),
    ("bad-name", with_fields(name="my sweep"), "name: String should match pattern"),
    ("unknown-reuse", with_fields(reuse="always"), "reuse: Input should be 'library', 'any-code' or 'never'"),
    (
        "negative-grace",
        with_fields(preemption_grace_s=-1),
        "preemption_grace_s: Input should be greater than or equal to 0",
    ),
]


@pytest.mark.parametrize("case,spec,expected", MALFORMED, ids=[case for case, _, _ in MALFORMED])
@pytest.mark.parametrize("command", ["validate", "run"])
def test_malformed_spec_is_one_line_with_the_field_and_starts_nothing(tmp_path, capsys, case, spec, expected, command):
    import ray

    path = write_spec(tmp_path, spec)
    assert main(["sweep", command, str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("hiqc: error: "), err
    assert expected in err, err
    assert not ray.is_initialized()
    assert not (tmp_path / "sweeps").exists()  # no sweep directory, so no MLflow store and no run


def test_credentials_in_a_tracking_uri_are_refused_and_never_repeated(tmp_path, capsys):
    path = write_spec(tmp_path, with_fields(mlflow={"tracking_uri": "http://alice:s3cret@127.0.0.1:5000"}))
    assert main(["sweep", "validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "mlflow.tracking_uri: holds credentials" in err and "s3cret" not in err
    assert main(["sweep", "run", str(write_spec(tmp_path, VALID)), "--tracking-uri", "file:///alice:s3cret@x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hiqc: error: --tracking-uri: expected an MLflow tracking server") and "s3cret" not in err


def test_run_refuses_a_dashboard_address_and_submit_needs_one(tmp_path, capsys):
    path = write_spec(tmp_path, VALID)
    assert main(["sweep", "run", str(path), "--address", "http://127.0.0.1:8265"]) == 2
    assert "--address: 'http://127.0.0.1:8265' is a dashboard (Jobs) address" in capsys.readouterr().err
    assert main(["sweep", "submit", str(path), "--address", "127.0.0.1:6379"]) == 2
    assert "--address: '127.0.0.1:6379' is not a Ray dashboard address" in capsys.readouterr().err
    relative = write_spec(tmp_path, {**VALID, "storage": "relative/dir"})
    assert main(["sweep", "submit", str(relative), "--address", "http://127.0.0.1:8265"]) == 2
    assert "storage: 'relative/dir' is relative" in capsys.readouterr().err


def test_missing_spec_and_unknown_sweep_are_one_line(tmp_path, capsys):
    assert main(["sweep", "validate", str(tmp_path / "nope.yaml")]) == 2
    assert "spec file" in capsys.readouterr().err
    assert main(["sweep", "status", "nope", "--storage", str(tmp_path)]) == 2
    assert "no sweep named 'nope'" in capsys.readouterr().err


def test_expansion_layers_axes_variants_and_keys(tmp_path):
    spec = with_fields(
        training={"steps": 2000, "log_every": 500, "eval_every": 1000, "checkpoint_every": 1000},
        overrides={"batch_size": 128, "lr": 1},
        method_overrides={"hiql": {"batch_size": 64}},
        environments=[
            {
                "id": POINTMAZE,
                "source": "generate",
                "episodes": 10,
                "episode_steps": 100,
                "overrides": {"hidden_dims": [32]},
            }
        ],
        grid={"discount": [0.9, 0.95]},
    )
    sweep = load_spec(write_spec(tmp_path, spec))
    assert len(sweep.runs) == 2 * 1 * 2 * 2
    by_name = {run.name: run for run in sweep.runs}
    gcbc = by_name[f"gcbc/{POINTMAZE}/s1/discount=0.9"]
    hiql = by_name[f"hiql/{POINTMAZE}/s0/discount=0.95"]
    assert gcbc.config["batch_size"] == 128 and hiql.config["batch_size"] == 64  # per method beats global
    assert gcbc.config["hidden_dims"] == [32] and gcbc.config["steps"] == 2000
    assert gcbc.config["seed"] == 1 and gcbc.config["lr"] == 1.0 and gcbc.overrides["lr"] == 1.0
    assert gcbc.axes == {"discount": 0.9} and gcbc.variant == "discount=0.9"
    assert "seed" not in gcbc.overrides and gcbc.overrides["discount"] == 0.9
    assert gcbc.config["dataset_dir"] == str(tmp_path / "sweeps" / "spec-test" / "data" / f"{POINTMAZE}-10x100-seed0")
    assert len({run.key for run in sweep.runs}) == len(sweep.runs)

    again = load_spec(write_spec(tmp_path, {**spec, "overrides": {"batch_size": 128, "lr": 1.0}}))
    assert [run.key for run in again.runs] == [run.key for run in sweep.runs]
    renamed = load_spec(write_spec(tmp_path, {**spec, "name": "other"}))
    assert not {run.key for run in renamed.runs} & {run.key for run in sweep.runs}
    plain = load_spec(write_spec(tmp_path, VALID))
    assert {run.variant for run in plain.runs} == {"default"}


def test_validate_prints_the_count_and_a_table_of_trials(tmp_path, capsys):
    path = write_spec(tmp_path, with_fields(grid={"lr": [0.001, 0.0003]}))
    assert main(["sweep", "validate", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(
        "sweep spec-test: 8 runs = 2 methods x 1 environment x 2 grid points x 2 seeds, in 8 trials of 1 seed\n"
    )
    for index, run in enumerate(load_spec(path).runs):
        assert f"  {index:>5}  {run.key}  {run.name}" in out
    assert not (tmp_path / "sweeps").exists()


def test_validate_warns_when_more_trials_may_run_than_the_embedded_server_was_measured_with(tmp_path, capsys):
    many = with_fields(methods=["gcbc"], seeds=list(range(65)))
    cases = {
        "unset": (many, "up to 65 trials at once"),
        "above": ({**many, "max_concurrent_trials": 65}, "up to 65 trials at once"),
        "at": ({**many, "max_concurrent_trials": 64}, None),
        "server": ({**many, "mlflow": {"tracking_uri": "http://127.0.0.1:5000"}}, None),
        "grouped": ({**many, "seeds_per_trial": 2}, None),
    }
    for case, (fields, expected) in cases.items():
        assert main(["sweep", "validate", str(write_spec(tmp_path, fields))]) == 0
        warnings = [line for line in capsys.readouterr().out.splitlines() if line.startswith("warning:")]
        if expected is None:
            assert warnings == [], case
        else:
            (warning,) = warnings
            assert warning.startswith(f"warning: max_concurrent_trials: {expected}, more than the 64 "), case
            assert "set mlflow.tracking_uri to a `hiqc tracking serve` server on PostgreSQL" in warning


@pytest.mark.parametrize(
    "seeds_per_trial,groups", [(1, [[0], [1], [2]]), (2, [[0, 1], [2]]), (3, [[0, 1, 2]]), (5, [[0, 1, 2]])]
)
def test_seeds_per_trial_groups_seeds_and_keeps_every_run(tmp_path, seeds_per_trial, groups):
    """Each (method, env, grid point)'s seeds in groups of up to seeds_per_trial, in the order listed; the
    runs (run keys, names, configs) are the same whatever the grouping."""
    spec = with_fields(seeds=[0, 1, 2], grid={"lr": [0.001, 0.0003]})
    ungrouped = load_spec(write_spec(tmp_path, spec))
    sweep = load_spec(write_spec(tmp_path, {**spec, "seeds_per_trial": seeds_per_trial}))
    assert sweep.runs == ungrouped.runs
    assert len(sweep.trials) == 2 * 2 * len(groups)
    assert [trial.seeds for trial in sweep.trials[: len(groups)]] == groups
    for trial in sweep.trials:
        first = trial.runs[0]
        assert {(run.method, run.env, json.dumps(run.overrides)) for run in trial.runs} == {
            (first.method, first.env, json.dumps(first.overrides))
        }
        assert trial.key == first.key
    assert len({trial.key for trial in sweep.trials}) == len(sweep.trials)
    assert sweep.trials[0].name == f"gcbc/{POINTMAZE}/s{','.join(map(str, groups[0]))}/lr=0.001"


def test_validate_shows_the_runs_of_each_trial(tmp_path, capsys):
    path = write_spec(tmp_path, with_fields(seeds=[0, 1, 2], seeds_per_trial=2))
    assert main(["sweep", "validate", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(
        "sweep spec-test: 6 runs = 2 methods x 1 environment x 1 grid point x 3 seeds, in 4 trials of up to 2 seeds\n"
    )
    sweep = load_spec(path)
    for index, trial in enumerate(sweep.trials):
        for run in trial.runs:
            assert f"  {index:>5}  {run.key}  {run.name}" in out


def test_redact_uri_hides_credentials():
    assert redact_uri("https://alice:s3cret@mlflow.example:5000/x") == "https://***@mlflow.example:5000/x"
    assert redact_uri("http://127.0.0.1:5000") == "http://127.0.0.1:5000"


REPO_SWEEPS = {
    "paper_main": 324,
    "ablation_flow": 72,
    "sensitivity_chunk": 20,
    "sensitivity_subgoal": 20,
    "smoke": None,
}


@pytest.mark.parametrize("name", sorted(REPO_SWEEPS))
def test_repository_sweeps_validate(name):
    from hiqc.registry import METHODS

    path = REPO / "sweeps" / f"{name}.yaml"
    missing = sorted(set(yaml.safe_load(path.read_text())["methods"]) - set(METHODS))
    if missing:
        pytest.skip(f"methods not in the registry yet: {', '.join(missing)}")
    sweep = load_spec(path)
    spec = sweep.spec
    assert len(sweep.runs) == REPO_SWEEPS[name] or (
        REPO_SWEEPS[name] is None and len(sweep.runs) == len(spec.methods) * len(spec.seeds)
    )
    if name == "paper_main":
        assert spec.methods == ["gcbc", "qc", "hgcbc", "hgcbcac", "dqc", "crl", "gciql", "hiql", "hiqc"]
        assert [env.id for env in spec.environments] == [
            "antmaze-large-navigate-v0",
            "antmaze-giant-navigate-v0",
            "humanoidmaze-large-navigate-v0",
            "humanoidmaze-giant-navigate-v0",
            "pointmaze-large-navigate-v0",
            "pointmaze-giant-navigate-v0",
            "cube-triple-play-v0",
            "puzzle-4x6-play-v0",
            "scene-play-v0",
        ]
        assert {run.variant for run in sweep.runs} == {"default"}
    if name.startswith("sensitivity"):
        axis = "chunk_size" if name.endswith("chunk") else "subgoal_steps"
        assert {run.env for run in sweep.runs} == {"scene-play-v0"}
        assert all(set(run.axes) == {axis} for run in sweep.runs)


def test_exponent_floats_in_a_spec_are_numbers(tmp_path):
    text = yaml.safe_dump({"storage": str(tmp_path / "sweeps"), **VALID}) + "overrides:\n  lr: 3e-4\n"
    sweep = load_spec(write_spec(tmp_path, text))
    assert {run.config["lr"] for run in sweep.runs} == {3e-4}


@pytest.mark.parametrize(
    "resources, expected",
    [
        ({}, (0, False)),  # one CPU: the envs step in-process, between updates (the cores train)
        ({"cpu": 4}, (3, False)),  # the trial's CPUs but the trainer's step the envs, between updates
        ({"cpu": 4, "gpu": 0.25}, (3, True)),  # on a GPU: beside the training
        ({"cpu": 1, "gpu": 1}, (0, True)),
        ({"cpu": 2.5, "gpu": 0.5, "eval_workers": 0}, (0, True)),
        ({"cpu": 8, "eval_workers": 2, "eval_in_background": True}, (2, True)),
        ({"cpu": 8, "gpu": 1, "eval_in_background": False}, (7, False)),
    ],
)
def test_evaluation_settings_resolve_auto_from_the_resources(resources, expected):
    from orchestration.spec import Resources

    assert Resources(**resources).evaluation() == expected
