"""What JAX runs on in this process: the versions of Python, JAX, jaxlib and JAX's CUDA plugin, its backend
and devices, the GPU's driver; and the refusal of a run that asked for a GPU where JAX sees none (a
CPU-only JAX on a GPU node trains silently, at a small fraction of the speed).

`hiqc train --require-gpu`, a sweep trial with `resources.gpu > 0`, `hiqc doctor` and `bench/gpu.sh` all
read these from here.
"""

from __future__ import annotations

import platform
import socket
import subprocess
from importlib import metadata
from pathlib import Path

from hiqc.errors import HiqcError

# JAX's names for a GPU backend (`jax.default_backend()`, a device's `platform`).
GPU_BACKENDS = ("gpu", "cuda", "rocm")
# The distributions of JAX's CUDA plugins (the `gpu` and `gpu-cuda13` extras bring one of them).
CUDA_PLUGINS = ("jax-cuda12-plugin", "jax-cuda13-plugin")
INSTALL_GPU_JAX = (
    "install JAX's CUDA wheels on it: pip install -e '.[gpu]' (CUDA 12) or '.[gpu-cuda13]' (CUDA 13), or "
    "keep the node's own with scripts/setup.sh --use-system-jax; `hiqc doctor` checks it"
)
NVIDIA_DRIVER_FILE = Path("/proc/driver/nvidia/version")


class NoGpuError(HiqcError):
    """A run asked for a GPU and JAX in its process sees none. Raised before anything trains; retrying on
    the same node cannot help."""


def node_name() -> str:
    """This machine as a one-line error names it: its host name."""
    return socket.gethostname()


def installed_version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def cuda_plugin() -> str | None:
    """`jax-cuda12-plugin 0.10.2` (the first installed of `CUDA_PLUGINS`), or None."""
    for distribution in CUDA_PLUGINS:
        if (version := installed_version(distribution)) is not None:
            return f"{distribution} {version}"
    return None


def versions() -> dict[str, str]:
    """Python's, JAX's, jaxlib's and the CUDA plugin's versions ("none" for a package not installed)."""
    return {
        "python": platform.python_version(),
        "jax": installed_version("jax") or "none",
        "jaxlib": installed_version("jaxlib") or "none",
        "cuda_plugin": cuda_plugin() or "none",
    }


def default_backend() -> str:
    """JAX's default backend, or why it has none (a requested platform that cannot start, say), in one line."""
    import jax

    try:
        return jax.default_backend()
    except RuntimeError as err:
        return f"none ({' '.join(str(err).split())})"


def gpu_problem() -> str | None:
    """Why JAX in this process would not train on a GPU, or None when its default backend is one."""
    backend = default_backend()
    if backend in GPU_BACKENDS:
        return None
    found = versions()
    return (
        f"JAX {found['jax']} (jaxlib {found['jaxlib']}, CUDA plugin {found['cuda_plugin']}) runs on its "
        f"{backend} backend, not a GPU"
    )


def require_gpu(source: str, node: str | None = None) -> None:
    """Raise NoGpuError (one line: `source`, the node, JAX's versions and backend, what to install) unless JAX
    trains on a GPU here; `node` names this machine (default: its host name)."""
    if (problem := gpu_problem()) is not None:
        raise NoGpuError(f"{source}: on node {node or node_name()}, {problem}; {INSTALL_GPU_JAX}")


def nvidia_driver() -> str | None:
    """The NVIDIA driver's version (nvidia-smi's, else the kernel module's), or None without one."""
    try:
        done = subprocess.run(
            ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        if done.returncode == 0 and done.stdout.strip():
            return done.stdout.splitlines()[0].strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    if NVIDIA_DRIVER_FILE.is_file():
        # "NVRM version: NVIDIA UNIX x86_64 Kernel Module  550.54.15  ..."
        words = NVIDIA_DRIVER_FILE.read_text().split()
        return next((word for word in words if word[:1].isdigit() and "." in word), None)
    return None


def device_record() -> dict:
    """What a benchmark records of the machine it ran on: JAX's devices, the driver and the versions."""
    import jax

    devices = jax.devices()
    return {
        **versions(),
        "node": node_name(),
        "backend": default_backend(),
        "device": devices[0].device_kind,
        "device_count": len(devices),
        "driver": nvidia_driver() or "none",
    }
