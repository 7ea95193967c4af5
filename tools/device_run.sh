#!/usr/bin/env bash
# The GPU figures of docs/BENCHMARKS.md, in stages that each fit one 10-minute device call. Run on the
# GPU machine from the repository root after the wheels are installed (../shared/device/README.md),
# with OUT set to a results folder (at most 8 files come back):
#   bash tools/device_run.sh check [MESHES]   CUDA correctness of every op, the kernel table, the
#                                             benchmark scenes (built-in, Spot from MESHES/spot/), their
#                                             priors timed, a short train + eval of both archs
#   bash tools/device_run.sh speed SCENE S    fastev bench speed on that scene, S seconds per run
#   bash tools/device_run.sh part SCENE S RUNS [RESUME]
#                                             the speed suite split over calls (machines were taken back
#                                             during long calls, returning nothing): simulate SCENE, train
#                                             RUNS (e.g. hashgrid, or mlp,event_only) for S s each, taking over
#                                             the runs of RESUME (an earlier call's speed.partial.json, carried
#                                             in .gpudata/); the table comes with the last part
#                                             (BENCH_EXTRA="bench.mlp_budget_s=420 bench.mlp_curve_every=800":
#                                             the MLP baseline trains longer than S, with fewer curve renders)
#   bash tools/device_run.sh suite NAME SCENE [KEY=VALUE ...]
#                                             another suite of fastev bench (ablation, windows, noise) on
#                                             SCENE, e.g. 'suite ablation spot bench.steps=1000' (equal steps)
#   bash tools/device_run.sh kernels          the least device time: CUDA checks, the kernel table, the
#                                             built-in scene and its prior timed (999 windows)
#   bash tools/device_run.sh priors           the built-in scene's prior timed: the default (anchor windows,
#                                             nodes on the poses' lines), the free field (priors.epipolar=none)
#                                             and the per-window fit (priors.anchor_frames=0)
#   bash tools/device_run.sh rework           CUDA checks, the kernel table of the 2026-12-16 rework and the
#                                             same table with the four files it replaced (f179847), then the
#                                             built-in scene's prior timed if the call has time left
#   bash tools/device_run.sh all [SCENE S]    the short form in one call: CUDA checks, the scene, the
#                                             kernel table, the speed suite (default spot, 75 s per run)
#                                             (SKIP_CHECK=1 / SKIP_KERNELS=1: without the CUDA checks / the
#                                             kernel table, for a second scene on the same machine)
# The meshes (MESHES, default .gpudata: meshes/spot/ with the OBJ and texture, git-ignored) must be in
# the carry of the very call that runs a stage: a carried path does not stay for later calls
# (seen 2026-12-15). The installed wheels in /tmp/site do stay while the machine is warm.
# 'speed' runs only after a 'check' on the same machine passed (a marker in $WORK), so that a broken
# CUDA path costs seconds, not a whole call. SIM_EXTRA="width=48 height=36 views=40" (simulate overrides)
# makes the scenes tiny, for a dry run of the script on a CPU machine (with BENCH_EXTRA="bench.profile_steps=1
# train.sampling.rays_per_step=64": more overrides of the 'part' stage's runs, so the MLP's CPU steps stay short).
# The CUDA checks are the kernel tests on the GPU: FASTEV_TEST_DEVICE=cuda python3 -m pytest -q tests/kernels.
set -uo pipefail
OUT=${OUT:-out}; mkdir -p "$OUT"
WORK=${WORK:-/tmp/fastev-bench}; mkdir -p "$WORK"
export PYTHONUNBUFFERED=1
stage=${1:?usage: device_run.sh check [MESHES] | speed SCENE SECONDS | part SCENE SECONDS RUNS [RESUME] | suite NAME SCENE [KEY=VALUE ...] | kernels | rework | priors | all [SCENE SECONDS [MESHES]]}
exec > >(tee "$OUT/log_$stage.txt") 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
# the tree's commit: FASTEV_COMMIT when the caller sets it (a copied .git there was once two hours older
# than the files), else git's, marked when tracked files differ from it
if [ -n "${FASTEV_COMMIT:-}" ]; then echo "commit $FASTEV_COMMIT (FASTEV_COMMIT)"; else
  git log -1 --format='commit %h %s' 2>/dev/null || true
  [ -n "$(git status --porcelain --untracked-files=no 2>/dev/null)" ] && echo "(tracked files differ from that commit)"
