"""`hiqc report` / `hiqc compare` against a real local MLflow store written exactly as docs/tracking.md says.

The store holds three methods on two tasks with three seeds, with known per-task success values, plus a
RUNNING run, a FAILED run, a missing run, a run without hiqc tags, a Gaussian-policy ablation and a
chunk-size grid. The expected cells below are the means of those values and scipy's percentile bootstrap.
"""

import csv
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from dashboards import cli
from dashboards.aggregate import FAILED, MISSING, NO_EVAL, RUNNING, USED, Column, build_table
from dashboards.compare import compare_columns
from dashboards.fetch import load_runs
from hiqc.schema import (
    CONFIG_ARTIFACT,
    ENV_TAG,
    EVAL_OVERALL_METRIC,
    EVAL_TASK_METRICS,
    FAILURE_TAG,
    METHOD_TAG,
    PROGRESS_METRIC,
    SEED_TAG,
    SPEC_ARTIFACT,
    SWEEP_TAG,
    VARIANT_TAG,
    hiqc_tags,
    train_metric,
)

ANTMAZE, SCENE = "antmaze-large-navigate-v0", "scene-play-v0"
TASKS = list(EVAL_TASK_METRICS)
FINAL_STEP = 1000
R = 10_000

# Per-run success (mean over the five tasks) at the final step, by (method, env, variant) and seed.
FINAL_SCORES = {
    ("gcbc", ANTMAZE, "default"): {0: 0.30, 1: 0.34},  # seed 2 is RUNNING
    ("gcbc", SCENE, "default"): {0: 0.10, 1: 0.12, 2: 0.14},
    ("hiql", ANTMAZE, "default"): {0: 0.79, 1: 0.806, 2: 0.81},  # mean 0.802: shown as 80, ties with HiQC
    ("hiql", SCENE, "default"): {0: 0.40, 1: 0.50},  # seed 2 has no run at all
    ("hiqc", ANTMAZE, "default"): {0: 0.80, 1: 0.80, 2: 0.80},  # all equal: a point interval
    ("hiqc", SCENE, "default"): {0: 0.60, 1: 0.70},  # seed 2 FAILED
    ("hiqc", ANTMAZE, "policy=gaussian"): {0: 0.50, 1: 0.56},
    ("hiqc", SCENE, "chunk_size=1"): {0: 0.30, 1: 0.36},
    ("hiqc", SCENE, "chunk_size=10"): {0: 0.62, 1: 0.66},
}
# Mid-training success where it differs from half the final one: HIQL seed 0 on scene peaks early.
MIDWAY_SCORES = {("hiql", SCENE, "default", 0): 0.55}
# This run evaluated at step 400 instead of 500.
OFF_SCHEDULE = ("hiqc", ANTMAZE, "default", 1)


def task_values(score: float) -> list[float]:
    """Five per-task rates whose mean is `score` (up to float rounding)."""
    return [score + 0.02, score - 0.02, score + 0.01, score - 0.01, score] if 0.02 <= score <= 0.98 else [score] * 5


def run_score(score: float) -> float:
    """What the dashboards compute for a run: the mean of its five task metrics."""
    return float(np.mean(task_values(score)))


