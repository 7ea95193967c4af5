"""Ground-truth renderer for a static triangle mesh: Warp ray casting (``wp.Mesh`` + ``mesh_query_ray``).

One kernel launch renders every pixel of a frame: intensity (RGB display values in [0, 1]),
depth (metres along the optical axis, 0 on background), foreground mask and the world point hit.
Lighting is fixed in the world (Lambertian with a distant light plus ambient), so a surface
point looks the same from every view: brightness constancy holds, as the event model assumes.
Shading happens in linear light (display**gamma) and is converted back to display values.
Runs on Warp's CPU backend or on CUDA; the same kernel serves both.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from ..errors import InputError
from ..scene.camera import PinholeCamera
from .mesh import MATERIAL_KINDS, TriangleMesh
from .settings import WHERE, Section

__all__ = ["Shading", "Frame", "Renderer", "optical_flow", "resolve_device", "fov_to_frame", "cpu_threads"]


@dataclass(frozen=True)
class Shading:
    """Fixed world lighting and the background.

    light: unit vector toward a distant light (world axes, z up); ambient + diffuse <= 1 keeps
    display values in [0, 1]; background: constant display value behind the object (EventNeRF
    grey 159/255: no events from the background); gamma: display value v <-> linear v**gamma.
    """

    light: tuple[float, float, float]
    ambient: float
    diffuse: float
    background: float
    gamma: float

    @classmethod
    def from_section(cls, s: Section, gamma: float) -> "Shading":
        lt = s.section("lighting")
        d = np.array(lt.vector("direction", 3))
        if np.linalg.norm(d) == 0:
            raise lt.fail("direction", "a non-zero direction [x, y, z] toward the light", list(d))
        ambient = lt.number("ambient", lo=0, hi=1)
        diffuse = lt.number("diffuse", lo=0, hi=1)
        if ambient + diffuse > 1:
            raise lt.fail("diffuse", f"ambient + diffuse <= 1 (ambient is {ambient})", diffuse)
        return cls(
            light=tuple(d / np.linalg.norm(d)),
            ambient=ambient,
            diffuse=diffuse,
            background=s.number("background", lo=0, hi=1),
            gamma=gamma,
        )


@dataclass(frozen=True)
class Frame:
    """One rendered view. rgb: [H, W, 3] float32 display values in [0, 1]; depth: [H, W] float32
    metres along the optical axis (0 = background); mask: [H, W] bool foreground; points:
    [H, W, 3] float32 world points hit (zeros on background), or None when not asked for."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    points: np.ndarray | None


def resolve_device(name: str) -> str:
    """'auto' -> 'cuda' if Warp sees a CUDA device, else 'cpu'; 'cuda' without one is an InputError."""
    _init_warp()
    has_cuda = wp.get_cuda_device_count() > 0
    if name == "auto":
        return "cuda" if has_cuda else "cpu"
    if name == "cuda" and not has_cuda:
        raise InputError(WHERE, "simulate.device", "auto or cpu (Warp finds no CUDA device here)", "'cuda'")
    return name


def cpu_threads(requested: int) -> int:
    """Rendering threads for ``requested`` (0: every core this process may use)."""
    if requested > 0:
        return requested
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _init_warp() -> None:
    with wp.ScopedLogLevel(wp.LOG_WARNING):
        wp.init()


@wp.func
def _pattern(kind: int, freq: float, sharp: float, p: wp.vec3, waves: wp.array(dtype=wp.vec4)) -> float:
    s = float(0.0)
    if kind == 0:  # 3-D checker
        s = wp.sin(wp.pi * freq * p[0]) * wp.sin(wp.pi * freq * p[1]) * wp.sin(wp.pi * freq * p[2])
    else:  # sum of plane waves, unit variance
        for k in range(waves.shape[0]):
            w = waves[k]
            s += wp.sin(2.0 * wp.pi * freq * (w[0] * p[0] + w[1] * p[1] + w[2] * p[2]) + w[3])
        s *= wp.sqrt(2.0 / float(waves.shape[0]))
    return 0.5 + 0.5 * wp.tanh(sharp * s)


