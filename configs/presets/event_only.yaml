# Hash grid with EventNeRF's event loss and per-pixel sampling only (no PAEv3d priors).
train:
  sampling: {strategy: eventnerf_pixels}
  losses: {grad: {weight: 0.0}, geo: {weight: 0.0}}
