# The occupancy grid reopens the cells along rays that saw events yet rendered less than half opaque.
# For runs without the geometry loss (event_only, ablation_no_geo): their grid prunes the object while
# the field is young and never samples it again (docs/BENCHMARKS.md, "The occupancy grid").
train:
  hashgrid: {grid_reopen_opacity: 0.5}