@wp.func
def _texel(tex: wp.array3d(dtype=wp.float32), y: int, x: int) -> wp.vec3:
    h = tex.shape[0]
    w = tex.shape[1]
    yy = ((y % h) + h) % h
    xx = ((x % w) + w) % w
    return wp.vec3(tex[yy, xx, 0], tex[yy, xx, 1], tex[yy, xx, 2])


@wp.func
def _sample_texture(tex: wp.array3d(dtype=wp.float32), uv: wp.vec2) -> wp.vec3:
    """Bilinear, repeating; OBJ convention: v = 0 is the image's bottom row."""
    x = (uv[0] - wp.floor(uv[0])) * float(tex.shape[1]) - 0.5
    y = (1.0 - (uv[1] - wp.floor(uv[1]))) * float(tex.shape[0]) - 0.5
    x0 = wp.floor(x)
    y0 = wp.floor(y)
    fx = x - x0
    fy = y - y0
    ix = int(x0)
    iy = int(y0)
    top = _texel(tex, iy, ix) * (1.0 - fx) + _texel(tex, iy, ix + 1) * fx
    bottom = _texel(tex, iy + 1, ix) * (1.0 - fx) + _texel(tex, iy + 1, ix + 1) * fx
    return top * (1.0 - fy) + bottom * fy


@wp.kernel
def _render_kernel(
    mesh: wp.uint64,
    indices: wp.array(dtype=wp.int32),  # [3M] vertex indices of the faces
    normals: wp.array(dtype=wp.vec3),  # [N] unit vertex normals
    corner_uv: wp.array(dtype=wp.vec2),  # [3M] texture coordinates (if use_texture)
    texture: wp.array3d(dtype=wp.float32),  # [Ht, Wt, 3] RGB display values
    use_texture: int,
    face_material: wp.array(dtype=wp.int32),  # [M]
    mat_kind: wp.array(dtype=wp.int32),  # [K] 0 checker, 1 noise
    mat_freq: wp.array(dtype=wp.float32),  # [K] 1 / metres
    mat_sharp: wp.array(dtype=wp.float32),  # [K]
    mat_a: wp.array(dtype=wp.vec3),  # [K] RGB
    mat_b: wp.array(dtype=wp.vec3),  # [K] RGB
    waves: wp.array(dtype=wp.vec4),  # [Q] noise plane waves
    light: wp.vec3,
    ambient: float,
    diffuse: float,
    inv_gamma: float,
    background: float,
    origin: wp.vec3,  # camera centre, world metres
    rot: wp.mat33,  # camera-to-world rotation (OpenCV axes)
    dirs: wp.array(dtype=wp.vec3),  # [P] unit ray directions, camera frame
    out_rgb: wp.array(dtype=wp.vec3),  # [P]
    out_depth: wp.array(dtype=wp.float32),  # [P]
    out_point: wp.array(dtype=wp.vec3),
):  # [P]
    i = wp.tid()
    dc = dirs[i]
    d = rot * dc
    q = wp.mesh_query_ray(mesh, origin, d, 1.0e6)
    if not q.result:
        out_rgb[i] = wp.vec3(background, background, background)
        out_depth[i] = 0.0
        out_point[i] = wp.vec3(0.0, 0.0, 0.0)
        return
    f = q.face
    u = q.u
    v = q.v
    p = origin + d * q.t
    ng = q.normal
    ns = wp.normalize(
        normals[indices[3 * f]] * u + normals[indices[3 * f + 1]] * v + normals[indices[3 * f + 2]] * (1.0 - u - v)
    )
    if wp.dot(ng, d) > 0.0:  # the ray sees the back of the face: shade that side
        ng = -ng
        ns = -ns
    if wp.dot(ns, ng) < 0.0:
        ns = ng
    albedo = wp.vec3(0.0, 0.0, 0.0)
    if use_texture != 0:
        uv = corner_uv[3 * f] * u + corner_uv[3 * f + 1] * v + corner_uv[3 * f + 2] * (1.0 - u - v)
        albedo = _sample_texture(texture, uv)
    else:
        m = face_material[f]
        a = _pattern(mat_kind[m], mat_freq[m], mat_sharp[m], p, waves)
        albedo = mat_a[m] * (1.0 - a) + mat_b[m] * a
    shade = ambient + diffuse * wp.max(wp.dot(ns, light), 0.0)
    s = wp.pow(shade, inv_gamma)  # (albedo**gamma * shade)**(1/gamma) = albedo * shade**(1/gamma)
    out_rgb[i] = wp.vec3(
        wp.clamp(albedo[0] * s, 0.0, 1.0), wp.clamp(albedo[1] * s, 0.0, 1.0), wp.clamp(albedo[2] * s, 0.0, 1.0)
    )
    out_depth[i] = q.t * dc[2]
    out_point[i] = p


