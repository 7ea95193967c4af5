# fastev demo without a GPU: a smaller built-in scene and model, so the whole demo takes minutes on
# two CPU cores (applied after demo.yaml when no CUDA device is visible).
simulate:
  width: 96
  height: 72
  views: 200
  builtin: {segments: 32}
  gt: {every: 20}
train:
  steps: 500
  window: {max_frames: 20, windows_per_step: 2}
  sampling: {rays_per_step: 1024, adaptive_rays: false}
  losses: {geo: {opacity_warmup_steps: 300}}
  hashgrid: {log2_table_size: 15, finest_resolution: 512, grid_resolution: 64, grid_warmup_steps: 64,
             step_size: 0.01}
  log_every: 20
render:
  views: 12
eval:
  max_views: 5
