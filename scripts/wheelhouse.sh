#!/usr/bin/env bash
# Every wheel the project needs on a target machine, downloaded on a machine that has internet access, for
# `scripts/setup.sh --wheelhouse DIR` to install on machines that have none (docs/cluster.md):
#
#   bash scripts/wheelhouse.sh --python 3.12 --platform manylinux_2_28_x86_64 --cuda 12 --out DIR
#
# --python: the target's Python (X.Y); --platform: its newest manylinux tag (manylinux_2_G_ARCH, G its
# glibc's minor version); --cuda 12 or 13: JAX's CUDA wheels (the gpu or gpu-cuda13 extra), none: JAX on
# the CPU only. The wheels are those of the project's dependencies (pyproject.toml), of the CUDA extra,
# and pip and setuptools (for the project's own editable build). DIR also gets `extra`, the extra that
# setup.sh installs from it. Files already in DIR are kept, so a second run downloads only what changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
usage="usage: scripts/wheelhouse.sh --python X.Y --platform manylinux_2_G_ARCH [--cuda 12|13|none] --out DIR"
python_version="" platform="" cuda=12 out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --python) python_version=${2:-}; shift 2 || shift ;;
    --platform) platform=${2:-}; shift 2 || shift ;;
    --cuda) cuda=${2:-}; shift 2 || shift ;;
    --out) out=${2:-}; shift 2 || shift ;;
    *) echo "wheelhouse: unknown argument $1; $usage" >&2; exit 2 ;;
  esac
done
[[ $python_version =~ ^3\.[0-9]+$ ]] || { echo "wheelhouse: --python: expected X.Y (e.g. 3.12), got '$python_version'; $usage" >&2; exit 2; }
[[ $platform =~ ^manylinux_2_([0-9]+)_([a-z0-9_]+)$ ]] \
  || { echo "wheelhouse: --platform: expected manylinux_2_G_ARCH (e.g. manylinux_2_28_x86_64), got '$platform'" >&2; exit 2; }
glibc_minor=${BASH_REMATCH[1]} arch=${BASH_REMATCH[2]}
case "$cuda" in
  12) extra=gpu ;;
  13) extra=gpu-cuda13 ;;
  none) extra="" ;;
  *) echo "wheelhouse: --cuda: expected 12, 13 or none, got '$cuda'" >&2; exit 2 ;;
esac
[ -n "$out" ] || { echo "wheelhouse: --out DIR is required; $usage" >&2; exit 2; }

# pip takes exactly the platform tags it is given: a manylinux_2_G machine also installs the wheels of
# every older glibc (and their legacy names), so all of them are listed.
platforms=()
for ((minor = glibc_minor; minor >= 5; minor--)); do platforms+=(--platform "manylinux_2_${minor}_${arch}"); done
((glibc_minor >= 17)) && platforms+=(--platform "manylinux2014_${arch}")
((glibc_minor >= 12)) && platforms+=(--platform "manylinux2010_${arch}")
platforms+=(--platform "manylinux1_${arch}")

# The requirements, from pyproject.toml (the one place they are declared).
mapfile -t requirements < <("$PYTHON" - "$extra" <<'EOF'
import sys
import tomllib

project = tomllib.load(open("pyproject.toml", "rb"))
extra = sys.argv[1]
print("\n".join(project["build-system"]["requires"] + ["pip"] + project["project"]["dependencies"]))
if extra:
    print("\n".join(project["project"]["optional-dependencies"][extra]))
EOF
)

mkdir -p "$out"
"$PYTHON" -m pip download --quiet --dest "$out" --only-binary=:all: --implementation cp \
  --python-version "$python_version" --abi "cp${python_version/./}" "${platforms[@]}" "${requirements[@]}"
printf '%s\n' "$extra" > "$out/extra"
echo "wheelhouse: $(find "$out" -name '*.whl' | wc -l) wheels in $out for Python $python_version on $platform" \
  "(CUDA: $cuda); install with: bash scripts/setup.sh --wheelhouse $out"
