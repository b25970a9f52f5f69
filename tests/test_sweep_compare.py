"""`hiqc compare A B`: two sweeps' runs paired by method, environment, resolved config and seed, with
paired-bootstrap CIs on B - A, verdicts, --fail-on-drop and the bad inputs, against real SQLite stores
laid out as sweeps' embedded stores."""

import csv

import numpy as np
import pytest
import yaml
from scipy import stats

from dashboards import cli
from hiqc.schema import EVAL_TASK_METRICS, PROGRESS_METRIC, hiqc_tags

ANTMAZE, SCENE = "antmaze-large-navigate-v0", "scene-play-v0"
FINAL_STEP = 1000
R = 10_000
# Final success by sweep, (method, env) and seed; every task of a run scores the same.
BASELINE = {
    ("gcbc", ANTMAZE): {0: 0.30, 1: 0.34, 2: 0.32},
    ("hiqc", ANTMAZE): {0: 0.80, 1: 0.84, 2: 0.82},
    ("hiqc", SCENE): {0: 0.60, 1: 0.64, 2: 0.70},
}
SWEEPS = {
    "baseline": BASELINE,
    "same-code": BASELINE,  # the same code: bit-exact, the same numbers
    # HiQC lost 10 points on antmaze-large on every seed, GCBC moved within noise; HiQC on scene only in
    # the baseline, HIQL on antmaze only here.
    "changed": {
        ("gcbc", ANTMAZE): {0: 0.34, 1: 0.30, 2: 0.32},
        ("hiqc", ANTMAZE): {0: 0.70, 1: 0.76, 2: 0.71},
        ("hiql", ANTMAZE): {0: 0.5, 1: 0.5, 2: 0.5},
    },
    "elsewhere": {("gcbc", SCENE): {0: 0.1}},
}


def write_sweep(storage, name, scores):
    from mlflow import MlflowClient
    from mlflow.entities import Metric, Param

    directory = storage / name
    (directory / "mlflow").mkdir(parents=True)
    spec = {"name": name, "methods": ["gcbc", "hiqc"], "environments": [ANTMAZE], "seeds": [0, 1, 2]}
    (directory / "spec.yaml").write_text(yaml.safe_dump(spec))
    client = MlflowClient(tracking_uri=f"sqlite:///{directory / 'mlflow' / 'mlflow.db'}")
    experiment_id = client.create_experiment(name, artifact_location=(directory / "mlflow" / "artifacts").as_uri())
    for (method, env), by_seed in scores.items():
        for seed, final in by_seed.items():
            tags = hiqc_tags(
                sweep=name,
                method=method,
                env=env,
                seed=seed,
                key=f"{method}{env}{seed}",
                variant="default",
                overrides={},
                axes={},
                git_commit="abc1234",
                versions={},
            )
            run_id = client.create_run(experiment_id, tags=tags, run_name=f"{method}/{env}/s{seed}").info.run_id
            metrics = [
                Metric(key, value, 0, step)
                for step, value in ((1, 0.0), (FINAL_STEP, final))
                for key in EVAL_TASK_METRICS
            ]
            metrics.append(Metric(PROGRESS_METRIC, 900.0, 0, FINAL_STEP))
            # The data's location differs between sweeps; it is not what a run computes.
            config = {"method": method, "env": env, "seed": seed, "steps": FINAL_STEP, "dataset_dir": str(directory)}
            client.log_batch(run_id, metrics=metrics, params=[Param(key, str(value)) for key, value in config.items()])
            client.set_terminated(run_id, "FINISHED")


@pytest.fixture(scope="module")
def storage(tmp_path_factory):
    storage = tmp_path_factory.mktemp("sweeps")
    for name, scores in SWEEPS.items():
        write_sweep(storage, name, scores)
    return storage


