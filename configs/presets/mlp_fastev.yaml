# After --preset mlp: fastev's earlier set-up of the EventNeRF baseline, to measure what EventNeRF's own
# choices change (each is a setting of its own): float32, no distortion loss, one global near/far in world
# coordinates, start and end rays sampled independently, windows from frame 1, draws with replacement.
train:
  sampling: {with_replacement: true}
  window: {end_frames: all}
  losses: {ldist: {weight: 0.0}}
  mlp: {amp: false, ray_bounds: box, frame: world, shared_start_samples: false}
