"""fastev: event-camera 3D reconstruction (PAEv3d priors on a Taichi hash-grid NeRF)."""

__version__ = "0.1.0"