def compare(storage, capsys, *argv):
    code = cli.main(["compare", *argv, "--storage", str(storage)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def row_of(out, method, task):
    return next(line.split() for line in out.splitlines() if line.startswith(f"{method} ") and task in line)


def test_two_sweeps_of_the_same_code_show_no_difference_and_pass_the_check(storage, capsys):
    code, out, err = compare(storage, capsys, "baseline", "same-code", "--fail-on-drop", "0")
    assert (code, err) == (0, ""), err
    assert row_of(out, "HiQC", "antmaze-large") == [
        "HiQC",
        "antmaze-large",
        "82",
        "82",
        "0",
        "[0,0]",
        "no",
        "evidence",
        "3",
    ]
    assert "dropped" not in out and "only in" not in out


def test_changed_sweep_cells_with_paired_bootstrap_cis_and_verdicts(storage, capsys, tmp_path):
    code, out, err = compare(storage, capsys, "baseline", "changed", "--out", str(tmp_path / "out"))
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].split() == ["Method", "Task", "A:", "baseline", "B:", "changed", "B", "-", "A", "Verdict", "Pairs"]
    differences = np.array(
        [SWEEPS["changed"][("hiqc", ANTMAZE)][seed] - BASELINE[("hiqc", ANTMAZE)][seed] for seed in range(3)]
    )
    expected = stats.bootstrap(
        (differences,), np.mean, n_resamples=R, method="percentile", random_state=np.random.default_rng(0)
    ).confidence_interval
    hiqc = row_of(out, "HiQC", "antmaze-large")
    assert hiqc[2:5] == ["82", "72", str(round(100 * differences.mean()))]
    assert hiqc[5:] == [f"[{round(100 * expected.low)},{round(100 * expected.high)}]", "*", "worse", "3"]
    assert row_of(out, "GCBC", "antmaze-large")[-3:] == ["no", "evidence", "3"]
    assert "only in baseline: HiQC on scene-play" in out and "only in changed: HIQL on antmaze-large" in out

    with open(tmp_path / "out" / "compare.csv", newline="") as handle:
        rows = {(row["method"], row["env"]): row for row in csv.DictReader(handle)}
    hiqc_row = rows[("hiqc", ANTMAZE)]
    assert float(hiqc_row["difference"]) == pytest.approx(differences.mean())
    assert (float(hiqc_row["ci_low"]), float(hiqc_row["ci_high"])) == pytest.approx((expected.low, expected.high))
    assert (hiqc_row["verdict"], rows[("hiqc", SCENE)]["in"]) == ("worse", "baseline")
    markdown = (tmp_path / "out" / "compare.md").read_text()
    assert markdown.startswith("| Method | Task | A: baseline | B: changed | B - A | Verdict | Pairs |")


def test_fail_on_drop_exits_1_naming_each_cell_that_dropped(storage, capsys):
    code, out, _ = compare(storage, capsys, "baseline", "changed", "--fail-on-drop", "5")
    assert code == 1
    (dropped,) = [line for line in out.splitlines() if line.startswith("dropped:")]
    assert dropped.startswith("dropped: HiQC on antmaze-large: -10 [")
    code, out, _ = compare(storage, capsys, "baseline", "changed", "--fail-on-drop", "15")
    assert code == 0 and "dropped:" not in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["baseline", "baseline"], "sweep 'baseline' compared with itself: give two different sweeps"),
        (["baseline", "nope"], "no sweep named 'nope' in"),
        (["baseline", "elsewhere"], "sweeps 'baseline' and 'elsewhere' have no method and environment in common"),
        (["baseline", "changed", "--fail-on-drop", "-1"], "--fail-on-drop: expected a non-negative number"),
        (["baseline"], "give two sweep names to compare two sweeps (hiqc compare A B), or --methods A,B"),
        (["baseline", "changed", "--methods", "hiqc,gcbc"], "--methods compares two methods of one sweep"),
    ],
)
def test_bad_input_is_one_line_exit_2(storage, capsys, argv, message):
    code, out, err = compare(storage, capsys, *argv)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert err.startswith("hiqc compare: error: ") and message in err, err


def test_two_methods_of_one_sweep_are_still_compared_with_methods(storage, capsys):
    code, out, err = compare(storage, capsys, "baseline", "--methods", "hiqc,gcbc")
    assert code == 0, err
    assert out.splitlines()[0].split() == ["Task", "HiQC", "GCBC", "HiQC", "-", "GCBC"]


def test_runs_pair_on_their_identity_else_their_resolved_config_less_where_the_data_was_read():
    from dashboards.fetch import RunRecord
    from dashboards.sweep_compare import pairing_key

    def run(identity=None, **params):
        return RunRecord(
            run_id="r",
            name="n",
            status="FINISHED",
            sweep="s",
            method="hiqc",
            env=ANTMAZE,
            seed=0,
            variant="default",
            axes={},
            git_commit="abc",
            versions={},
            failure=None,
            last_steps={},
            params=params,
            identity=identity,
        )

    by_params = dict(by_identity=False)
    assert pairing_key(run(steps="1000", dataset_dir="/a"), **by_params) == pairing_key(
        run(steps="1000", dataset_dir="/b"), **by_params
    )
    assert pairing_key(run(steps="1000"), **by_params) != pairing_key(run(steps="2000"), **by_params)
    # With identities, they decide: a param logged in another format still pairs, another identity not.
    same, reformatted = run("id1", lr="0.0003"), run("id1", lr="3e-4")
    assert pairing_key(same, by_identity=True) == pairing_key(reformatted, by_identity=True)
    assert pairing_key(same, by_identity=True) != pairing_key(run("id2", lr="0.0003"), by_identity=True)