class Renderer:
    """Renders ``mesh`` through ``camera`` from any camera-to-world pose.

    ``threads`` CPU threads render frames side by side in :meth:`render_many` (Warp's CPU backend
    runs one kernel launch on one core, and releases the GIL while it runs); on CUDA one thread.
    Each thread has its own output buffers, so the frames are the same for any thread count.
    Use as a context manager (or call :meth:`close`) to stop the threads.

    >>> with Renderer(mesh, PinholeCamera.from_fov(48, 36, 40.0), shading) as r:  # doctest: +SKIP
    ...     frame = r.render(look_at(np.array([3.0, 0, 1]), np.zeros(3)))
    """

    def __init__(
        self, mesh: TriangleMesh, camera: PinholeCamera, shading: Shading, device: str = "cpu", threads: int = 1
    ):
        _init_warp()
        self.mesh = mesh
        self.camera = camera
        self.shading = shading
        self.device = device
        dev = device
        arr = lambda a, dtype: wp.array(np.ascontiguousarray(a), dtype=dtype, device=dev)  # noqa: E731
        self._points = arr(mesh.vertices.astype(np.float32), wp.vec3)
        self._indices = arr(mesh.faces.astype(np.int32).ravel(), wp.int32)
        self._wp_mesh = wp.Mesh(points=self._points, indices=self._indices)
        self._normals = arr(mesh.normals.astype(np.float32), wp.vec3)
        use_texture = mesh.texture is not None and mesh.corner_uv is not None
        self._use_texture = int(use_texture)
        self._corner_uv = arr(mesh.corner_uv.reshape(-1, 2) if use_texture else np.zeros((1, 2), np.float32), wp.vec2)
        self._texture = wp.array(
            mesh.texture if use_texture else np.zeros((1, 1, 3), np.float32), dtype=wp.float32, device=dev
        )
        self._face_material = arr(mesh.face_material.astype(np.int32), wp.int32)
        mats = mesh.materials
        self._mat_kind = arr(np.array([MATERIAL_KINDS.index(m.kind) for m in mats], np.int32), wp.int32)
        self._mat_freq = arr(np.array([m.frequency for m in mats], np.float32), wp.float32)
        self._mat_sharp = arr(np.array([m.sharpness for m in mats], np.float32), wp.float32)
        self._mat_a = arr(np.array([m.color_a for m in mats], np.float32), wp.vec3)
        self._mat_b = arr(np.array([m.color_b for m in mats], np.float32), wp.vec3)
        self._waves = arr(mesh.waves.astype(np.float32), wp.vec4)
        self._dirs = arr(camera.pixel_directions().reshape(-1, 3), wp.vec3)
        self.threads = 1 if device != "cpu" else max(1, int(threads))
        n = camera.width * camera.height
        self._slots = [
            (
                wp.empty(n, dtype=wp.vec3, device=dev),
                wp.empty(n, dtype=wp.float32, device=dev),
                wp.empty(n, dtype=wp.vec3, device=dev),
            )
            for _ in range(self.threads)
        ]
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        with wp.ScopedLogLevel(wp.LOG_WARNING):
            wp.load_module(device=dev)

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def render(
        self,
        c2w: np.ndarray,  # [4, 4] camera-to-world, OpenCV axes
        points: bool = False,
    ) -> Frame:
        """Render one view; ``points`` also returns the world points hit (for optical flow)."""
        return self._render(c2w, points, 0)

    def render_many(
        self,
        poses: np.ndarray,  # [K, 4, 4] camera-to-world, OpenCV axes
        post: Callable[[Frame], Any] | None = None,
        points: bool = False,
    ) -> list:
        """Render K views on the renderer's threads; returns ``post(frame)`` (or the frame) for each,
        in the order of ``poses``. ``post`` runs on the rendering thread (keep it thread-safe)."""
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)

        def job(slot: int, chunk: np.ndarray) -> list:
            out = []
            for P in chunk:
                fr = self._render(P, points, slot)
                out.append(post(fr) if post is not None else fr)
            return out

        if self._pool is None or len(poses) < 2:
            return job(0, poses)
        chunks = np.array_split(poses, min(self.threads, len(poses)))
        results = self._pool.map(job, range(len(chunks)), chunks)
        return [x for part in results for x in part]

    def _render(self, c2w: np.ndarray, points: bool, slot: int) -> Frame:
        sh = self.shading
        c2w = np.asarray(c2w, dtype=np.float64)
        rgb, depth_buf, point = self._slots[slot]
        wp.launch(
            _render_kernel,
            dim=self.camera.width * self.camera.height,
            device=self.device,
            inputs=[
                self._wp_mesh.id,
                self._indices,
                self._normals,
                self._corner_uv,
                self._texture,
                self._use_texture,
                self._face_material,
                self._mat_kind,
                self._mat_freq,
                self._mat_sharp,
                self._mat_a,
                self._mat_b,
                self._waves,
                wp.vec3(*sh.light),
                sh.ambient,
                sh.diffuse,
                1.0 / sh.gamma,
                sh.background,
                wp.vec3(*c2w[:3, 3]),
                wp.mat33(*c2w[:3, :3].ravel()),
                self._dirs,
            ],
            outputs=[rgb, depth_buf, point],
        )
        h, w = self.camera.height, self.camera.width
        depth = depth_buf.numpy().reshape(h, w).copy()
        return Frame(
            rgb=rgb.numpy().reshape(h, w, 3).copy(),
            depth=depth,
            mask=depth > 0,
            points=point.numpy().reshape(h, w, 3).copy() if points else None,
        )


