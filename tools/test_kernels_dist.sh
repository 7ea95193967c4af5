#!/usr/bin/env bash
# The kernels as their own distribution: a new venv without fastev, `pip install ./kernels[test]`
# (a wheel, not the checkout's files), then tests/kernels against it. .ci/run calls it.
#   bash tools/test_kernels_dist.sh [PYTEST ARGS]      (VENV=DIR: keep the venv there, else a temp one)
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
venv=${VENV:-$tmp/venv}
python3 -m venv "$venv"
# torch as tools/test.sh installs it; taichi and warp-lang come from pip's cache where they are in it
"$venv/bin/python" -m pip install -q "torch==2.13.0" || "$venv/bin/python" -m pip install -q torch
# built from a copy: no build/ left in the checkout, and no stale build/ of an earlier run in the wheel
cp -r kernels "$tmp/kernels" && rm -rf "$tmp/kernels/build" "$tmp"/kernels/*.egg-info
"$venv/bin/python" -m pip install -q "$tmp/kernels[test]"
# the check is void if fastev can be imported there (tried outside the checkout, where fastev/ lies)
if (cd / && "$venv/bin/python" -c "import fastev" 2>/dev/null); then
  echo "fastev is importable in $venv: not a venv without fastev" >&2; exit 1
fi
# pytest's console script, not `python -m pytest`: that would put the checkout (and its fastev/) on sys.path
"$venv/bin/pytest" -q tests/kernels "$@"
