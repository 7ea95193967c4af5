# PAEv3d ablation: without the geometry loss.
train:
  losses: {geo: {weight: 0.0}}
