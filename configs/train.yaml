# Every training default of fastev, in one place. Presets in configs/presets/ override parts of it;
# the command line overrides any entry: `fastev train SCENE train.steps=500 losses.grad.weight=0`
# (keys below are relative to `train`, write them as train.<key>).

arch: hashgrid            # hashgrid (Taichi hash grid + occupancy marching) | mlp (EventNeRF baseline)
steps: 5000               # optimiser steps
time_budget_s: null       # stop after this many seconds of training (null: run all steps)
seed: 0
device: auto              # auto (cuda if present) | cpu | cuda

event:
  contrast_threshold: null  # C; null: the scene's (scene.yaml contrast_threshold), else default_contrast_threshold
  log_eps: null             # eps in log(I^gamma + eps); null: the scene's (simulator), else default_log_eps
  gamma: null               # gamma in log(I^gamma + eps); null: the scene's (simulator), else default_gamma
  default_contrast_threshold: 0.25  # C of a scene that records none (EventNeRF synthetic)
  default_log_eps: 0.1      # eps of a scene that records none (EventNeRF synthetic)
  default_gamma: 2.2        # gamma of a scene that records none (EventNeRF)
  background: 0.6235294     # constant grey 159/255 behind the object (EventNeRF)
  learn_threshold: false    # optimise log C jointly (Robust e-NeRF / SaENeRF style)
  pixel_thresholds: false   # learn a per-pixel log-threshold offset for each polarity (C+ where a window's net
                            # polarity is > 0, C- where < 0), relative to C (mean 0 over the pixels seen): real
                            # sensors' thresholds vary from pixel to pixel (docs/BENCHMARKS.md "Noise robustness")
  pixel_threshold_lr: 0.05  # Adam step of the offsets (chosen on a simulated threshold spread; BENCHMARKS)
  pixel_threshold_reg: 0.1  # weight of the offsets' mean square (on the step's event pixels), pulling them to 0
  pixel_threshold_after: 0  # steps before the offsets start to learn (the field first learns with one C)
  pixel_threshold_local_px: null  # null: after each step the offsets are centred on their mean over all pixels
                            # seen; R: on the mean of the seen ones within about R pixels (each polarity; a tent of
                            # two boxes), so that only the pixel-to-pixel part is learned: a truer map of the
                            # sensor's thresholds, not better images (docs/BENCHMARKS.md "Noise robustness")
  refractory_s: null        # the sensor's refractory period, seconds: windows where a pixel fired at its top rate
                            # (two events closer than refractory_slack * this) may have lost crossings, and the
                            # event loss takes their sum as a lower bound only; scene: the period scene.yaml records
                            # (Robust e-NeRF's calibration, the simulator's); null: off (EventNeRF's, the paper's loss)
  refractory_slack: 2.0     # >= 1; a blind pixel's next event comes within one crossing interval after the period
  refractory_grad: true     # the gradient loss takes those windows' sums as lower bounds too

window:
  max_frames: 50            # window length per end view drawn once from U[1, max_frames] (EventNeRF synthetic 50, real 100)
  min_frames: 1
  seed: 0                   # window lengths are seeded so priors and training agree
  windows_per_step: 4       # windows sampled per step (rays are split evenly among them)
  end_frames: all           # all: every frame after the first ends a window (a start before frame 0 is clipped
                            # to it), so the early views train too | after_max: from frame 1 + max_frames on
                            # (EventNeRF's loader: no window is clipped and frame 0, whose events may predate
                            # the recording's start, begins none)
  events_only_fps: 1000     # fastev priors on a recording without poses: frames cut at this rate

sampling:
  strategy: density_patches # density_patches (PAEv3d) | eventnerf_pixels | random_patches | anchor_patches
  rays_per_step: 4096       # pixels per step, per pose (each pixel is rendered at both ends of its window); on
                            # N GPUs (fastev train --gpus N) per GPU: a step of N x this (docs/USAGE.md)
  adaptive_rays: true       # hashgrid: scale the ray count so a step marches about target_samples samples
  target_samples: 262144
  max_rays_per_step: 65536
  max_samples_per_step: 1048576 # hashgrid: a step marching more keeps only its leading pixels (null: no cap)
  event_fraction: 0.9       # eventnerf_pixels: share of rays on pixels with non-zero net polarity
  with_replacement: true    # eventnerf_pixels: every pixel an independent draw (cheapest) | false: EventNeRF's,
                            # no pixel twice in a share (event pixels repeat only where a window has fewer)
  patch_size: 2             # n of the n x n patches
  density_rule: linear      # linear (paper: p ~ n_e + offset) | quotas (released code: 5/25/25/25/176 of 256)
  linear_offset: 1.0        # f(n_e) = n_e + offset, so empty patches are still drawn
  quotas: [5, 25, 25, 25, 176]
  prefetch: true            # draw the next step's pixels on a worker thread while this step's backward is queued
                            # (the same pixels: every draw is seeded by its step) | false: in the step

