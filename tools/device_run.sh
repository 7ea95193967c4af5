#!/usr/bin/env bash
# The GPU figures of docs/BENCHMARKS.md: run on the device machine after the wheels are installed
# (see ../shared/device/README.md), from the repository root, with OUT set to a results folder.
#   bash tools/device_run.sh [SPEED_BUDGET_S]
# Leaves at most 8 files in $OUT (the device tool's limit): log, kernel table, prior summary, report.
set -uo pipefail
OUT=${OUT:-out}; mkdir -p "$OUT"
BUDGET=${1:-60}
WORK=${WORK:-/tmp/fastev-bench}; mkdir -p "$WORK"
export PYTHONUNBUFFERED=1
exec > >(tee "$OUT/log.txt") 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
echo "== kernels"; timeout 150 python3 tools/bench_kernels.py --device cuda --repeats 10 \
  --markdown "$OUT/kernels.md" 2>&1 | tail -n 30
echo "== simulate built-in (defaults)"; /usr/bin/time -f "simulate_s %e" timeout 150 \
  fastev simulate --out "$WORK/builtin" --quiet 2>&1 | tail -n 3
fastev inspect "$WORK/builtin" --no-image | head -n 12
echo "== priors built-in"; /usr/bin/time -f "priors_s %e" timeout 90 fastev priors "$WORK/builtin" --quiet --images 2 \
  > "$OUT/priors_builtin.json"; tail -n 25 "$OUT/priors_builtin.json"
iwe=$(ls "$WORK"/builtin/priors/images/window_*_iwe.png 2>/dev/null | head -n 1); [ -n "$iwe" ] && cp "$iwe" "$OUT/prior_iwe.png"
rm -rf "$WORK/builtin/priors"   # the speed suite times the priors itself
echo "== speed suite"; timeout 420 fastev bench speed --scene "$WORK/builtin" --out "$WORK/bench" --quiet \
  bench.budget_s="$BUDGET" bench.curve_every=200 bench.eval_views=10 2>&1 | tail -n 40
cp "$WORK/bench/report.md" "$WORK/bench/speed.json" "$WORK/bench/speed_psnr_vs_time.png" "$OUT"/ 2>/dev/null
cp "$WORK/bench/speed_hashgrid/eval/view_000.png" "$OUT/hashgrid_view0.png" 2>/dev/null
ls "$OUT"
