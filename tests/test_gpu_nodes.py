"""GPU nodes as users have them, checked on this CPU machine: `bench/gpu.sh` runs against the Python it is
given and refuses on a machine where JAX sees no GPU, writing nothing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_gpu_benchmark_refuses_in_one_line_where_jax_sees_no_gpu():
    import jax

    results = REPO / "bench" / "results"
    before = sorted(path.name for path in results.iterdir())
    env = {**os.environ, "PYTHON": sys.executable, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run(["bash", "bench/gpu.sh"], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stdout == "" and done.stderr.count("\n") == 1, done.stdout + done.stderr
    assert done.stderr.startswith("bench/gpu.sh: on node ") and f"JAX {jax.__version__} " in done.stderr
    assert "runs on its cpu backend, not a GPU" in done.stderr, done.stderr
    assert sorted(path.name for path in results.iterdir()) == before  # no gpu/ directory, no gpu.json

    # A Python without the project: one line naming it, nothing installed.
    env["PYTHON"] = "/usr/bin/false"
    done = subprocess.run(["bash", "bench/gpu.sh"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr == (
        "bench/gpu.sh: /usr/bin/false cannot import hiqc and jax; install the project first (scripts/setup.sh) "
        "or set PYTHON\n"
    ), done.stderr
