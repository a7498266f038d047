#!/usr/bin/env bash
# The test suite: python -m pytest, two threads at most, one BLAS/torch thread per process.
#   bash scripts/test.sh          the fast tests (-m "not slow"; a later -m of yours wins)
#   bash scripts/test.sh --all    every test, the slow end-to-end flow tests too (what CI runs)
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=2
export PREFECT_SERVER_ANALYTICS_ENABLED=false PREFECT_HOME="${PREFECT_HOME:-$(mktemp -d)}"
if [[ "${1:-}" == "--all" ]]; then
    shift
    exec python3 -m pytest -q "$@"
fi
exec python3 -m pytest -q -m "not slow" "$@"
