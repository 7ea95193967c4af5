# Benchmark suites (fastev bench SUITE). Each run trains for the same wall-clock budget.
budget_s: 120               # training seconds per run (priors are timed separately and added for hashgrid)
steps: null                 # null: every run trains for budget_s (equal wall-clock); N: every run trains N steps (equal steps)
runs: null                  # speed suite: null (hashgrid, mlp, event_only) or some of [hashgrid, mlp, event_only, mlp_fastev],
                            # to split it over shorter runs (mlp_fastev: the MLP with `--preset mlp --preset mlp_fastev`,
                            # only when named)
resume: null                # speed suite: a speed.partial.json of an earlier call (same machine kind, scene, budget, overrides)
                            # whose finished runs are kept and whose unfinished ones (bench.stop_after_s) train on
stop_after_s: null          # speed suite: wall seconds of this call after which a run still training stops at its next
                            # step with a checkpoint (a time-limited job); bench.resume continues it. null: no limit
curve_every: 100            # steps between PSNR points of the learning curves
curve_growth: 1.0           # a curve point only once the step is this factor past the last point's (1: every curve_every
                            # steps); e.g. 1.1 keeps an hour-long run's curve to a few dozen renders, dense at the start
equal_times_s: [30, 300, 3600] # speed suite: the training times (priors included) at which each run's PSNR is reported
mlp_budget_s: null          # speed suite: the MLP baseline's own training seconds (null: budget_s), so that a slow
                            # baseline can reach the PSNR it is compared at; the report names both budgets
mlp_curve_every: null       # speed suite: steps between the MLP's curve points (null: curve_every); its renders are slow
start_target_db: 30.0       # speed suite: the PSNR that the cold and warm command-start runs are timed to
start_budget_s: 60          # speed suite: training seconds of each of those two runs (hashgrid in a new process, from
                            # its launch; cold: empty kernel caches and no cached prior; warm: both kept); null: none
start_curve_every: 50       # speed suite: steps between those runs' curve points (their renders stay off the training clock,
                            # so a finer curve only places the time to start_target_db more exactly)
curve_views: 4              # ground-truth views rendered for each curve point (EventNeRF protocol fit on them)
eval_views: 20              # views of the final evaluation (null: all)
profile_steps: 20           # extra steps timed phase by phase after training
window_sizes: [10, 50, 100] # window-size robustness suite (train.window.max_frames)
noise:                      # noise-robustness suite: the simulator settings turned up
  threshold_sigma: 0.1
  shot_noise_rate: 2.0
  leak_rate: 0.5
  refractory: 0.0005
noise_remedies: true        # noise suite: also the noisy scene with per-pixel thresholds (train.event.pixel_thresholds),
                            # with its events through the background-activity filter (fastev convert --filter-noise),
                            # and with the refractory bound (train.event.refractory_s=scene; when noise.refractory > 0),
                            # alone and beside the per-pixel thresholds
noise_filter_ms: 10.0       # the filter's time window for that row
quick:                      # --quick: tiny sizes for the CPU (CI)
  budget_s: 4
  curve_every: 2
  curve_views: 1
  eval_views: 1
  profile_steps: 2
  start_budget_s: null        # the start runs (two more processes) only where a test or the command line asks
  start_curve_every: 2