fi
if ! python3 -c "import fastev.cli, fastev_kernels" 2>/dev/null; then
  # not installed (pip install -e failed there): the same layout as the package, by links
  echo "fastev is not installed: running it from links in /tmp/fastev-pkgs"
  rm -rf /tmp/fastev-pkgs; mkdir -p /tmp/fastev-pkgs; cp -r fastev /tmp/fastev-pkgs/fastev
  ln -s "$PWD/configs" /tmp/fastev-pkgs/fastev/configs; ln -s "$PWD/kernels" /tmp/fastev-pkgs/fastev_kernels
  export PYTHONPATH=/tmp/fastev-pkgs:${PYTHONPATH:-}
fi
if ! command -v fastev >/dev/null; then  # the console script, for timeout to run
  mkdir -p /tmp/fastev-pkgs/bin
  printf '#!/usr/bin/env python3\nimport sys\nfrom fastev.cli import main\nsys.exit(main())\n' > /tmp/fastev-pkgs/bin/fastev
  chmod +x /tmp/fastev-pkgs/bin/fastev; export PATH=/tmp/fastev-pkgs/bin:$PATH
fi
t() { local name=$1; shift; local s=$SECONDS; "$@"; local rc=$?; echo "-- $name: rc $rc, $((SECONDS - s)) s" >&2; return $rc; }
# the benchmark scene NAME in $WORK/scenes, simulated unless this machine already has it
scene_once() {
  [ -f "$WORK/scenes/$1/scene.yaml" ] && return 0
  t "simulate $1" timeout 120 python3 tools/make_benchmark_scenes.py --out "$WORK/scenes" --only "$1" \
    --shared "${2:-.gpudata}" --quiet ${SIM_EXTRA:-}
}
# the built-in scene's whole prior computed afresh and timed, IMAGES ($1) window images, its summary printed
builtin_prior_timed() {
  scene_once builtin || return 1
  rm -rf "$WORK/scenes/builtin/priors"
  t "priors builtin" timeout 120 fastev priors "$WORK/scenes/builtin" --quiet --images "$1" > "$OUT/priors_builtin.json"
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print({k: v for k, v in d.items() if not isinstance(v, (list, dict))})" \
    "$OUT/priors_builtin.json" 2>&1 | head -c 1500; echo
}
# the speed suite's report, figures and curve image of scene $1 from folder $2 into $OUT
speed_outputs() {
  for f in report.md speed.json speed.partial.json speed_psnr_vs_time.png; do
    [ -f "$2/$f" ] && cp "$2/$f" "$OUT/${1}_$f"
  done
  [ -f "$2/speed_hashgrid/eval/view_000.png" ] && cp "$2/speed_hashgrid/eval/view_000.png" "$OUT/${1}_hashgrid_view0.png"
  return 0
}

