#!/usr/bin/env bash
# Every benchmark on one CUDA machine in under 8 minutes, merged into bench/results/gpu.json.
#
#   bash bench/gpu.sh                  # from the repository root
#   PYTHON=.venv/bin/python bash bench/gpu.sh
#
# It runs against the Python on PATH (or $PYTHON) as it is and installs nothing: the project and a CUDA
# build of JAX are installed first (scripts/setup.sh, with the gpu or gpu-cuda13 extra, a wheelhouse or
# the node's own JAX: docs/cluster.md). It refuses with one line when JAX sees no GPU, and records the
# device, the NVIDIA driver, JAX's version and its CUDA plugin first (bench.gpu_device).
#
# Each benchmark runs under its own time limit (the sum stays under 8 minutes, compilation included;
# a rerun loads the compiled executables from the persistent cache and is faster); a benchmark that
# hits its limit is recorded as such and the others still run. SMOKE=1 runs the same plumbing with
# tiny settings on any machine (CPU included) to check the script itself.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
"$PYTHON" -c "import hiqc, jax" 2>/dev/null \
  || { echo "bench/gpu.sh: $PYTHON cannot import hiqc and jax; install the project first (scripts/setup.sh) or set PYTHON" >&2; exit 2; }
if [[ "${SMOKE:-0}" == 1 ]]; then OUT=$(mktemp -d); device_args=(--allow-cpu); else OUT=bench/results/gpu; device_args=(); fi
# Allocate GPU memory on demand, so peaks are real and the compile-cache trials (subprocesses) fit.
export XLA_PYTHON_CLIENT_PREALLOCATE=false
"$PYTHON" -m bench.gpu_device --out "$OUT/gpu_device.json" "${device_args[@]}" || exit 2

if [[ "${SMOKE:-0}" == 1 ]]; then
  train_args=(--methods gcbc,hiql --paper-steps 1 --small-steps 2 --rounds 1 --seeds 1,2 --seed-methods gcbc --seed-steps 2 --rows 20000)
  eval_args=(--maze-episodes 1 --manip "" --workers 1)
  compile_args=(--methods gcbc --rows 20000)
  scaling_args=(--method gcbc --batch 64,256 --width 64 --rows 20000 --seeds 1 --base 64,64,20000 --steps 2 --rounds 1)
  waste_args=(--methods gcbc,hiql)
else
  train_args=(--paper-steps 200 --small-steps 1000 --rounds 3 --seeds 1,2,4,8 --seed-methods hiql,hiqc --seed-size paper --seed-steps 100)
  eval_args=(--maze-episodes 20 --manip-episodes 2 --manip-tasks 1,2,3,4,5 --workers 4,16)
  compile_args=(--methods hiql,hiqc --size paper)
  scaling_args=(--method hiqc --base 1024,512,1000000 --depth 3 --batch 256,1024,4096 --width 256,512,1024 --rows 1000000,10000000 --seeds "" --steps 100)
  waste_args=()
fi

run() {  # run NAME LIMIT_SECONDS ARGS...: one benchmark, its JSON in $OUT/NAME.json
  local name=$1 limit=$2
  shift 2
  echo "== $name (limit ${limit}s)"
  timeout "$limit" "$PYTHON" -m "bench.$name" --out "$OUT/$name.json" "$@"
  local status=$?
  [[ $status == 0 ]] || echo "{\"benchmark\": \"$name\", \"failed\": \"exit status $status (124: ran past ${limit}s)\"}" > "$OUT/$name.json"
}

started=$SECONDS
run train_throughput 180 "${train_args[@]}"
run eval_throughput 130 "${eval_args[@]}"
run compile_cache 50 "${compile_args[@]}"
run scaling 60 "${scaling_args[@]}"
run loss_waste 20 "${waste_args[@]}"

"$PYTHON" - "$OUT" "$((SECONDS - started))" <<'EOF'
import json, sys
from pathlib import Path

out, seconds = Path(sys.argv[1]), int(sys.argv[2])
names = ["train_throughput", "eval_throughput", "compile_cache", "scaling", "loss_waste"]
device = json.loads((out / "gpu_device.json").read_text())
merged = {
    **{key: device[key] for key in ("device", "device_count", "driver", "jax", "jaxlib", "cuda_plugin", "python")},
    "total_seconds": seconds,
    **{name: json.loads((out / f"{name}.json").read_text()) for name in names},
}
path = out / "gpu.json" if out.name != "gpu" else out.parent / "gpu.json"
path.write_text(json.dumps(merged, indent=2) + "\n")
print(f"wrote {path} ({seconds} s)")
EOF
