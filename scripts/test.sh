#!/usr/bin/env bash
# The test suite (README's second command). Runs in the project's virtual environment.
set -euo pipefail
cd "$(dirname "$0")/.."
export JAX_PLATFORMS=cpu XLA_FLAGS="${XLA_FLAGS:-} --xla_force_host_platform_device_count=1"
# Lint first: a lint error fails the suite before any test runs.
.venv/bin/ruff check .
.venv/bin/ruff format --check .
# Two workers (tests/conftest.py says why and which tests stay together); `-n 0` after it runs in one process.
exec .venv/bin/python -m pytest -q -n 2 --dist loadgroup "$@"