if [ "$stage" = check ]; then
  meshes=${2:-.gpudata}
  rm -f "$WORK/ok"
  echo "== every op on CUDA against its torch reference (tests/kernels on CUDA)"
  t kernel_tests timeout 240 env FASTEV_TEST_DEVICE=cuda python3 -m pytest -q tests/kernels; ops=$?
  echo "== benchmark scenes (simulator defaults: 346 x 260, 1000 views)"
  for s in builtin spot; do
    if [ ! -f "$WORK/scenes/$s/scene.yaml" ]; then
      t "simulate $s" timeout 150 python3 tools/make_benchmark_scenes.py --out "$WORK/scenes" --only $s --shared "$meshes" --quiet ${SIM_EXTRA:-} \
        || t "simulate $s (cpu renderer)" timeout 150 python3 tools/make_benchmark_scenes.py --out "$WORK/scenes" --only $s \
             --shared "$meshes" --quiet --overwrite device=cpu ${SIM_EXTRA:-}
    fi
  done
  echo "== motion priors of the benchmark scenes (999 windows each), timed"
  for s in builtin spot; do
    rm -rf "$WORK/scenes/$s/priors"
    t "priors $s" timeout 120 fastev priors "$WORK/scenes/$s" --quiet --images 2 > "$OUT/priors_$s.json"
    python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print({k: v for k, v in d.items() if not isinstance(v, (list, dict))})" \
      "$OUT/priors_$s.json" 2>&1 | head -c 1500; echo
  done
  iwe=$(ls "$WORK"/scenes/spot/priors/images/*iwe*.png 2>/dev/null | head -n 1); [ -n "$iwe" ] && cp "$iwe" "$OUT/prior_iwe_spot.png"
  echo "== short training of both archs on Spot, then eval"
  sm=0; rm -rf "$WORK/smoke_hash" "$WORK/smoke_mlp"
  t "train hashgrid" timeout 120 fastev train "$WORK/scenes/spot" --out "$WORK/smoke_hash" train.steps=${HASH_STEPS:-300} \
    train.progress=false train.val_every=0 || sm=1
  t "eval hashgrid" timeout 60 fastev eval "$WORK/smoke_hash" eval.max_views=4 || sm=1
  t "train mlp" timeout 90 fastev train "$WORK/scenes/spot" --out "$WORK/smoke_mlp" --preset mlp train.steps=30 \
    train.progress=false train.val_every=0 || sm=1
  t "eval mlp" timeout 60 fastev eval "$WORK/smoke_mlp" eval.max_views=2 || sm=1
  tail -n 2 "$WORK/smoke_hash/log.jsonl" "$WORK/smoke_mlp/log.jsonl" 2>/dev/null
  [ "$ops" = 0 ] && [ "$sm" = 0 ] && touch "$WORK/ok" && echo "CHECK PASSED"
  echo "== kernel table"
  t bench_kernels timeout $((540 - SECONDS)) python3 tools/bench_kernels.py --device cuda --repeats 10 --markdown "$OUT/kernels.md" | tail -n 30
  left=$((${CHECK_UNTIL:-480} - SECONDS))  # CHECK_UNTIL: the second of the stage by which it should end
  if [ -f "$WORK/ok" ] && [ $left -ge 100 ]; then
    b=$((left - 70 < 180 ? left - 70 : 180))
    echo "== built-in: hashgrid with all priors (cached above) for $b s of training, then eval"
    rm -rf "$WORK/builtin_hash"
    t "train builtin" timeout $((b + 60)) fastev train "$WORK/scenes/builtin" --out "$WORK/builtin_hash" \
      train.steps=1000000 train.time_budget_s=$b train.progress=false train.val_every=0 train.log_every=200
    t "eval builtin" timeout 60 fastev eval "$WORK/builtin_hash" --quiet eval.max_views=20 > "$OUT/builtin_hash_metrics.json"
    tail -n 3 "$WORK/builtin_hash/log.jsonl"
    cp "$WORK/builtin_hash/eval/view_000.png" "$OUT/builtin_hash_view0.png" 2>/dev/null
  fi
elif [ "$stage" = speed ]; then
  scene=${2:?scene name}; budget=${3:?seconds per run}
  [ -f "$WORK/ok" ] || { echo "no passed check on this machine: run 'device_run.sh check' first"; exit 3; }
  out="$WORK/bench_$scene"; rm -rf "$out"
  t "bench speed $scene" timeout $((560 - SECONDS)) fastev bench speed --scene "$WORK/scenes/$scene" --out "$out" --quiet \
    bench.budget_s="$budget" bench.curve_every=250 bench.eval_views=10 | tail -n 40
  speed_outputs "$scene" "$out"
elif [ "$stage" = all ]; then
  # one call for when device time is short: CUDA checks, Spot, the kernel table, then the speed suite
  # on Spot (its prior time is the 1000-view figure), each step bounded so the call ends in ~560 s
  scene=${2:-spot}; budget=${3:-75}; meshes=${4:-.gpudata}
  # a failed op check is reported and the figures still taken (device time is scarce); 'check' gates 'speed'
  if [ -z "${SKIP_CHECK:-}" ]; then
    t kernel_tests timeout 180 env FASTEV_TEST_DEVICE=cuda python3 -m pytest -q tests/kernels \
      || echo "CUDA CHECK FAILED (above): the figures below are suspect"
  fi
  scene_once "$scene" "$meshes" || exit 1
  if [ -z "${SKIP_KERNELS:-}" ]; then
    t bench_kernels timeout 120 python3 tools/bench_kernels.py --device cuda --repeats 5 --markdown "$OUT/kernels.md" | tail -n 30
  fi
  out="$WORK/bench_$scene"; rm -rf "$out"
  t "bench speed $scene" timeout $((${ALL_UNTIL:-540} - SECONDS)) fastev bench speed --scene "$WORK/scenes/$scene" \
    --out "$out" --quiet bench.budget_s="$budget" bench.curve_every=250 bench.eval_views=10 | tail -n 40
  speed_outputs "$scene" "$out"
elif [ "$stage" = part ]; then
  scene=${2:?scene name}; budget=${3:?seconds per run}; runs=${4:?runs, e.g. hashgrid or mlp,event_only}
  scene_once "$scene" "${MESHES:-.gpudata}" || exit 1
  out="$WORK/bench_$scene"; rm -rf "$out"
  t "bench speed $scene [$runs]" timeout $((${ALL_UNTIL:-540} - SECONDS)) fastev bench speed --scene "$WORK/scenes/$scene" \
    --out "$out" --quiet bench.budget_s="$budget" bench.curve_every=250 bench.eval_views=10 "bench.runs=[$runs]" \
    ${5:+bench.resume=$5} ${BENCH_EXTRA:-} | tail -n 40
  speed_outputs "$scene" "$out"
elif [ "$stage" = suite ]; then
  suite=${2:?suite name}; scene=${3:?scene name}; shift 3
  scene_once "$scene" "${MESHES:-.gpudata}" || exit 1
  out="$WORK/${suite}_$scene"; rm -rf "$out"
  t "bench $suite $scene" timeout $((${ALL_UNTIL:-540} - SECONDS)) fastev bench "$suite" --scene "$WORK/scenes/$scene" \
    --out "$out" --quiet "$@" | tail -n 40
  # runs_done.json: the finished runs' figures, there even when the time limit stopped the suite early
  for f in report.md "$suite.json" runs_done.json; do [ -f "$out/$f" ] && cp "$out/$f" "$OUT/${scene}_${suite}_$f"; done
  for f in "$out"/*.png; do [ -f "$f" ] && cp "$f" "$OUT/${scene}_$(basename "$f")"; done
elif [ "$stage" = priors ]; then
  scene_once builtin || exit 1
  # the default (anchor windows, nodes on the poses' lines) against the free field and the per-window fit,
  # same scene and machine
  for run in default:priors.anchor_frames=20 free:priors.epipolar=none window:priors.anchor_frames=0; do
    name=${run%%:*}; rm -rf "$WORK/scenes/builtin/priors"
    t "priors builtin $name (${run#*:})" timeout 150 fastev priors "$WORK/scenes/builtin" --quiet --images 0 \
      "${run#*:}" > "$OUT/priors_builtin_$name.json"
    python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print({k: v for k, v in d.items() if not isinstance(v, (list, dict))})" \
      "$OUT/priors_builtin_$name.json" 2>&1 | head -c 1500; echo
  done
elif [ "$stage" = kernels ]; then
  t kernel_tests timeout 180 env FASTEV_TEST_DEVICE=cuda python3 -m pytest -q tests/kernels \
    || echo "CUDA CHECK FAILED (above): the figures below are suspect"
  t bench_kernels timeout 150 python3 tools/bench_kernels.py --device cuda --repeats 5 --markdown "$OUT/kernels.md" | tail -n 30
  builtin_prior_timed 2 || exit 1
elif [ "$stage" = rework ]; then
  # the kernel table of the 2026-12-16 rework against the four files it replaced, same call and machine,
  # then (when the call has time left) the built-in scene's prior timed; KDEV=cpu with --quick sizes
  # (BENCH_ARGS=--quick; CHECK_ARGS: more pytest arguments, e.g. "-x") is the CPU dry run
  kdev=${KDEV:-cuda}; groups="hash_encoding patch_grad rendering launch"
  t kernel_tests timeout "${T_CHECK:-180}" env FASTEV_TEST_DEVICE="$kdev" python3 -m pytest -q tests/kernels ${CHECK_ARGS:-} \
    || echo "CUDA CHECK FAILED (above): the figures below are suspect"
  t "bench_kernels (reworked)" timeout "${T_BENCH:-100}" python3 tools/bench_kernels.py --device "$kdev" \
    --repeats "${REPEATS:-10}" --groups $groups ${BENCH_ARGS:-} --markdown "$OUT/kernels_rework.md" | tail -n 30
  keep=$(mktemp -d); files="compositing patch_grad hash_encoding marching"
  restore() { for f in $files; do [ -f "$keep/$f.py" ] && cp "$keep/$f.py" "kernels/$f.py"; done; }
  trap restore EXIT
  for f in $files; do
    cp "kernels/$f.py" "$keep/$f.py"
    # the replaced file from git where the copied .git has the commit, else from .gpudata/F_old.py
    git show "f179847:kernels/$f.py" > "kernels/$f.py" 2>/dev/null || cp ".gpudata/${f}_old.py" "kernels/$f.py" \
      || { echo "no old kernels/$f.py (git show f179847 failed, no .gpudata/${f}_old.py)"; restore; exit 1; }
  done
  t "bench_kernels (before the rework, f179847)" timeout "${T_BENCH_OLD:-80}" python3 tools/bench_kernels.py \
    --device "$kdev" --repeats "${REPEATS:-10}" --groups $groups ${BENCH_ARGS:-} --markdown "$OUT/kernels_f179847.md" \
    | tail -n 30
  restore; trap - EXIT
  if [ "$SECONDS" -lt "${REWORK_UNTIL:-300}" ]; then  # the second of the stage after which the prior is left out
    builtin_prior_timed 0 || exit 1
  else
    echo "prior left out: ${SECONDS} s gone"
  fi
else
  echo "unknown stage $stage"; exit 2
fi
ls "$OUT"
