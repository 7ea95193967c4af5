# The EventNeRF baseline: its MLP field and its per-pixel sampling with 1024 rays a step, event loss only.
# seed 5: EventNeRF's density-head init (bias from N(0, 25)) is a draw, and at the default seed 0 the fine
# network starts with no density anywhere and renders only the background. EventNeRF's own configs pick
# a seed per scene (seed_offset); at 5 both networks start with density (tools/mlp_init_scan.py lists the
# seeds; the trainer reports a network that starts empty).
train:
  arch: mlp
  seed: 5
  sampling: {strategy: eventnerf_pixels, rays_per_step: 1024, adaptive_rays: false}
  window: {windows_per_step: 1}
  losses: {grad: {weight: 0.0}, geo: {weight: 0.0}}
