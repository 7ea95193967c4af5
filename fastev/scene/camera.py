"""Pinhole camera with optional radial-tangential (OpenCV / Brown-Conrady) distortion.

Axes are OpenCV's: x right, y down, z forward (the camera looks along +z). Pixel (u, v) has its
centre at integer coordinates (u = column, v = row), as OpenCV and EventNeRF.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import InputError
from .fields import integer, number, numbers

__all__ = ["PinholeCamera"]


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics in pixels: fx, fy focal lengths, cx, cy principal point; sensor width x height.

    ``distortion``: (k1, k2, p1, p2, k3) OpenCV coefficients; all zero for an ideal pinhole.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals) or self.fx <= 0 or self.fy <= 0:
            raise InputError("camera", "intrinsics", "finite fx, fy > 0 and finite cx, cy", str(vals))
        if self.width <= 0 or self.height <= 0:
            raise InputError("camera", "sensor size", "positive width and height", f"{self.width} x {self.height}")
        d = tuple(float(v) for v in self.distortion)
        if len(d) != 5 or not all(np.isfinite(d)):
            raise InputError("camera", "distortion", "5 finite coefficients (k1, k2, p1, p2, k3)", str(self.distortion))
        object.__setattr__(self, "distortion", d)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_fov(cls, width: int, height: int, fov_x_deg: float) -> "PinholeCamera":
        """Ideal pinhole with the given horizontal field of view, principal point at the centre."""
        f = 0.5 * width / np.tan(np.deg2rad(fov_x_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int, distortion=None) -> "PinholeCamera":
        K = np.asarray(K, dtype=np.float64)
        dist = tuple(distortion) + (0.0,) * (5 - len(distortion)) if distortion is not None else (0.0,) * 5
        return cls(
            float(K[0, 0]),
            float(K[1, 1]),
            float(K[0, 2]),
            float(K[1, 2]),
            int(width),
            int(height),
            tuple(float(v) for v in dist[:5]),
        )

    # ------------------------------------------------------------------ facts
    @property
    def K(self) -> np.ndarray:
        """[3, 3] float64 intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def distorted(self) -> bool:
        return any(v != 0.0 for v in self.distortion)

    def to_dict(self) -> dict:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
            "distortion": list(self.distortion),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "camera") -> "PinholeCamera":
        """A camera from ``to_dict``'s mapping (scene.yaml ``camera``); every value is checked, and a
        bad one is an InputError naming ``where`` and the key (``camera.fx``). ``distortion`` may be
        left out here (zeros); ``Scene.load`` requires it."""
        prefix = "camera."
        if not isinstance(d, dict):
            raise InputError(where, "camera", "a mapping with fx, fy, cx, cy, width, height, distortion", repr(d))
        for k in ("fx", "fy", "cx", "cy", "width", "height"):
            if d.get(k) is None:
                raise InputError(where, prefix + k, "a value")
        fx, fy = (number(d[k], where, prefix + k, above=0) for k in ("fx", "fy"))
        cx, cy = (number(d[k], where, prefix + k) for k in ("cx", "cy"))
        width, height = (integer(d[k], where, prefix + k, minimum=1) for k in ("width", "height"))
        dist = d.get("distortion")
        dist = (0.0,) * 5 if dist is None else numbers(dist, where, prefix + "distortion", 5, "k1 k2 p1 p2 k3")
        return cls(fx, fy, cx, cy, width, height, dist)

    # ------------------------------------------------------------------ projection
    def undistort_points(self, u: np.ndarray, v: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
        """Pixels -> normalised ideal image coordinates (x/z, y/z), inverting the distortion.

        u, v: [N] float64 pixels. Fixed-point iteration as OpenCV's undistortPoints.
        """
        x = (np.asarray(u, np.float64) - self.cx) / self.fx
        y = (np.asarray(v, np.float64) - self.cy) / self.fy
        if not self.distorted:
            return x, y
        k1, k2, p1, p2, k3 = self.distortion
        x0, y0 = x.copy(), y.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = (x0 - dx) / radial
            y = (y0 - dy) / radial
        return x, y

    def distort_normalised(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised ideal coordinates -> pixels, applying the distortion."""
        k1, k2, p1, p2, k3 = self.distortion
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return self.fx * xd + self.cx, self.fy * yd + self.cy

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[N, 3] camera-frame points (metres) -> pixel (u, v), [N] each; z <= 0 gives NaN."""
        p = np.asarray(points_cam, np.float64)
        z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
        return self.distort_normalised(p[:, 0] / z, p[:, 1] / z)

    def pixel_directions(self) -> np.ndarray:
        """[height, width, 3] float32 unit ray directions in the camera frame for every pixel centre."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        x, y = self.undistort_points(u.ravel(), v.ravel())
        d = np.stack([x, y, np.ones_like(x)], -1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d.reshape(self.height, self.width, 3).astype(np.float32)


def rays_from_directions(
    dirs_cam: torch.Tensor,  # [R, 3] unit directions, camera frame
    c2w: torch.Tensor,  # [R, 4, 4] or [4, 4] camera-to-world, OpenCV axes
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space ray origins and unit directions, each [R, 3]."""
    if c2w.dim() == 2:
        rot, trans = c2w[:3, :3], c2w[:3, 3]
        d = dirs_cam @ rot.T
        o = trans.expand_as(d)
    else:
        rot, trans = c2w[:, :3, :3], c2w[:, :3, 3]
        d = torch.einsum("rij,rj->ri", rot, dirs_cam)
        o = trans
    return o.contiguous(), torch.nn.functional.normalize(d, dim=-1).contiguous()
