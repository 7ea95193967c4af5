"""Scenes: events, camera, trajectory, ground truth; readers, writers and the simulator's output."""

from .camera import PinholeCamera
from .events import EventStream
from .scene import GroundTruth, Scene, SceneMeta
from .trajectory import Trajectory, look_at

__all__ = ["EventStream", "PinholeCamera", "Trajectory", "Scene", "SceneMeta", "GroundTruth", "look_at"]
