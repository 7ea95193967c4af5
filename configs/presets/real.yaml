# Real recordings (EventNeRF real settings): C 0.1 unless the scene knows better, eps 1e-5, longer windows.
train:
  event: {log_eps: 1.0e-5}
  window: {max_frames: 100}
