# Every default of the event simulator (`fastev simulate`, fastev.sim.simulate), in one place.
# Presets and user files override parts of it under the key `simulate:`; on the command line
# `fastev simulate width=64 events.contrast_threshold=0.3` (keys relative to `simulate`).
# Units: metres (of the normalised scene), seconds, pixels, degrees where the key says _deg.
# World axes: z up; camera poses camera-to-world with OpenCV axes (x right, y down, z forward).

name: null                # scene name in scene.yaml; null: "builtin" or the mesh file's stem
scene: builtin            # builtin (textured primitives made in code, no file) | mesh (an OBJ file)
mesh_path: null           # scene: mesh -> the OBJ file (v, vt, f; polygons are fan-triangulated); unused otherwise
texture_path: null        # image for the mesh's UVs (vt); null: the procedural `material` below
mesh_up_axis: y           # the mesh file's up axis (x | y | z), turned to world +z (OBJ files are mostly y-up)
scene_radius: 1.0         # the mesh is centred and scaled to fit this sphere (EventNeRF: the unit sphere)
aabb_margin: 0.05         # scene.yaml bounds.aabb = the normalised mesh's box grown by this on every side
seed: 0                   # one seed for everything random (texture noise, thresholds, noise events)
device: auto              # Warp device for rendering: auto (cuda if present) | cpu | cuda
threads: 0                # CPU rendering threads (0: all cores); results do not depend on it

# ---------------------------------------------------------------- sensor and camera
width: 346                # pixels (DAVIS346)
height: 260
color: mono               # mono | bayer_rggb (colour events through an RGGB mosaic, as EventNeRF)
fov_deg: null             # horizontal field of view; null: frame the bounding sphere from the path's closest point
frame_margin: 1.05        # automatic framing: the sphere's angular radius is enlarged by this factor

# ---------------------------------------------------------------- camera path
trajectory: orbit         # orbit (below) | file (trajectory_file: its samples are the views)
trajectory_file: null     # .txt lines `t px py pz qx qy qz qw` (camera centre, camera-to-world quaternion) or
                          # .npz with timestamps [F] and poses [F, 4, 4] camera-to-world, in the normalised frame
views: 1000               # orbit: rendered views (the trajectory's frames), evenly spaced over [0, duration]
duration: 1.0             # orbit: seconds (EventNeRF: 1000 views of one 360-degree orbit in 1 s)
orbit:
  radius: 3.0             # distance of the camera from the origin, metres
  elevation_deg: 20.0     # mean height of the camera above the xy plane, degrees
  wobble_deg: 10.0        # amplitude of the elevation's sine wobble, degrees (more views from above and below)
  wobble_cycles: 2.0      # wobble periods over the duration
  turns: 1.0              # revolutions about z over the duration (counter-clockwise seen from above)
  start_azimuth_deg: 0.0  # azimuth at t = 0, degrees from +x

# ---------------------------------------------------------------- appearance
background: 0.6235294117647059  # display value behind the object: 159/255, EventNeRF's grey (makes no events)
lighting:                 # fixed in the world, so shading does not change with the view (brightness constancy)
  direction: [0.4, -0.3, 0.85]  # toward a distant light (normalised)
  ambient: 0.3            # linear-light shade = ambient + diffuse * max(0, n . light); ambient + diffuse <= 1
  diffuse: 0.7
noise_waves: 8            # plane waves summed by the "noise" material
material:                 # procedural colour of an untextured mesh, evaluated at the 3-D surface point
  kind: checker           # checker (3-D checker, cells 1/frequency) | noise (random plane waves)
  frequency: 5.0          # 1 / metres of the normalised scene
  sharpness: 3.0          # edge steepness: pattern = 0.5 + 0.5 tanh(sharpness * s)
  color_a: [0.10, 0.12, 0.30]   # RGB display values where the pattern is 0
  color_b: [0.95, 0.90, 0.75]   # ... and where it is 1
builtin:                  # the built-in scene (read only when scene: builtin)
  segments: 64            # tessellation of spheres and tori (segments around; half as many rings)
  primitives:             # shape sphere (radius) | torus (radius, tube, axis) | box (size, axis); material index
    - {shape: sphere, center: [0.0, 0.0, 0.05], radius: 0.55, material: 0}
    - {shape: torus, center: [0.0, 0.0, 0.0], radius: 0.85, tube: 0.15, axis: [0.35, 0.0, 1.0], material: 1}
    - {shape: box, center: [0.45, -0.5, -0.55], size: [0.45, 0.45, 0.45], axis: [0.2, 0.3, 1.0], material: 2}
  materials:
    - {kind: checker, frequency: 5.0, sharpness: 3.0, color_a: [0.08, 0.12, 0.35], color_b: [0.95, 0.90, 0.75]}
    - {kind: noise, frequency: 2.5, sharpness: 2.5, color_a: [0.10, 0.06, 0.04], color_b: [0.95, 0.55, 0.15]}
    - {kind: checker, frequency: 8.0, sharpness: 3.0, color_a: [0.10, 0.45, 0.15], color_b: [0.90, 0.95, 0.85]}

# ---------------------------------------------------------------- event camera model (ESIM / v2e)
events:
  contrast_threshold: 0.25      # C+ (positive events), log units; scene.yaml records (C+ + C-) / 2
  contrast_threshold_neg: null  # C- ; null: the same as contrast_threshold
  threshold_sigma: 0.03         # per-pixel Gaussian spread of C+ and C- (drawn once per pixel)
  threshold_min: 0.01           # a pixel's threshold is clipped below at this
  log_eps: 0.1                  # L = log(log_eps + v**gamma), v the display value (EventNeRF synthetic: 0.1)
  gamma: 2.2
  adaptive_fraction: 0.5        # adaptive frame rate: cut a view interval into ceil(max|dL| / (fraction * C))
  max_subdivisions: 4           # ... equal parts, at most this many (1: views only; 8: finer timestamps, twice the time)
  refractory: 0.0               # seconds after an event during which a pixel's crossings are dropped (0: off)
  shot_noise_rate: 0.0          # random events, Hz per pixel (0: off)
  leak_rate: 0.0                # leak (positive) events, Hz per pixel (0: off)

# ---------------------------------------------------------------- ground truth and preview
gt:
  every: 10               # a test view after every 10th view frame (100 of the 1000)
  offset: 0.5             # ... this fraction of a frame interval later, so no test view is a window endpoint
  flow_dt: 1.0e-4         # seconds of the central difference that gives the optical flow
preview:
  enabled: true           # write preview.png (middle test view | its events) into the scene folder
  window_frames: 50       # events of this many frames before that view
