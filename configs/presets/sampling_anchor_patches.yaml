# Sampling ablation: patches anchored on random event pixels (all losses on).
train:
  sampling: {strategy: anchor_patches}