def log_run(
    client,
    experiment_id,
    method,
    env,
    seed,
    scores_by_step,
    *,
    status="FINISHED",
    variant="default",
    axes=None,
    failure=None,
    sweep="unit-sweep",
    log_spec=True,
):
    """One run with exactly the tags, params, metrics and artifacts of docs/tracking.md."""
    overrides = {} if variant == "default" else dict([variant.split("=")])
    overrides_json = json.dumps(overrides, sort_keys=True)
    tags = hiqc_tags(
        sweep=sweep,
        method=method,
        env=env,
        seed=seed,
        key=hashlib.sha256(f"{sweep}{method}{env}{seed}{overrides_json}".encode()).hexdigest()[:16],
        variant=variant,
        overrides=overrides,
        axes=axes or {},
        git_commit="abc1234",
        versions={"jax": "0.7.2", "mlflow": "3.18.0", "hiqc": "0.1.0"},
    )
    if failure:
        tags[FAILURE_TAG] = failure
    suffix = "" if variant == "default" else f"/{variant}"
    run_id = client.create_run(experiment_id, tags=tags, run_name=f"{method}/{env}/s{seed}{suffix}").info.run_id
    from mlflow.entities import Metric, Param

    config = {"method": method, "env": env, "seed": seed, "steps": FINAL_STEP, **overrides}

    metrics = []
    for step, score in scores_by_step.items():
        values = task_values(score)
        metrics += [Metric(key, value, 0, step) for key, value in zip(TASKS, values)]
        metrics.append(Metric(EVAL_OVERALL_METRIC, float(np.mean(values)), 0, step))
    last_step = max(scores_by_step)
    for step in range(250, last_step + 1, 250):
        metrics += [Metric(train_metric("value_loss"), 1.0 / step, 0, step), Metric(PROGRESS_METRIC, 900.0, 0, step)]
    client.log_batch(run_id, metrics=metrics, params=[Param(key, str(value)) for key, value in config.items()])
    client.log_text(run_id, json.dumps({"method": method}), CONFIG_ARTIFACT)
    if log_spec:
        client.log_text(run_id, f"name: {sweep}\nmethods: [gcbc, hiql, hiqc]\nseeds: [0, 1, 2]\n", SPEC_ARTIFACT)
    if status != "RUNNING":
        client.set_terminated(run_id, status=status)
    return run_id


def history(method, env, variant, seed, final):
    midway_step = 400 if (method, env, variant, seed) == OFF_SCHEDULE else 500
    midway = MIDWAY_SCORES.get((method, env, variant, seed), final / 2)
    return {1: 0.0, midway_step: midway, FINAL_STEP: final}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from mlflow import MlflowClient

    root = tmp_path_factory.mktemp("mlflow")
    uri = f"sqlite:///{root}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("unit-sweep", artifact_location=(root / "artifacts").as_uri())
    for (method, env, variant), scores in FINAL_SCORES.items():
        axes = {"chunk_size": variant.split("=")[1]} if variant.startswith("chunk_size") else None
        for seed, final in scores.items():
            log_run(
                client,
                experiment_id,
                method,
                env,
                seed,
                history(method, env, variant, seed, final),
                variant=variant,
                axes=axes,
            )
    log_run(client, experiment_id, "gcbc", ANTMAZE, 2, {1: 0.0, 500: 0.2}, status="RUNNING")
    log_run(
        client,
        experiment_id,
        "hiqc",
        SCENE,
        2,
        {1: 0.0, 500: 0.3},
        status="FAILED",
        failure="loss became NaN at step 600",
    )
    client.create_run(experiment_id, run_name="someone's notebook run")  # no hiqc tags

    no_finished = client.create_experiment("nothing-finished", artifact_location=(root / "a2").as_uri())
    log_run(client, no_finished, "gcbc", ANTMAZE, 0, {1: 0.0}, status="RUNNING", sweep="nothing-finished")
    log_run(client, no_finished, "gcbc", ANTMAZE, 1, {1: 0.0}, status="FAILED", sweep="nothing-finished")

    broken = client.create_experiment("metric-missing", artifact_location=(root / "a3").as_uri())
    log_run(client, broken, "gcbc", ANTMAZE, 0, {1: 0.1, FINAL_STEP: 0.5}, sweep="metric-missing")
    bad_id = log_run(client, broken, "gcbc", ANTMAZE, 1, {1: 0.1}, sweep="metric-missing")
    client.delete_run(bad_id)  # soft-deleted runs are not read
    bad = client.create_run(
        broken,
        tags={
            METHOD_TAG: "gcbc",
            ENV_TAG: ANTMAZE,
            SEED_TAG: "2",
            VARIANT_TAG: "default",
            SWEEP_TAG: "metric-missing",
        },
        run_name=f"gcbc/{ANTMAZE}/s2",
    ).info.run_id
    for key in TASKS[:2] + TASKS[3:]:  # eval/task3_success never logged
        client.log_metric(bad, key, 0.5, step=FINAL_STEP)
    client.set_terminated(bad, status="FINISHED")

    duplicated = client.create_experiment("duplicated", artifact_location=(root / "a4").as_uri())
    for sweep in ("first", "second"):
        log_run(client, duplicated, "gcbc", ANTMAZE, 0, {FINAL_STEP: 0.5}, sweep=sweep, log_spec=sweep == "first")
    return uri


