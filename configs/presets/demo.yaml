# The README's demo (fastev demo): the built-in scene at the simulator's defaults, a few minutes of
# hashgrid training with all priors.
train:
  steps: 100000
  time_budget_s: 180
  val_every: 0
  checkpoint_every: 2000
render:
  views: 36
