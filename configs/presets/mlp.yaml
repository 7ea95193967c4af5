# The EventNeRF baseline as its released code trains it: its MLP field and its per-pixel sampling with 1024
# rays a step, event loss + its distortion loss, float16 autocast on CUDA, per-ray bounds in its normalised
# sphere, the start pose rendered at the end pose's depths, its windows and its draws without replacement.
# (`--preset mlp --preset mlp_fastev` puts back fastev's earlier choices for each of these.)
# seed 5: EventNeRF's density-head init (bias from N(0, 25)) is a draw, and at some seeds a network starts
# with no density anywhere and renders only the background (at seed 0 the fine one, in either
# train.mlp.frame); at 5 both start with density on the built-in scene, in either frame. EventNeRF's own
# configs pick a seed per scene (seed_offset); tools/mlp_init_scan.py lists the seeds, and the trainer
# reports a network that starts empty.
train:
  arch: mlp
  seed: 5
  sampling: {strategy: eventnerf_pixels, rays_per_step: 1024, adaptive_rays: false, with_replacement: false}
  window: {windows_per_step: 1, end_frames: after_max}
  losses: {grad: {weight: 0.0}, geo: {weight: 0.0}, ldist: {weight: 1.0e-4}}
  mlp: {amp: true, ray_bounds: sphere, frame: sphere, shared_start_samples: true}
