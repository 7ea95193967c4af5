#!/usr/bin/env bash
# The GPU figures of docs/BENCHMARKS.md on your own CUDA machine, stage by stage, into OUT:
#   bash benchmarks/run_all.sh DATA OUT [STAGE ...]
# DATA holds meshes/spot/ (Keenan Crane's public-domain Spot: spot_triangulated.obj, spot_texture.png).
# fastev must be installed with its kernels and the plots extra: pip install -e ./kernels -e ".[plots]".
# Stages (default: all, in this order):
#   kernels  the kernel tests on CUDA, then every kernel against its torch reference
#   scenes   the full-size benchmark scenes (built-in and Spot, 346 x 260, 1000 views)
#   priors   the 1000-window motion prior of each, timed
#   speed    hashgrid against EventNeRF's MLP (as its released code trains it, and fastev's earlier set-up)
#   suites   the ablation, window-size and noise suites on Spot at 600 steps
#   colour   a colour (RGGB) scene against its mono twin, per channel
#   viewer   the viewer's frame rate on the Spot run of the speed stage
# Each stage writes OUT/<stage>.log (and its reports); a failing stage is reported and the next one runs.
set -uo pipefail
DATA=${1:?usage: run_all.sh DATA OUT [STAGE ...]}; OUT=${2:?usage: run_all.sh DATA OUT [STAGE ...]}; shift 2
STAGES=${*:-kernels scenes priors speed suites colour viewer}
mkdir -p "$OUT"; export PYTHONUNBUFFERED=1
here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"

stage_kernels() {
  FASTEV_TEST_DEVICE=cuda python3 -m pytest -q -p no:cacheprovider tests/kernels
  python3 tools/bench_kernels.py --device cuda --markdown "$OUT/kernels.md" --json "$OUT/kernels.json"
}
stage_scenes() { python3 tools/make_benchmark_scenes.py --out "$OUT/scenes" --only builtin spot --data "$DATA"; }
stage_priors() {
  for s in builtin spot; do
    rm -rf "$OUT/scenes/$s/priors"
    /usr/bin/env time -f "$s prior: %e s" fastev priors "$OUT/scenes/$s" --quiet
  done
}
stage_speed() {
  fastev bench speed --scene "$OUT/scenes/spot" --out "$OUT/speed_spot" --quiet bench.budget_s=90 \
    bench.curve_every=250 bench.eval_views=10 "bench.runs=[hashgrid,mlp,mlp_fastev]" bench.mlp_budget_s=240 \
    bench.mlp_curve_every=1000
}
stage_suites() {
  for suite in ablation windows noise; do
    fastev bench "$suite" --scene "$OUT/scenes/spot" --out "$OUT/$suite" --quiet bench.steps=600
  done
}
stage_colour() { python3 benchmarks/colour_scene.py --out "$OUT/colour" --steps 600; }
stage_viewer() {
  run=$(ls -d "$OUT"/speed_spot/*hashgrid* 2>/dev/null | head -1)
  [ -n "$run" ] || { echo "no hashgrid run of the speed stage in $OUT/speed_spot"; return 1; }
  python3 benchmarks/viewer_fps.py "$run" --sides 96,346
}

nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/machine.txt"
git log -1 --format='commit %h %s' 2>/dev/null | tee -a "$OUT/machine.txt"
status=0
for s in $STAGES; do
  echo "== $s"
  if ! "stage_$s" > "$OUT/$s.log" 2>&1; then echo "stage $s failed (see $OUT/$s.log)"; status=1; fi
  tail -n 20 "$OUT/$s.log"
done
exit $status
