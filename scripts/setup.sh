#!/usr/bin/env bash
# Install everything consistentex needs on Debian/Ubuntu with Python 3.11:
#   - Mesa's headless EGL/OpenGL libraries (as root; otherwise says what to install),
#   - the Python package with its test extras (torch pinned to the CPU wheel 2.13.0),
#   - the npm glTF validator used by the tests,
#   - what a first run would otherwise compile: the package's Python bytecode and its numba
#     kernels (python -m consistentex.flows.warmup; a failure there is one line, not a failed set-up).
# Idempotent: a second run installs nothing new (and finds the kernels cached).
set -euo pipefail
cd "$(dirname "$0")/.."

GL_PKGS="libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri"
missing=""
for p in $GL_PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = "0" ]; then
    echo "installing headless OpenGL:$missing"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  else
    echo "consistentex needs headless OpenGL; run as root: apt-get install -y$missing" >&2
    exit 1
  fi
fi

PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)' || {
  echo "consistentex needs Python 3.11; $PY is $("$PY" --version 2>&1)" >&2; exit 1; }
# torch first and pinned: an unpinned torch would pull a several-GB CUDA build.
"$PY" -m pip install -q "torch==2.13.0"
"$PY" -m pip install -q -e ".[test]"

if command -v npm >/dev/null 2>&1 && [ -f package.json ]; then
  [ -d node_modules/gltf-validator ] || npm ci --silent --no-audit --no-fund >/dev/null
fi
"$PY" -m compileall -q consistentex flows tasks >/dev/null || echo "consistentex: warning: could not byte-compile the package" >&2
"$PY" -m consistentex.flows.warmup || true  # says in one line why not; the first run then compiles its kernels
echo "consistentex set up: $("$PY" -c 'import consistentex; print(consistentex.__version__)')"
