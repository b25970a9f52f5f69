"""GPU nodes as users have them, checked on this CPU machine: an offline install from a wheelhouse (built
for this machine's Python and platform, installed into a fresh venv with the network cut off), `hiqc
doctor`'s one line for a cluster it cannot reach, and `bench/gpu.sh`, which runs against the Python it
is given and refuses on a machine where JAX sees no GPU, writing nothing."""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.local_cluster import BIN, free_port, isolation_problem

REPO = Path(__file__).resolve().parent.parent
# Kept between runs: a second build downloads only what changed.
WHEELHOUSE = Path("~/.cache/hiqc/test-wheelhouse").expanduser() / f"cp{sys.version_info.major}{sys.version_info.minor}"


def this_platform() -> str:
    """This machine's newest manylinux tag, from its glibc."""
    glibc = os.confstr("CS_GNU_LIBC_VERSION") or ""
    if not glibc.startswith("glibc "):
        pytest.skip(f"not a glibc system ({glibc or 'unknown C library'}): no manylinux tag")
    minor = glibc.split()[1].split(".")[1]
    return f"manylinux_2_{minor}_{platform.machine()}"


def offline_env() -> dict[str, str]:
    """This environment without pip's settings of this machine (its extra indexes and find-links): only
    the wheelhouse is offered. Bytecode is not compiled, which only makes the install shorter. The venv
    is made by the Python the wheelhouse is built for (this one's)."""
    env = {key: value for key, value in os.environ.items() if not key.startswith(("PIP_", "VIRTUAL_ENV"))}
    python = Path(sys.base_prefix) / "bin" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    return {**env, "PIP_CONFIG_FILE": os.devnull, "PIP_NO_COMPILE": "1", "PYTHON": str(python)}


def checkout_copy(directory: Path) -> Path:
    """The project's files (tracked, and new ones not ignored) copied to `directory`, without a venv."""
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.decode()
    for name in filter(None, listed.split("\0")):
        source = REPO / name
        if source.is_file():
            (directory / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, directory / name)
    return directory


def offline(command: list[str]) -> list[str]:
    """`command` in a network namespace of its own (no network at all), where this machine allows it."""
    return command if isolation_problem() else ["unshare", "--net", "--", *command]


@pytest.fixture(scope="module")
def wheelhouse() -> Path:
    reachable = subprocess.run(
        [str(BIN / "python"), "-m", "pip", "index", "versions", "pip", "--retries", "0", "--timeout", "15"],
        capture_output=True,
        timeout=120,
    )
    if reachable.returncode != 0:
        pytest.skip("the package registry cannot be reached: no wheelhouse can be built")
    built = subprocess.run(
        ["bash", "scripts/wheelhouse.sh", "--python", platform.python_version().rsplit(".", 1)[0]]
        + ["--platform", this_platform(), "--cuda", "none", "--out", str(WHEELHOUSE)],
        cwd=REPO,
        env={**os.environ, "PYTHON": str(BIN / "python")},
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert built.returncode == 0, built.stdout + built.stderr[-3000:]
    assert built.stdout.startswith("wheelhouse: ") and (WHEELHOUSE / "extra").read_text() == "\n", built.stdout
    return WHEELHOUSE


@pytest.mark.slow
def test_an_offline_install_from_a_wheelhouse_runs_and_a_missing_wheel_is_one_line(tmp_path, wheelhouse):
    """Offline, from a wheelhouse lacking one wheel, setup names it in one line; from the whole
    wheelhouse, in the same checkout (as a user would run it again), it installs and `hiqc` runs."""
    lacking = tmp_path / "lacking"
    lacking.mkdir()
    for path in wheelhouse.iterdir():
        if not path.name.startswith("tqdm-"):
            (lacking / path.name).symlink_to(path)
    project = checkout_copy(tmp_path / "project")

    def setup(directory: Path) -> subprocess.CompletedProcess:
        return subprocess.run(
            offline(["bash", "scripts/setup.sh", "--wheelhouse", str(directory)]),
            cwd=project,
            env=offline_env(),
            capture_output=True,
            text=True,
            timeout=1200,
        )

    refused = setup(lacking)
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1, refused.stdout + refused.stderr
    assert refused.stderr.startswith(f"setup: the wheelhouse {lacking} has no wheel for tqdm"), refused.stderr

    done = setup(wheelhouse)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    help_text = subprocess.run(
        [str(project / ".venv" / "bin" / "hiqc"), "--help"], capture_output=True, text=True, timeout=300
    )
    assert help_text.returncode == 0 and "doctor" in help_text.stdout and "sweep" in help_text.stdout, help_text


def test_setup_refuses_a_directory_that_is_not_a_wheelhouse(tmp_path):
    done = subprocess.run(
        ["bash", "scripts/setup.sh", "--wheelhouse", str(tmp_path)], cwd=REPO, capture_output=True, text=True
    )
    assert done.returncode == 2 and done.stderr == (
        f"setup: --wheelhouse {tmp_path} is not a wheelhouse (it has no 'extra' file); build one with "
        "scripts/wheelhouse.sh\n"
    ), done.stderr


def test_setup_use_system_jax_without_a_jax_to_keep_is_one_line(tmp_path):
    python = offline_env()["PYTHON"]
    has_jax = subprocess.run([python, "-s", "-c", "import jax"], capture_output=True).returncode == 0
    if has_jax:
        pytest.skip(f"{python} has a JAX of its own")
    project = checkout_copy(tmp_path / "project")
    env = {**offline_env(), "PYTHONNOUSERSITE": "1"}
    done = subprocess.run(
        ["bash", "scripts/setup.sh", "--use-system-jax"], cwd=project, env=env, capture_output=True, text=True
    )
    assert done.returncode == 2 and done.stderr == (
        f"setup: --use-system-jax: {python} has no JAX to keep (import jax, jaxlib fails); install one or drop "
        "the option\n"
    ), done.stdout + done.stderr


def test_doctor_with_an_address_where_nothing_answers_is_one_line_quickly():
    address = f"127.0.0.1:{free_port()}"
    started = time.monotonic()
    done = subprocess.run([str(BIN / "hiqc"), "doctor", "--address", address], capture_output=True, text=True)
    assert time.monotonic() - started < 30
    assert done.returncode == 2 and done.stdout == "" and done.stderr.count("\n") == 1, done.stdout + done.stderr
    assert done.stderr.startswith(f"hiqc: error: --address: nothing answers at {address} (Connection refused)")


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
