# Novel-view rendering defaults (fastev render RUN).
trajectory: orbit           # orbit | file
views: 60
radius: null                # null: the mean camera distance of the training trajectory
elevation_deg: 20.0
fps: 24
video: auto                 # H.264 mp4 (extra fastev[video]); auto: where installed, else PNG frames and a note
depth: true
mesh: false                 # marching cubes of the density (needs scikit-image)
mesh_resolution: 128
mesh_threshold: 10.0
chunk_rays: 16384
