#!/usr/bin/env bash
# The kernels as their own distribution: a new venv without fastev, `pip install ./kernels[test]`
# (a wheel, not the checkout's files), then tests/kernels against it. .ci/run calls it.
#   bash tools/test_kernels_dist.sh [PYTEST ARGS]   the venv in a temp folder, then the tests
#   VENV=DIR bash tools/test_kernels_dist.sh ...    the venv kept in DIR (made or brought up to date there)
#   VENV=DIR bash tools/test_kernels_dist.sh --venv-only    only the venv (.ci/run makes it meanwhile)
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
venv=${VENV:-$tmp/venv}
python3 -m venv "$venv"
# torch as tools/test.sh installs it; taichi and warp-lang come from pip's cache where they are in it
"$venv/bin/python" -m pip install -q "torch==2.13.0" || "$venv/bin/python" -m pip install -q torch
# built from a copy without build/, egg-info or caches: none left in the checkout, none of an earlier
# run (or of an install running beside this one) in the wheel
mkdir "$tmp/kernels"
tar -C kernels --exclude=build --exclude='*.egg-info' --exclude=__pycache__ -cf - . | tar -C "$tmp/kernels" -xf -
"$venv/bin/python" -m pip install -q --force-reinstall --no-deps "$tmp/kernels"
"$venv/bin/python" -m pip install -q "$tmp/kernels[test]"
[ "${1:-}" = --venv-only ] && exit 0
# the check is void if fastev can be imported there (tried outside the checkout, where fastev/ lies)
if (cd / && "$venv/bin/python" -c "import fastev" 2>/dev/null); then
  echo "fastev is importable in $venv: not a venv without fastev" >&2; exit 1
fi
# pytest's console script, not `python -m pytest`: that would put the checkout (and its fastev/) on sys.path
"$venv/bin/pytest" -q tests/kernels "$@"