losses:
  event: {weight: 1.0}
  grad: {weight: 0.01, max_flow_px: 4.0, min_flow_px: 0.0}  # gradient loss: L1(-grad(log I) . flow, E), on
                            # pixels whose prior displacement is in [min_flow_px, max_flow_px] (max null: no bound);
                            # beyond ~4 px the linear model predicts the simulator's events worse than zero does
                            # (tools/check_event_model.py), and below ~1 px too (quantised events)
  ldist: {weight: 0.0}      # mlp: mip-NeRF 360's distortion loss on the end rays' weights at both levels, in the
                            # field's length unit (EventNeRF's synthetic configs: 1e-4, sphere radii); on colour
                            # scenes taken 3x, as EventNeRF's event loss averages 3 channels of which a mosaic
                            # pixel has one. 0 for the hash grid: its occupancy grid already keeps samples off
                            # empty space
  geo: {weight: 0.01, opacity_threshold: 0.25, opacity_warmup_steps: 2000, flow: derotated}
                            # geometry loss: L1(s / max s, D_min / D) per window on event rays; s = flow: magnitude
                            # (the paper's |F|) or derotated (the inverse distance the flow implies once the known
                            # camera rotation is removed; on orbits |F| does not follow the inverse depth, the
                            # de-rotated flow does: tools/check_geometry_prior.py)

hashgrid:
  n_levels: 16
  n_features: 2
  log2_table_size: 19
  base_resolution: 16
  finest_resolution: 2048
  hidden: 64
  geo_features: 15
  color_layers: 2
  lr: 0.01
  eps: 1.0e-15
  weight_decay: 1.0e-6
  grid_resolution: 128
  grid_cascades: 1
  grid_ema_decay: 0.95
  grid_threshold: 0.01
  grid_warmup_steps: 256
  grid_update_every: 16
  grid_reopen_opacity: null  # an opacity in (0, 1]: a step reopens the grid cells along its rays that saw events
                             # yet rendered less opaque than this (a way back for cells pruned before the field
                             # learned them); null: off
  step_size: 0.0016914558    # sqrt(3) / 1024 of the unit-radius scene
  max_samples_per_ray: 1024
  render_max_samples: 128    # whole-view renders (validation, eval, render): a ray with more samples in occupied cells
                             # (every ray while the grid is still full) merges runs of them into this many
  render_min_transmittance: 1.0e-4  # whole-view renders stop a ray once its transmittance is below this
  density_bias: -1.0         # initial density offset before exp
  half_table_reads: false    # the hash encoding's forward reads a float16 copy of its table (gradients stay float32)

mlp:
  pos_freqs: 12
  dir_freqs: 4
  depth: 8
  width: 256
  skip: 4                  # the encoded position joins again after this layer
  activation: tanh         # hidden layers: tanh (EventNeRF's configs) | relu (NeRF's)
  sigma_init_gain: 5.0     # density head: Xavier gain and bias std of EventNeRF's init (0: PyTorch's default)
  coarse_samples: 64
  fine_samples: 128
  lr: 0.0005
  use_viewdirs: true
  chunk: 32768
  amp: false               # float16 autocast with one GradScaler for both networks (EventNeRF's torch.cuda.amp);
                           # CUDA only: on the CPU the MLP runs in float32 (bfloat16, the CPU's half type, has 3
                           # fewer mantissa bits than EventNeRF's float16 and is no faster without bf16 units)
  ray_bounds: box          # box: one near/far for every ray, covering the scene box from every camera, cut into
                           # equal bins | sphere: EventNeRF's, each ray from 1e-4 sphere radii to where it leaves
                           # the scene's sphere, its coarse points from near to far jittered between midpoints
  frame: world             # the coordinates the networks see: world (metres) | sphere (EventNeRF's normalised
                           # frame: the sphere's centre at 0, its radius 1; positional encoding and density in it)
  sphere: null             # ray_bounds / frame sphere: null: centred on the mean camera centre, radius 1.1 x the
                           # farthest camera or box corner (NeRF++'s normalisation, which EventNeRF's data follows);
                           # or [cx, cy, cz, radius] metres holding every camera ([0, 0, 0, 1]: EventNeRF's own frame)
  shared_start_samples: false  # true: a window's start ray takes its end ray's depths (coarse and fine) and far
                           # bound, as EventNeRF renders the previous pose; false: each ray samples itself

near: null                  # metres; null: from the scene bounds and the camera distance
far: null
min_camera_travel: 0.01     # the camera centre must move this share of its distance to the scene's box (parallax
                            # angle, radians; fastev/scene/travel.py), else training stops before it starts: a
                            # camera that only rotates leaves a radiance field's depth unobservable; 0: train anyway

log_every: 50
value_checks_every: 100     # check the kernels' input values (NaN, ranges: a reduction and a host sync per op call) every N steps, step 0 included; 1 = every step (a step waits on the device for each check). Between checked steps a NaN still shows in the loss (train.divergence)
tensorboard: auto           # also write RUN/tensorboard scalars: auto (when the tensorboard package is installed) | true | false
val_every: 1000             # validation renders (images) every N steps; 0 = never
val_views: 2
checkpoint_every: 1000
keep_checkpoints: 2
divergence:
  max_loss: 1.0e+6          # a loss above this (or NaN/inf) counts as divergence
  max_rollbacks: 3          # rollbacks to the last good checkpoint before giving up
  lr_decay_on_rollback: 0.5
progress: true
