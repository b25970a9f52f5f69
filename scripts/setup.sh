#!/usr/bin/env bash
# Set-up on a fresh machine: a virtual environment (.venv) with the project, installed from the project's
# own files (pyproject.toml).
#
#   bash scripts/setup.sh                    the project and its test extras; Debian's Chromium for the
#                                            report's browser test and PostgreSQL for the tests of the
#                                            cluster's tracking server
#   bash scripts/setup.sh --wheelhouse DIR   offline: the project and the CUDA extra DIR was built for,
#                                            from DIR alone (pip --no-index); DIR from scripts/wheelhouse.sh
#   bash scripts/setup.sh --use-system-jax   keep the JAX, jaxlib and CUDA plugin of $PYTHON (default
#                                            python3) when they satisfy the project's pins; install the rest
#
# The two options combine. docs/cluster.md says which to use on a GPU node.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
wheelhouse="" system_jax=0
while [ $# -gt 0 ]; do
  case "$1" in
    --wheelhouse) wheelhouse=${2:-}; shift 2 || shift ;;
    --use-system-jax) system_jax=1; shift ;;
    *) echo "setup: unknown argument $1; usage: scripts/setup.sh [--wheelhouse DIR] [--use-system-jax]" >&2; exit 2 ;;
  esac
done

pip_options=()
extras="test"
if [ -n "$wheelhouse" ]; then
  [ -f "$wheelhouse/extra" ] || {
    echo "setup: --wheelhouse $wheelhouse is not a wheelhouse (it has no 'extra' file); build one with scripts/wheelhouse.sh" >&2
    exit 2
  }
  wheelhouse=$(cd "$wheelhouse" && pwd)
  pip_options=(--no-index --find-links "$wheelhouse")
  extras=$(cat "$wheelhouse/extra")
fi

if [ "$system_jax" = 1 ]; then
  if [ -f .venv/pyvenv.cfg ] && ! grep -q "^include-system-site-packages = true" .venv/pyvenv.cfg; then
    echo "setup: --use-system-jax: .venv exists without $PYTHON's packages; remove it (rm -r .venv) and run again" >&2
    exit 2
  fi
  [ -x .venv/bin/python ] || "$PYTHON" -m venv --system-site-packages .venv
  .venv/bin/python -c "import jax, jaxlib" 2>/dev/null \
    || { echo "setup: --use-system-jax: $PYTHON has no JAX to keep (import jax, jaxlib fails); install one or drop the option" >&2; exit 2; }
  # The pin of pyproject.toml (its one place), checked against what is installed, without any index.
  jax_pin=$(.venv/bin/python -c "import tomllib; print(next(r for r in tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'] if r.startswith('jax')))")
  .venv/bin/pip install --quiet --dry-run --no-index "$jax_pin" >/dev/null 2>&1 || {
    echo "setup: --use-system-jax: $PYTHON's JAX $(.venv/bin/python -c 'import jax; print(jax.__version__)') (or a package it needs) does not satisfy the project's $jax_pin; install one that does, or drop the option" >&2
    exit 2
  }
  # The node's own CUDA plugin stays: no CUDA extra on top of it.
  [ "$extras" = test ] || extras=""
else
  [ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
fi

if [ -z "$wheelhouse" ]; then
  missing=()
  command -v chromium >/dev/null 2>&1 || missing+=(chromium)
  compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || missing+=(postgresql)
  if [ ${#missing[@]} -gt 0 ] && command -v apt-get >/dev/null 2>&1; then
    (apt-get update -qq && apt-get install -y -qq "${missing[@]}" >/dev/null 2>&1) \
      || echo "setup: could not install ${missing[*]}; the tests that need them will be skipped"
  fi
fi

log=$(mktemp)
install() {  # install PIP-ARGS...: quiet; a wheel missing from the wheelhouse is one line naming it
  if ! .venv/bin/pip install --quiet "${pip_options[@]}" "$@" 2>"$log"; then
    missing_wheel=$(sed -n 's/.*No matching distribution found for \(.*\)$/\1/p' "$log" | head -1)
    if [ -n "$wheelhouse" ] && [ -n "$missing_wheel" ]; then
      echo "setup: the wheelhouse $wheelhouse has no wheel for $missing_wheel (for this machine's Python and platform); rebuild it with scripts/wheelhouse.sh" >&2
    else
      echo "setup: pip install $* failed: $(grep '^ERROR' "$log" | tail -1) (pip's output: $log)" >&2
    fi
    exit 2
  fi
}
install --upgrade pip
install -e ".${extras:+[$extras]}"
rm -f "$log"
if [ "$system_jax" = 1 ]; then
  .venv/bin/python -c "import jax, jaxlib; from hiqc.devices import versions; v = versions(); print(f\"setup: kept JAX {v['jax']} (jaxlib {v['jaxlib']}, CUDA plugin {v['cuda_plugin']}) from {jax.__file__.rsplit('/jax/', 1)[0]}\")"
fi
