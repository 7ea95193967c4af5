# fastev bench --quick: tiny scene and model so that a suite runs in a minute on two CPU cores (CI).
simulate:
  width: 32
  height: 24
  views: 30
  builtin: {segments: 16}
  gt: {every: 10}
train:
  device: cpu
  progress: false
  log_every: 1
  window: {max_frames: 5, windows_per_step: 2}
  sampling: {rays_per_step: 128, adaptive_rays: false}
  hashgrid: {log2_table_size: 12, n_levels: 4, finest_resolution: 64, grid_resolution: 16, grid_warmup_steps: 1,
             grid_update_every: 1, step_size: 0.05}
  mlp: {width: 16, depth: 3, skip: 2, coarse_samples: 8, fine_samples: 8}
priors:
  iterations: 5
