# Sampling ablation: EventNeRF's per-pixel sampling with the priors that need no patch (geometry loss);
# the gradient loss needs patches, so it is off here.
train:
  sampling: {strategy: eventnerf_pixels}
  losses: {grad: {weight: 0.0}}
