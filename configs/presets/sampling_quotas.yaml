# Density-guided patches with the released code's fixed quotas 5/25/25/25/176 of 256.
train:
  sampling: {density_rule: quotas}
