"""The GPU machine `bench/gpu.sh` runs on, recorded first: the device's name and count, the NVIDIA driver,
Python's, JAX's and jaxlib's versions and JAX's CUDA plugin. Unless `--allow-cpu` (the script's SMOKE
run), it refuses with one line and exit status 2 when JAX's default backend is not a GPU, so nothing
is measured on the CPU under a GPU file's name.

    python -m bench.gpu_device --out bench/results/gpu/gpu_device.json
"""

from __future__ import annotations

import argparse
import sys

from bench.common import print_table, write_results
from hiqc.devices import NoGpuError, device_record, require_gpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=None)
    parser.add_argument("--allow-cpu", action="store_true", help="record a machine without a GPU too")
    args = parser.parse_args(argv)
    if not args.allow_cpu:
        try:
            require_gpu("bench/gpu.sh")
        except NoGpuError as err:
            print(err, file=sys.stderr)
            return 2
    record = device_record()
    columns = [(key, key, "") for key in ("device", "device_count", "driver", "jax", "jaxlib", "cuda_plugin")]
    print_table([record], columns)
    print(f"wrote {write_results('gpu_device', record, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
