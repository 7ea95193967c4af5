"""The built-in procedural scene: textured primitives (sphere, torus, box) built as meshes in code.

It needs no file, so the default demo and the tests run anywhere. The primitives, their sizes
and their materials come from ``simulate.builtin`` in ``configs/simulate.yaml``; the assembled
mesh is normalised to ``scene_radius`` (the unit sphere, as EventNeRF's scenes).
"""

from __future__ import annotations

import numpy as np

from .mesh import Material, TriangleMesh, normalise_vertices, vertex_normals
from .settings import Section

__all__ = ["build_builtin_scene", "sphere_mesh", "torus_mesh", "box_mesh", "SHAPES"]

SHAPES = ("sphere", "torus", "box")


def sphere_mesh(
    center: np.ndarray,  # [3] metres
    radius: float,
    segments: int,
) -> tuple[np.ndarray, np.ndarray]:
    """UV sphere: ``segments`` around, ``segments // 2`` rings. Returns vertices [N, 3], faces [M, 3]."""
    rings = max(segments // 2, 2)
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]  # polar angles, poles excluded
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack([st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, (len(theta), segments))], -1)
    V = np.concatenate([[[0, 0, 1]], ring.reshape(-1, 3), [[0, 0, -1]]]) * radius + center
    F = _grid_faces(len(theta), segments, offset=1, wrap_rows=False)
    top = [(0, 1 + j, 1 + (j + 1) % segments) for j in range(segments)]
    last = 1 + (len(theta) - 1) * segments
    bottom = [(len(V) - 1, last + (j + 1) % segments, last + j) for j in range(segments)]
    F = np.concatenate([np.array(top), F, np.array(bottom)])
    return V, _orient(V, F, lambda p: p - center)


def torus_mesh(
    center: np.ndarray,  # [3] metres
    axis: np.ndarray,  # [3] direction of the symmetry axis
    radius: float,
    tube: float,
    segments: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Torus of major ``radius`` and minor ``tube`` around ``axis``: ``segments`` around the axis,
    ``segments // 2`` around the tube. Returns vertices [N, 3], faces [M, 3]."""
    rot = _frame(axis)
    minor = max(segments // 2, 3)
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)[:, None]
    psi = np.linspace(0, 2 * np.pi, minor, endpoint=False)[None, :]
    r = radius + tube * np.cos(psi)
    shape = (segments, minor)
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.broadcast_to(tube * np.sin(psi), shape)], -1)
    V = local.reshape(-1, 3) @ rot.T + center
    F = _grid_faces(segments, minor, offset=0, wrap_rows=True)

    def outward(p: np.ndarray) -> np.ndarray:
        q = (p - center) @ rot  # torus frame
        core = q.copy()
        core[:, 2] = 0
        core *= radius / np.maximum(np.linalg.norm(core, axis=1, keepdims=True), 1e-12)
        return (q - core) @ rot.T

    return V, _orient(V, F, outward)


def box_mesh(
    center: np.ndarray,  # [3] metres
    axis: np.ndarray,  # [3] direction the box's local z is turned to
    size: np.ndarray,  # [3] edge lengths, metres
) -> tuple[np.ndarray, np.ndarray]:
    """Box with separate vertices per side (sharp edges under smooth shading). Vertices [24, 3], faces [12, 3]."""
    rot = _frame(axis)
    h = np.asarray(size, np.float64) / 2
    V, F = [], []
    for k in range(3):
        for sign in (-1.0, 1.0):
            i, j = (k + 1) % 3, (k + 2) % 3
            quad = []
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[k], p[i], p[j] = sign * h[k], a * h[i], b * h[j]
                quad.append(p)
            base = len(V)
            V.extend(quad)
            F.extend([(base, base + 1, base + 2), (base, base + 2, base + 3)])
    Vw = np.array(V) @ rot.T + center
    return Vw, _orient(Vw, np.array(F), lambda p: p - center)


def build_builtin_scene(s: Section, waves: np.ndarray) -> TriangleMesh:
    """The built-in scene of a simulate config (``s`` is the ``simulate`` section)."""
    b = s.section("builtin")
    segments = b.integer("segments", lo=8, hi=1024)
    materials = tuple(Material.from_section(m) for m in b.items("materials"))
    verts, faces, mats = [], [], []
    count = 0
    for p in b.items("primitives"):
        shape = p.choice("shape", SHAPES)
        center = np.array(p.vector("center", 3))
        material = p.integer("material", lo=0, hi=len(materials) - 1)
        if shape == "sphere":
            V, F = sphere_mesh(center, p.number("radius", lo=0, lo_open=True), segments)
        elif shape == "torus":
            V, F = torus_mesh(
                center, _axis(p), p.number("radius", lo=0, lo_open=True), p.number("tube", lo=0, lo_open=True), segments
            )
        else:
            size = np.array(p.vector("size", 3, lo=0))
            if np.any(size <= 0):
                raise p.fail("size", "3 positive edge lengths (metres)", list(size))
            V, F = box_mesh(center, _axis(p), size)
        verts.append(V)
        faces.append(F + count)
        mats.append(np.full(len(F), material, np.int32))
        count += len(V)
    V = normalise_vertices(np.concatenate(verts), s.number("scene_radius", lo=0, lo_open=True)).astype(np.float32)
    F = np.concatenate(faces).astype(np.int32)
    return TriangleMesh(
        vertices=V,
        faces=F,
        normals=vertex_normals(V, F),
        corner_uv=None,
        texture=None,
        face_material=np.concatenate(mats),
        materials=materials,
        waves=waves,
        name=s.text("name", none=True) or "builtin",
    )


def _axis(p: Section) -> np.ndarray:
    a = np.array(p.vector("axis", 3))
    if np.linalg.norm(a) == 0:
        raise p.fail("axis", "a non-zero direction [x, y, z]", list(a))
    return a


def _frame(axis: np.ndarray) -> np.ndarray:
    """[3, 3] rotation whose third column is the unit ``axis`` (local z -> axis)."""
    z = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _grid_faces(rows: int, cols: int, offset: int, wrap_rows: bool) -> np.ndarray:
    """Two triangles per cell of a rows x cols vertex grid (columns wrap; rows wrap if asked)."""
    r = np.arange(rows if wrap_rows else rows - 1)[:, None]
    c = np.arange(cols)[None, :]
    a = offset + r * cols + c
    b = offset + r * cols + (c + 1) % cols
    d = offset + ((r + 1) % rows) * cols + c
    e = offset + ((r + 1) % rows) * cols + (c + 1) % cols
    return np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, d], -1).reshape(-1, 3)])


def _orient(V: np.ndarray, F: np.ndarray, outward) -> np.ndarray:
    """Flip faces whose winding normal points against ``outward(centroid)`` (consistent outward normals)."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = np.sum(n * outward(V[F].mean(axis=1)), axis=1) < 0
    F = F.copy()
    F[flip] = F[flip][:, ::-1]
    return F
