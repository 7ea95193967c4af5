#!/usr/bin/env bash
# Installs fastev with its test extras and its kernels (kernels/, the distribution fastev-kernels; CPU
# torch where none is installed) and runs the test suite. This is the README's test command; .ci/run
# calls it.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -c "import torch" 2>/dev/null || python3 -m pip install -q "torch==2.13.0" || python3 -m pip install -q torch
# one command, so that fastev's dependency fastev-kernels (not on PyPI) is the checkout's kernels/
python3 -m pip install -q -e ./kernels -e ".[test]"
# the formatter and linter first: a second, and a style slip fails here rather than in review
python3 -m ruff format --check --quiet . && python3 -m ruff check --quiet .
exec python3 -m pytest -q "$@"
