# The README's demo (fastev demo): the built-in scene at the simulator's defaults, hashgrid training
# with all priors for a fixed number of seeded steps (not a time budget: the result must not depend on
# the machine or its load), a few minutes on a GPU.
train:
  steps: 8000
  time_budget_s: null
  val_every: 0
  checkpoint_every: 2000
render:
  views: 36
