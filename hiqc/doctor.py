"""The checks of one machine that `hiqc doctor` runs (on this machine, or as a Ray task on each node of a
cluster): Python's, JAX's, jaxlib's and the CUDA plugin's versions, JAX's devices, a tiny jitted matmul
on each device, an OGBench environment stepped in MuJoCo, and caches that must be writable.

Each check is one line: ok and what it found, or FAIL with the problem and its fix. The checks that need
Ray or MLflow (the storage, the tracking server, the cluster) are orchestration's (`orchestration.doctor`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

from hiqc import devices
from hiqc.data.cache import unwritable_reason
from hiqc.errors import HiqcError, fail

# The environment the MuJoCo check steps: OGBench's smallest maze, built without a dataset.
MUJOCO_ENV = "pointmaze-medium-navigate-v0"
MUJOCO_STEPS = 10
MATMUL_SIZE = 256


@dataclasses.dataclass(frozen=True)
class Check:
    """One check's outcome: `text` is what it found (ok) or the problem and its fix (failed)."""

    name: str
    ok: bool
    text: str

    def line(self, where: str = "") -> str:
        return f"{'ok' if self.ok else 'FAIL':<4}  {where + ': ' if where else ''}{self.name}: {self.text}"


def checked(name: str, probe: Callable[[], str]) -> Check:
    """`probe`'s finding, or its error (a HiqcError says the problem and its fix) as a failed check."""
    try:
        return Check(name, True, probe())
    except HiqcError as err:
        return Check(name, False, " ".join(str(err).split()))
    except Exception as err:
        return Check(name, False, " ".join(f"{type(err).__name__}: {err}".split()))


def versions_found() -> str:
    found = devices.versions()
    plugin = found["cuda_plugin"]
    if plugin != "none" and plugin.split()[-1] != found["jaxlib"]:
        fail(
            f"{plugin} does not match jaxlib {found['jaxlib']}; install the plugin of jaxlib's version "
            f"(pip install -e '.[gpu]' or '.[gpu-cuda13]' installs both)"
        )
    return f"Python {found['python']}, JAX {found['jax']}, jaxlib {found['jaxlib']}, CUDA plugin {plugin}"


def devices_found() -> str:
    """JAX's backend and devices; a machine with an NVIDIA driver whose JAX does not see its GPU fails."""
    import jax

    driver = devices.nvidia_driver()
    if driver is not None:
        devices.require_gpu(f"NVIDIA driver {driver}")
    kinds = sorted({device.device_kind for device in jax.devices()})
    return f"{jax.default_backend()} backend, {jax.device_count()} device(s): {', '.join(kinds)}" + (
        f", NVIDIA driver {driver}" if driver else ""
    )


def matmul_checks() -> list[Check]:
    """A jitted matmul on each of JAX's devices, timed after its compilation."""
    import jax
    import jax.numpy as jnp

    try:
        found = jax.devices()
    except RuntimeError as err:
        return [Check("matmul", False, f"JAX has no devices: {' '.join(str(err).split())}")]
    matmul = jax.jit(lambda a, b: a @ b)
    checks = []
    for device in found:

        def timed(device=device) -> str:
            a = jax.device_put(jnp.ones((MATMUL_SIZE, MATMUL_SIZE), jnp.float32), device)
            matmul(a, a).block_until_ready()
            start = time.perf_counter()
            product = matmul(a, a).block_until_ready()
            seconds = time.perf_counter() - start
            if float(product[0, 0]) != MATMUL_SIZE:
                raise RuntimeError(f"the product is wrong ({float(product[0, 0])} for {MATMUL_SIZE})")
            return f"{MATMUL_SIZE}x{MATMUL_SIZE} float32 in {seconds * 1e3:.2f} ms"

        checks.append(checked(f"matmul on {device.platform}:{device.id} ({device.device_kind})", timed))
    return checks


def mujoco_steps() -> str:
    import mujoco
    import numpy as np

    from hiqc.env_pool import make_env

    start = time.perf_counter()
    env = make_env(MUJOCO_ENV)
    env.reset(seed=0)
    for _ in range(MUJOCO_STEPS):
        env.step(np.zeros(env.action_space.shape, env.action_space.dtype))
    env.close()
    seconds = time.perf_counter() - start
    return f"{MUJOCO_ENV} made, reset and stepped {MUJOCO_STEPS} times in {seconds:.2f} s (MuJoCo {mujoco.__version__})"


def cache_check(name: str, directory: Path) -> Check:
    def writable() -> str:
        if (reason := unwritable_reason(directory)) is not None:
            fail(f"{directory} is not writable ({reason}); make it writable or point it elsewhere")
        return f"{directory} is writable"

    return checked(name, writable)


def machine_checks(caches: dict[str, Path]) -> list[Check]:
    """Every check of this machine, `caches` (by name) among them."""
    return [
        checked("versions", versions_found),
        checked("JAX devices", devices_found),
        *matmul_checks(),
        checked("MuJoCo", mujoco_steps),
        *(cache_check(name, directory) for name, directory in caches.items()),
    ]
