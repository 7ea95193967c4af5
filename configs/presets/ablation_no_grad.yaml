# PAEv3d ablation: without the gradient loss.
train:
  losses: {grad: {weight: 0.0}}
