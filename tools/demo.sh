#!/usr/bin/env bash
# Installs fastev and runs the main job on the built-in scene (no download, no data files):
# simulate -> motion priors -> train (hashgrid, all priors) -> evaluate -> render.
# This is the README's first command. An existing torch (CPU or CUDA) is kept; without one the
# CPU build torch 2.13.0 is installed first.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -c "import torch" 2>/dev/null || python3 -m pip install -q "torch==2.13.0" || python3 -m pip install -q torch
# one command, so that fastev's dependency fastev-kernels (not on PyPI) is the checkout's kernels/
python3 -m pip install -q -e ./kernels -e ".[plots,video]"   # loss.png and orbit.mp4 too
exec fastev demo --out "${1:-fastev-demo}" --overwrite
