# The EventNeRF baseline: its MLP field and its per-pixel sampling with 1024 rays a step, event loss only.
train:
  arch: mlp
  sampling: {strategy: eventnerf_pixels, rays_per_step: 1024, adaptive_rays: false}
  window: {windows_per_step: 1}
  losses: {grad: {weight: 0.0}, geo: {weight: 0.0}}