def optical_flow(
    camera: PinholeCamera,
    points: np.ndarray,  # [H, W, 3] world points seen at time t (metres)
    mask: np.ndarray,  # [H, W] bool foreground
    c2w_before: np.ndarray,  # [4, 4] pose at t - dt / 2
    c2w_after: np.ndarray,  # [4, 4] pose at t + dt / 2
    dt: float,
) -> np.ndarray:
    """[H, W, 2] float32 optical flow (du/dt, dv/dt) in pixels per second, 0 on background.

    Each static surface point is projected at t - dt/2 and t + dt/2 (central difference).
    """
    X = points[mask].astype(np.float64)
    uv = []
    for P in (c2w_before, c2w_after):
        cam = (X - P[:3, 3]) @ P[:3, :3]  # R^T (X - c), row form
        u, v = camera.project(cam)
        uv.append(np.stack([u, v], -1))
    flow = np.zeros(mask.shape + (2,), np.float32)
    f = (uv[1] - uv[0]) / dt
    flow[mask] = np.where(np.isfinite(f), f, 0.0)
    return flow


def fov_to_frame(radius: float, distance: float, margin: float, width: int, height: int) -> float:
    """Horizontal field of view (degrees) at which a sphere of ``radius`` seen from ``distance``
    fills the shorter image side, enlarged by ``margin`` (>= 1)."""
    if distance <= radius:
        raise ValueError("the camera is inside the scene's bounding sphere")
    half = math.asin(radius / distance) * margin
    t = math.tan(half)
    if min(width, height) == height:
        t *= width / height
    return math.degrees(2 * math.atan(t))
