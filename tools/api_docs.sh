#!/usr/bin/env bash
# Writes the API reference of fastev_kernels and of fastev's notebook entry points as HTML into OUT
# (default docs/api/, which git ignores: pdoc's pages carry its version and the checkout's paths, so they
# are made, not committed). pdoc renders the Google-style docstrings (Args / Returns / Raises); open
# OUT/index.html in a browser. Installs fastev with the docs extra first when pdoc or fastev is missing.
#
#     bash tools/api_docs.sh [OUT]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-docs/api}"
python3 -c "import pdoc, fastev, fastev_kernels" 2>/dev/null || python3 -m pip install -q -e ./kernels -e ".[docs]"

# the documented modules; tests/test_api_docstrings.py holds their public names to the docstring rule
modules=(
    fastev_kernels
    fastev_kernels.backend
    fastev_kernels.compositing
    fastev_kernels.event_warp
    fastev_kernels.hash_encoding
    fastev_kernels.marching
    fastev_kernels.occupancy
    fastev_kernels.patch_grad
    fastev_kernels.testing
    fastev_kernels.examples.event_loss
    fastev.scene.formats
    fastev.scene.formats.poses
    fastev.scene.convert
    fastev.scene.scene
    fastev.scene.events
    fastev.scene.trajectory
    fastev.evaluation.protocol
    fastev.sim.simulate
    fastev.viewer.views
    fastev.viewer.server
    fastev.video
    fastev.plots
)

# an existing OUT is replaced only when it is empty or an earlier reference (pdoc's index.html)
if [ -n "$(ls -A "$out" 2>/dev/null)" ] && ! grep -qs 'name="generator" content="pdoc' "$out/index.html"; then
    echo "api_docs: $out exists and is not an API reference made by pdoc; name another folder" >&2
    exit 1
fi
mkdir -p "$(dirname "$out")"
tmp=$(mktemp -d "$(dirname "$out")/.api_docs.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
# no "View Source": the pages document the API, the checkout holds the code
python3 -m pdoc --docformat google --no-show-source -o "$tmp" "${modules[@]}"
rm -rf "$out"
mv "$tmp" "$out"
echo "api_docs: wrote $out/index.html ($(find "$out" -name '*.html' | wc -l) pages)"
