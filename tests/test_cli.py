"""The `hiqc` command: resolved configs, and bad input as one line with exit status 2, nothing written."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hiqc.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_config_prints_resolved_per_domain_values(capsys):
    code, out, _ = run(
        capsys, "config", "--method", "hiql", "--env", "humanoidmaze-giant-navigate-v0", "--set", "seed=3"
    )
    config = json.loads(out)
    assert code == 0
    assert (config["subgoal_steps"], config["expectile"], config["seed"], config["discount"]) == (100, 0.7, 3, 0.99)
    _, out, _ = run(capsys, "config", "--method", "hiql", "--env", "cube-triple-play-v0")
    assert json.loads(out)["subgoal_steps"] == 10


@pytest.mark.parametrize(
    "argv, message",
    [
        (["config", "--method", "nope", "--env", "pointmaze-large-navigate-v0"], "unknown method 'nope'"),
        (["config", "--method", "gcbc", "--env", "pointmaze-huge-navigate-v0"], "unknown dataset id"),
        (
            ["config", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--set", "learning_rate=1"],
            "unknown config key 'learning_rate'",
        ),
        (
            ["config", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--set", "batch_size=big"],
            "'batch_size': expected an integer",
        ),
        (
            ["config", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--set", "lr=[1]"],
            "'lr': expected a number",
        ),
        (
            ["config", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--set", "eval_at_start=3"],
            "'eval_at_start': expected true or false",
        ),
        (
            ["config", "--method", "hiql", "--env", "pointmaze-large-navigate-v0", "--set", "subgoal_steps=0"],
            "'subgoal_steps'",
        ),
        (
            ["config", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--set", "value_p_cur=0.9"],
            "sum to 1",
        ),
        (
            ["config", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--set", "eval_every=7"],
            "multiple of 'log_every'",
        ),
        (
            ["config", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--set", "steps=-5"],
            "'steps' must be >= 1",
        ),
    ],
)
def test_bad_config_is_one_line_exit_2(capsys, argv, message):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert message in err and err.count("\n") == 1


def test_train_with_bad_dataset_file_writes_nothing(capsys, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "pointmaze-medium-navigate-v0.npz").write_bytes(b"")
    np.savez(data / "pointmaze-medium-navigate-v0-val.npz", observations=np.zeros((3, 2)))
    out_dir = tmp_path / "run"
    code, _, err = run(
        capsys,
        "train",
        "--method",
        "gcbc",
        "--env",
        "pointmaze-medium-navigate-v0",
        "--dataset-dir",
        str(data),
        "--out",
        str(out_dir),
    )
    assert code == 2 and "pointmaze-medium-navigate-v0.npz" in err and err.count("\n") == 1
    assert not out_dir.exists()


def test_missing_dataset_names_file_place_and_generate_command(capsys, tmp_path):
    code, _, err = run(
        capsys, "train", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--dataset-dir", str(tmp_path)
    )
    assert code == 2
    assert f"pointmaze-large-navigate-v0.npz not found in {tmp_path}" in err
    assert "hiqc data generate pointmaze-large-navigate-v0" in err
    code, _, err = run(
        capsys, "train", "--method", "gcbc", "--env", "antmaze-large-navigate-v0", "--dataset-dir", str(tmp_path)
    )
    assert code == 2 and "published OGBench data" in err


def test_train_require_gpu_on_the_cpu_is_one_line_exit_2(capsys, tmp_path, pointmaze_dir):
    """This machine has no GPU: the run is refused with JAX's version and backend and what to install."""
    import jax

    out_dir = tmp_path / "run"
    argv = ["train", "--method", "gcbc", "--env", "pointmaze-medium-navigate-v0", "--dataset-dir", str(pointmaze_dir)]
    code, out, err = run(capsys, *argv, "--out", str(out_dir), "--require-gpu")
    assert code == 2 and out == "" and err.count("\n") == 1, out + err
    assert err.startswith("hiqc: error: --require-gpu: on node ") and f"JAX {jax.__version__} " in err, err
    assert "runs on its cpu backend, not a GPU" in err and "'.[gpu]'" in err and "'.[gpu-cuda13]'" in err, err
    assert not out_dir.exists()


def test_train_end_to_end_prints_success_and_writes_outputs(capsys, tmp_path, pointmaze_dir):
    out_dir = tmp_path / "run"
    code, out, err = run(
        capsys,
        "train",
        "--method",
        "gcbc",
        "--env",
        "pointmaze-medium-navigate-v0",
        "--dataset-dir",
        str(pointmaze_dir),
        "--steps",
        "50",
        "--eval-every",
        "50",
        "--eval-episodes",
        "1",
        "--set",
        "log_every=50",
        "--set",
        "checkpoint_every=50",
        "--set",
        "hidden_dims=[16]",
        "--set",
        "batch_size=32",
        "--out",
        str(out_dir),
    )
    assert code == 0 and "final success: overall" in out
    # The progress bar (tqdm, on stderr): steps of the total, the trainer's steps/s, the last evaluation.
    assert "50/50" in err and "steps/s" in err and "eval=" in err and "at 50" in err, err
    assert (out_dir / "checkpoint" / "checkpoint.msgpack").exists()
    kinds = [json.loads(line)["kind"] for line in (out_dir / "metrics.jsonl").read_text().splitlines()]
    assert kinds == ["train", "eval"]


def test_exponent_floats_parse_as_numbers(capsys):
    code, out, _ = run(capsys, "config", "--method", "gcbc", "--env", "pointmaze-large-navigate-v0", "--set", "lr=3e-4")
    assert code == 0 and json.loads(out)["lr"] == 3e-4


def test_config_and_sweep_commands_start_without_importing_jax(tmp_path):
    """Resolving configs (`hiqc config`, `hiqc sweep validate|status`, the sweep driver) never imports
    an agent's module: JAX's import is most of a command's start-up, and a trial imports it anyway."""
    smoke = Path(__file__).resolve().parent.parent / "sweeps" / "smoke.yaml"
    script = (
        "import sys\n"
        "from hiqc.cli import main\n"
        f"codes = (main(['config', '--method', 'hiqc', '--env', 'cube-triple-play-v0']), "
        f"main(['sweep', 'validate', {str(smoke)!r}]), "
        f"main(['sweep', 'status', 'nothing-here', '--storage', {str(tmp_path)!r}]))\n"
        "print(codes, sorted(name for name in ('jax', 'flax', 'optax') if name in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.stdout.splitlines()[-1] == "(0, 0, 2) []", result.stdout[-2000:] + result.stderr[-2000:]
