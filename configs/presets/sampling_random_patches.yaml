# Sampling ablation: uniformly random 2x2 patches (all losses on).
train:
  sampling: {strategy: random_patches}