@pytest.fixture(scope="module")
def report_dir(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert cli.main(["report", "--experiment", "unit-sweep", "--tracking-uri", store, "--out", str(out)]) == 0
    return out


def scipy_ci(scores):
    if len(set(scores)) == 1:
        return scores[0], scores[0]
    result = stats.bootstrap(
        (np.array(scores),),
        np.mean,
        n_resamples=R,
        confidence_level=0.95,
        method="percentile",
        random_state=np.random.default_rng(0),
    )
    return result.confidence_interval.low, result.confidence_interval.high


def read_cells(report_dir):
    with open(report_dir / "cells.csv", newline="") as handle:
        return {(row["env"], row["method"], row["variant"]): row for row in csv.DictReader(handle)}


def test_markdown_table_has_the_expected_cells_and_bolding(report_dir):
    lines = (report_dir / "table.md").read_text().splitlines()
    assert lines[:5] == [
        "| Task | GCBC | HIQL | HiQC |",
        "|---|---|---|---|",
        "| antmaze-large | 32 [30,34] (n=2) | **80 [79,81]** | **80 [80,80]** |",
        "| scene-play | 12 [10,14] | 45 [40,50] (n=2) | **65 [60,70] (n=2)** |",
        "| **Overall** | 22 [20,24] | 63 [60,65] | **73 [70,75]** |",
    ]


def test_csv_and_latex_tables_have_the_same_cells(report_dir):
    rows = list(csv.reader((report_dir / "table.csv").read_text().splitlines()))
    assert rows == [
        ["Task", "GCBC", "HIQL", "HiQC"],
        ["antmaze-large", "32 [30,34] (n=2)", "80 [79,81]", "80 [80,80]"],
        ["scene-play", "12 [10,14]", "45 [40,50] (n=2)", "65 [60,70] (n=2)"],
        ["Overall", "22 [20,24]", "63 [60,65]", "73 [70,75]"],
    ]
    tex = (report_dir / "table.tex").read_text()
    assert r"antmaze-large & 32 [30,34] (n=2) & \textbf{80 [79,81]} & \textbf{80 [80,80]} \\" in tex
    assert r"Overall & 22 [20,24] & 63 [60,65] & \textbf{73 [70,75]} \\" in tex
    assert r"\begin{tabular}{lccc}" in tex and r"\toprule" in tex


def test_cell_means_and_intervals_equal_scipys_percentile_bootstrap(report_dir):
    cells = read_cells(report_dir)
    for (method, env, variant), scores in FINAL_SCORES.items():
        row = cells[(env, method, variant)]
        expected = [run_score(score) for score in scores.values()]
        assert float(row["mean"]) == pytest.approx(np.mean(expected), abs=1e-12)
        assert (float(row["ci_low"]), float(row["ci_high"])) == pytest.approx(scipy_ci(expected), abs=1e-12)
        assert row["seeds"] == " ".join(map(str, scores))


def test_overall_is_the_mean_of_task_means_with_a_stratified_interval(report_dir):
    cells = read_cells(report_dir)
    hiqc = [[run_score(s) for s in FINAL_SCORES[("hiqc", env, "default")].values()] for env in (ANTMAZE, SCENE)]
    overall = cells[("Overall", "hiqc", "default")]
    assert float(overall["mean"]) == pytest.approx(np.mean([np.mean(task) for task in hiqc]))
    # antmaze is constant (0.80), so the interval is (0.80 + scene's interval) / 2.
    low, high = scipy_ci(hiqc[1])
    assert float(overall["ci_low"]) == pytest.approx((0.80 + low) / 2)
    assert float(overall["ci_high"]) == pytest.approx((0.80 + high) / 2)


def test_running_failed_and_missing_runs_are_counted_not_averaged(report_dir):
    cells = read_cells(report_dir)
    gcbc_antmaze = cells[(ANTMAZE, "gcbc", "default")]
    assert (gcbc_antmaze[USED], gcbc_antmaze[RUNNING], gcbc_antmaze["expected_seeds"]) == ("2", "1", "3")
    assert cells[(SCENE, "hiqc", "default")][FAILED] == "1"
    assert cells[(SCENE, "hiql", "default")][MISSING] == "1"
    assert cells[(ANTMAZE, "hiqc", "policy=gaussian")]["expected_seeds"] == "2"  # a variant's own seeds
    markdown = (report_dir / "table.md").read_text()
    assert "Runs: 18 expected; 15 used, 1 running, 1 failed, 1 missing." in markdown
    assert "10000 resamples" in markdown and "cells marked n=" in markdown
    page = (report_dir / "report.html").read_text()
    assert "loss became NaN at step 600" in page
    assert "have no hiqc.method/env/seed tags" in page
    assert "Missing runs" in page


def test_report_has_figures_as_png_and_svg_embedded_without_network(report_dir):
    for stem in ("aggregate", "improvement", "learning_curves", "sensitivity_chunk_size", "policy_ablation"):
        assert (report_dir / "plots" / f"{stem}.png").stat().st_size > 1000
        assert (report_dir / "plots" / f"{stem}.svg").read_text().lstrip().startswith("<?xml")
    page = (report_dir / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == 5
    assert "http://" not in page.replace("http://www.w3.org", "") and "https://" not in page
    assert "name: unit-sweep" in page and "abc1234" in page and "3.18.0 (23)" in page
    assert not list(report_dir.glob(".report-partial-*"))


def test_per_goal_tables_hold_each_tasks_success_over_the_main_tables_runs(report_dir):
    from dashboards.bootstrap import Estimate
    from dashboards.tables import format_estimate

    def cell(method, env, variant, goal):
        scores = [task_values(score)[goal] for score in FINAL_SCORES[(method, env, variant)].values()]
        text = format_estimate(Estimate(float(np.mean(scores)), *scipy_ci(scores)))
        return text if len(scores) == 3 else f"{text} (n={len(scores)})"

    goals = (report_dir / "goals.md").read_text()
    scene = goals[goals.index("### scene-play") :].splitlines()
    assert scene[2:4] == ["| Goal | GCBC | HIQL | HiQC |", "|---|---|---|---|"]
    for goal in range(5):
        row = scene[4 + goal].replace("**", "").split(" | ")
        assert row[0] == f"| task{goal + 1}"
        assert row[1:] == [
            cell("gcbc", SCENE, "default", goal),
            cell("hiql", SCENE, "default", goal),
            cell("hiqc", SCENE, "default", goal) + " |",
        ]
    main = (report_dir / "table.md").read_text().splitlines()[3]  # scene-play in the main table
    assert scene[9] == "| **Overall** | " + main.split(" | ", 1)[1].replace(" (n=2)", "")  # the same numbers
    assert "Runs: 9 expected; 7 used, 1 failed, 1 missing." in scene
    assert "The paper prints no per-goal values." in goals
    rows = list(csv.reader((report_dir / "goals.csv").read_text().splitlines()))
    assert rows[0] == ["env", "Goal", "GCBC", "HIQL", "HiQC"] and rows[1][:3] == [
        ANTMAZE,
        "task1",
        cell("gcbc", ANTMAZE, "default", 0),
    ]
    tex = (report_dir / "goals.tex").read_text()
    assert tex.count(r"\begin{table}") == 2 and r"\label{tab:goals-scene-play-v0}" in tex
    page = (report_dir / "report.html").read_text()
    assert page.count("<h3>scene-play</h3>") == 1 and 'id="goals"' in page


def test_variants_table_puts_ablation_and_grid_next_to_the_default(report_dir):
    page = (report_dir / "report.html").read_text()
    variants = page[page.index('id="variants"') : page.index('id="aggregate-metrics"')]
    assert "HiQC (policy=gaussian)" in variants and "HiQC (chunk_size=10)" in variants
    assert "<strong>65 [60,70] (n=2)</strong>" in variants  # HiQC's default beats both grid points on scene


def test_runs_are_read_page_by_page(store, monkeypatch):
    from orchestration import store_reads

    monkeypatch.setattr(store_reads, "RUNS_PAGE_SIZE", 4)
    paged = load_runs("unit-sweep", store)
    assert len(paged.runs) == 23 and len({run.run_id for run in paged.runs}) == 23
    assert len(paged.untagged_run_ids) == 1


def test_best_step_is_optimistic_and_says_so(store):
    table = build_table(load_runs("unit-sweep", store), "best")
    hiql_scene = table.cell(SCENE, Column("hiql"))
    assert hiql_scene.scores == pytest.approx((run_score(0.55), run_score(0.50)))
    assert hiql_scene.steps == (500, FINAL_STEP)
    from dashboards.tables import caption

    assert "optimistic" in caption(table)


def test_exact_step_counts_runs_without_it_as_no_eval(store):
    table = build_table(load_runs("unit-sweep", store), 500)
    hiqc_antmaze = table.cell(ANTMAZE, Column("hiqc"))
    assert hiqc_antmaze.seeds == (0, 2)
    assert hiqc_antmaze.status_counts[NO_EVAL] == 1
    assert any("no evaluation at step 500" in issue.detail for issue in table.issues)


def test_compare_prints_per_task_differences_with_scipy_intervals(store, capsys):
    table = build_table(load_runs("unit-sweep", store))
    comparison = compare_columns(table, Column("hiqc"), Column("gcbc"))
    a = np.array([run_score(s) for s in FINAL_SCORES[("hiqc", SCENE, "default")].values()])
    b = np.array([run_score(s) for s in FINAL_SCORES[("gcbc", SCENE, "default")].values()])
    expected = stats.bootstrap(
        (a, b),
        lambda x, y, axis: x.mean(axis) - y.mean(axis),
        n_resamples=R,
        method="percentile",
        random_state=np.random.default_rng(0),
    ).confidence_interval
    scene = comparison.tasks[1]
    assert scene.difference.value == pytest.approx(a.mean() - b.mean())
    assert (scene.difference.low, scene.difference.high) == pytest.approx((expected.low, expected.high))

    assert cli.main(["compare", "--experiment", "unit-sweep", "--tracking-uri", store, "--methods", "hiqc,gcbc"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["Task", "HiQC", "GCBC", "HiQC", "-", "GCBC"]
    assert lines[2].split()[:5] == ["antmaze-large", "80", "[80,80]", "32", "[30,34]"]
    assert lines[3].split()[-3:] == ["+53", f"[+{round(100 * expected.low)},+{round(100 * expected.high)}]", "*"]
    assert lines[4].startswith("Overall (2 tasks)")


def test_compare_rejects_an_unknown_method(store, capsys):
    argv = ["compare", "--experiment", "unit-sweep", "--tracking-uri", store, "--methods", "hiqc,nope"]
    assert cli.main(argv) == 2
    assert capsys.readouterr().err.strip() == (
        "hiqc compare: error: method 'nope' has no default runs in this sweep (methods: gcbc, hiql, hiqc)"
    )


@pytest.mark.parametrize(
    "experiment, uri_of, extra, message",
    [
        ("no-such-sweep", lambda store: store, [], "no MLflow experiment named 'no-such-sweep'"),
        (
            "unit-sweep",
            lambda store: "sqlite:////nonexistent/mlflow.db",
            [],
            "no MLflow database at /nonexistent/mlflow.db",
        ),
        (
            "unit-sweep",
            lambda store: "http://127.0.0.1:9",
            [],
            "tracking URI: no MLflow tracking server answers at http://127.0.0.1:9 (Connection refused)",
        ),
        (
            "unit-sweep",
            lambda store: store,
            ["--sweep", "other"],
            "no hiqc runs in experiment 'unit-sweep' for sweep 'other'",
        ),
        (
            "nothing-finished",
            lambda store: store,
            [],
            "no FINISHED run of experiment 'nothing-finished' has an evaluation at step final (1 running, 1 failed)",
        ),
        ("metric-missing", lambda store: store, [], "is FINISHED but has no eval/task3_success"),
        (
            "duplicated",
            lambda store: store,
            [],
            "one run per method, env, seed and variant is expected (pick one sweep with --sweep)",
        ),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(store, tmp_path, capsys, experiment, uri_of, extra, message):
    out = tmp_path / "out"
    argv = ["report", "--experiment", experiment, "--tracking-uri", uri_of(store), "--out", str(out), *extra]
    assert cli.main(argv) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("hiqc report: error: ") and message in error
    assert not out.exists()


def test_one_sweep_of_a_shared_experiment_can_be_picked(store):
    sweep = load_runs("duplicated", store, sweep="second")
    assert [run.sweep for run in sweep.runs] == ["second"]
    assert sweep.specs == {} and "spec.yaml of run" in sweep.spec_problems["second"]
    assert load_runs("duplicated", store, sweep="first").specs["first"].startswith("name: first")


def test_final_step_must_be_the_runs_last_step():
    from dashboards.aggregate import select_score
    from dashboards.fetch import RunRecord

    evals = {key: ((1, 0.1), (500, 0.4)) for key in EVAL_TASK_METRICS}
    run = RunRecord(
        run_id="r",
        name="gcbc/x/s0",
        status="FINISHED",
        sweep="s",
        method="gcbc",
        env="x",
        seed=0,
        variant="default",
        axes={},
        git_commit=None,
        versions={},
        failure=None,
        last_steps={**{key: 500 for key in evals}, PROGRESS_METRIC: 1000},
        histories=evals,
    )
    assert select_score(run, "final") == "last evaluation at step 500, before the run's last step 1000"
    assert select_score(run, "best") == (500, pytest.approx(0.4))
    assert select_score(run, 1) == (1, pytest.approx(0.1))


def test_a_failed_render_leaves_the_previous_report_and_no_partial_files(store, report_dir, tmp_path, monkeypatch):
    from dashboards import report

    out = tmp_path / "out"
    shutil.copytree(report_dir, out)
    before = {path.relative_to(out): path.read_bytes() for path in out.rglob("*") if path.is_file()}

    def disk_full(*args):
        raise OSError("No space left on device")

    monkeypatch.setattr(report, "save_figure", disk_full)
    with pytest.raises(OSError):
        report.write_report(load_runs("unit-sweep", store), out, n_resamples=200)
    assert {path.relative_to(out): path.read_bytes() for path in out.rglob("*") if path.is_file()} == before
    assert not list(out.glob(".report-partial-*"))


def test_demo_sweep_follows_the_tracking_contract(store):
    from dashboards.demo import DemoSweep, write_demo_sweep

    demo = DemoSweep(
        experiment="demo",
        methods=("gcbc", "hiqc"),
        envs=(SCENE,),
        seeds=(0, 1),
        eval_every=500_000,
        log_every=500_000,
        running=(("gcbc", SCENE, 1),),
        failed=(),
        missing=(("hiqc", SCENE, 1),),
    )
    write_demo_sweep(store, demo)
    sweep = load_runs("demo", store)
    assert {run.variant for run in sweep.runs} == {
        "default",
        "policy=gaussian",
        "chunk_size=1",
        "chunk_size=5",
        "chunk_size=10",
        "chunk_size=25",
        "subgoal_steps=10",
        "subgoal_steps=25",
        "subgoal_steps=50",
        "subgoal_steps=100",
    }
    assert {run.axes.get("chunk_size") for run in sweep.runs} == {None, "1", "5", "10", "25"}
    assert sweep.specs["demo"].startswith("# synthetic demo sweep")
    table = build_table(sweep, n_resamples=200)
    assert table.cell(SCENE, Column("gcbc")).status_counts[RUNNING] == 1
    assert table.cell(SCENE, Column("hiqc")).missing_seeds == (1,)


def test_subcommands_plug_into_an_argparse_parser():
    import argparse

    parser = argparse.ArgumentParser(prog="hiqc")
    cli.add_subcommands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["report", "--experiment", "e", "--step", "5000"])
    assert (args.func, args.step, args.tracking_uri) == (cli.run_report, 5000, None)
    assert parser.parse_args(["compare", "--experiment", "e", "--methods", "a,b", "--step", "best"]).step == "best"
    with pytest.raises(SystemExit):
        parser.parse_args(["report", "--experiment", "e", "--step", "last"])


def test_module_runs_standalone_with_one_line_errors(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "dashboards.cli",
            "report",
            "--experiment",
            "x",
            "--tracking-uri",
            f"sqlite:///{tmp_path}/absent.db",
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
        timeout=120,
    )
    assert result.returncode == 2
    assert (
        result.stderr == f"hiqc report: error: no MLflow database at {tmp_path}/absent.db "
        f"(tracking URI sqlite:///{tmp_path}/absent.db)\n"
    )


def test_the_export_rebuilds_table_md_byte_for_byte_and_holds_rliables_score_matrices(store, tmp_path):
    from dashboards.export import table_from_export
    from dashboards.tables import to_markdown

    out, export = tmp_path / "report", tmp_path / "export"
    argv = ["report", "--experiment", "unit-sweep", "--tracking-uri", store, "--out", str(out), "--export", str(export)]
    assert cli.main(argv) == 0
    assert to_markdown(table_from_export(export)) == (out / "table.md").read_text()

    with open(export / "scores.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    finished = sum(len(scores) for scores in FINAL_SCORES.values())  # three evaluations of five tasks each
    assert len(rows) == finished * 3 * 5
    hiql = [row for row in rows if (row["method"], row["env"], row["seed"]) == ("hiql", SCENE, "0")]
    assert [(row["task"], row["step"]) for row in hiql[:3]] == [("task1", "1"), ("task1", "500"), ("task1", "1000")]
    assert float(hiql[2]["success"]) == task_values(0.40)[0]

    matrices = np.load(export / "scores.npz")
    assert sorted(matrices.files) == ["gcbc", "hiqc", "hiql"]
    hiql_scores = matrices["hiql"]  # seeds 0, 1, 2 x antmaze-large, scene-play; seed 2 has no scene run
    assert hiql_scores.shape == (3, 2) and np.isnan(hiql_scores[2, 1])
    expected = [run_score(FINAL_SCORES[("hiql", ANTMAZE, "default")][seed]) for seed in range(3)]
    assert hiql_scores[:, 0] == pytest.approx(expected, abs=1e-15)
    assert json.loads((export / "export.json").read_text())["npz_tasks"] == [ANTMAZE, SCENE]


def test_an_export_directory_that_holds_anything_is_refused_and_replaced_with_force(store, tmp_path, capsys):
    out, export = tmp_path / "report", tmp_path / "export"
    export.mkdir()
    (export / "mine.txt").write_text("keep me")
    argv = ["report", "--experiment", "unit-sweep", "--tracking-uri", store, "--out", str(out), "--export", str(export)]
    assert cli.main(argv) == 2
    error = capsys.readouterr().err
    assert error == f"hiqc report: error: --export: {export} exists and is not empty; give a new or empty " + (
        "directory, or --force to replace it\n"
    )
    assert not out.exists() and (export / "mine.txt").read_text() == "keep me"

    assert cli.main([*argv, "--force"]) == 0
    assert sorted(path.name for path in export.iterdir()) == ["export.json", "runs.csv", "scores.csv", "scores.npz"]
    assert sorted(path.name for path in tmp_path.iterdir()) == ["export", "report"]  # nothing left beside it

    assert cli.main(["report", "--experiment", "unit-sweep", "--tracking-uri", store, "--force"]) == 2
    assert "--force replaces an --export directory" in capsys.readouterr().err


def test_the_step_text_of_a_table_without_a_finished_run():
    """An environment whose runs all failed still gets its per-goal table, whose caption names no step."""
    from types import SimpleNamespace

    from dashboards.tables import step_text

    assert step_text(SimpleNamespace(step="final", selected_steps=())) == (
        "the final evaluation of each run (no run finished)"
    )
    assert "(step 1,000)" in step_text(SimpleNamespace(step="final", selected_steps=(1000,)))
