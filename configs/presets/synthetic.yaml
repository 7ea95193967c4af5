# Synthetic scenes (simulator, EventNeRF synthetic): C 0.25 and eps 0.1 come from the scene.
train:
  window: {max_frames: 50}
