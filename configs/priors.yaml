# Motion prior (contrast maximisation) defaults: fastev priors SCENE, and the trainer's priors.
# The windows are the trainer's (train.window); see fastev/priors/cmax.py for the method.
model: grid_flow          # grid_flow (a smooth field on grid_nodes, refined from a homography; lowest flow error on the
                          # benchmark scenes, docs/BENCHMARKS.md) | homography (the paper's) |
                          # patch_flow (per-patch linear flow: parallax of separate layers) | translation
patch_grid: [4, 4]        # (rows, cols) of flow patches for patch_flow
grid_nodes: [17, 17]      # (rows, cols) of flow nodes for grid_flow (a smooth field: parallax across an object)
grid_smooth: 0.003        # grid_flow: weight of the penalty on neighbouring nodes' velocity differences (px^2)
grid_events_per_node: 200 # grid_flow: a node moves only with this many events around it (else: the coarser field)
epipolar: auto            # grid_flow with the scene's poses: auto (use them when the scene has them) | poses (require
                          # them) | none (ignore them). With poses each node moves only along the line the camera's
                          # motion allows (fastev/priors/epipolar.py): one unknown per node instead of two
epipolar_smooth: 0.001    # grid_flow on lines: weight of the penalty on neighbouring nodes' displacements along them (px^2)
epipolar_events_per_node: 100  # grid_flow on lines: a node moves only with this many events around it
iterations: 50            # Adam steps per pyramid level and stage
lr: 0.5                   # Adam step, pixels of the current pyramid level
sigma: 1.0                # Gaussian smoothing of the image of warped events, pixels of the current level
min_events: 100           # fewer events in a window: no prior for it (marked invalid, never invented)
multi_start: 7            # translation candidates per axis at the coarsest level (1: start at rest)
search_radius: 0.25       # candidates span +- this fraction of max(width, height) pixels per window
levels: 3                 # up to this many pyramid levels (3: 1/4, 1/2, 1 resolution), the coarsest >= 32 px
max_events: 200000        # events per window used by the optimiser (strided subsample above)
coarse_thinning: 2.0      # levels at scale s < 1 fit on every round(s^-p)-th event (p = this; 0: all), >= 2000 a window
stop_tol: 0.003           # a batch's ascent stage stops early once no window's best contrast rose by more than this
                          # fraction in 10 steps (0: all iterations; stopping saves time at the same flow error)
batch_windows: 64         # windows whose ascent stops early together (stop_tol); many such groups share each launch
polarity: together        # together (one image of warped events per window) | split (one per polarity, contrasts summed)
anchor_frames: 20         # 0: fit every training window itself; A > 0: fit windows of A frames ("anchors") and give
                          # each training window the integral of their velocities over its span
anchor_stride: 10         # frames between neighbouring anchors' centres (anchor_frames > 0)
refit_below: 0.99         # anchor_frames > 0: a window whose contrast gain under the anchors' motion is below this is
                          # fitted on its own events too (keeps the sharper fit); 1.0 refits any gain < 1, but gains
                          # just under 1 are the noise of short windows, whose own fits overfit it (BENCHMARKS)
