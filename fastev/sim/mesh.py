"""Triangle meshes for the ground-truth renderer: OBJ loading, normalisation, materials.

A :class:`TriangleMesh` is static in world coordinates (metres, z up). Its surface colour comes
either from a UV texture image (OBJ ``vt`` + ``texture_path``) or from a procedural
:class:`Material` evaluated at the surface point in object coordinates, so the pattern is the
same from every view (brightness constancy holds).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .settings import Section

__all__ = [
    "Material",
    "TriangleMesh",
    "load_obj",
    "load_texture",
    "vertex_normals",
    "normalise_vertices",
    "up_axis_rotation",
    "load_mesh_scene",
    "noise_waves",
    "MATERIAL_KINDS",
]

MATERIAL_KINDS = ("checker", "noise")


@dataclass(frozen=True)
class Material:
    """A procedural surface pattern, colour = color_a + (color_b - color_a) * pattern(p).

    kind: "checker" (a 3-D checker: sign of sin(pi f x) sin(pi f y) sin(pi f z), cells 1/f metres)
    or "noise" (a sum of seeded random plane waves of wave number 2 pi f); ``sharpness`` maps the
    raw pattern through 0.5 + 0.5 tanh(sharpness * s): soft edges a few pixels wide, no aliasing.
    color_a, color_b: RGB display values in [0, 1].
    """

    kind: str
    frequency: float
    sharpness: float
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]

    @classmethod
    def from_section(cls, s: Section) -> "Material":
        return cls(
            kind=s.choice("kind", MATERIAL_KINDS),
            frequency=s.number("frequency", lo=0, lo_open=True),
            sharpness=s.number("sharpness", lo=0, lo_open=True),
            color_a=s.vector("color_a", 3, lo=0, hi=1),
            color_b=s.vector("color_b", 3, lo=0, hi=1),
        )


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """A static triangle mesh with its surface appearance.

    vertices: [N, 3] float32 world metres;  faces: [M, 3] int32 vertex indices
    normals: [N, 3] float32 unit vertex normals (area-weighted, for smooth shading)
    corner_uv: [M, 3, 2] float32 texture coordinates of each face corner, or None
    texture: [Ht, Wt, 3] float32 RGB display values in [0, 1] (used where corner_uv is set), or None
    face_material: [M] int32 index into ``materials`` (procedural colour where there is no texture)
    waves: [K, 4] float32 unit directions (xyz) and phases (w) of the "noise" material's plane waves
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    corner_uv: np.ndarray | None
    texture: np.ndarray | None
    face_material: np.ndarray
    materials: tuple[Material, ...]
    waves: np.ndarray
    name: str = "mesh"

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """([3], [3]) minimum and maximum corner of the vertices' box, metres."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


# ---------------------------------------------------------------------------- files
def load_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a Wavefront OBJ: ``v`` positions, ``vt`` texture coordinates and ``f`` faces.

    Polygons are fan-triangulated; negative (relative) indices are resolved. Returns vertices
    [N, 3] float64, faces [M, 3] int32 and corner_uv [M, 3, 2] float32 (None unless every face
    has texture coordinates). Materials (mtllib / usemtl), normals and groups are ignored.
    """
    path = Path(path)
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as e:
        raise InputError(path, "file", "a readable OBJ mesh", str(e)) from None
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    face_uv: list[tuple[int, int, int] | None] = []
    for n, line in enumerate(lines, 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        tag = parts[0]
        try:
            if tag == "v":
                verts.append([float(a) for a in parts[1:4]])
                if len(verts[-1]) != 3:
                    raise ValueError
            elif tag == "vt":
                uvs.append([float(a) for a in parts[1:3]])
                if len(uvs[-1]) != 2:
                    raise ValueError
            elif tag == "f":
                corners = [c.split("/") for c in parts[1:]]
                if len(corners) < 3:
                    raise ValueError
                vi = [_obj_index(c[0], len(verts)) for c in corners]
                ti = [_obj_index(c[1], len(uvs)) if len(c) > 1 and c[1] else None for c in corners]
                for k in range(1, len(vi) - 1):
                    faces.append((vi[0], vi[k], vi[k + 1]))
                    tri = (ti[0], ti[k], ti[k + 1])
                    face_uv.append(None if None in tri else tri)
        except (ValueError, IndexError):
            raise InputError(path, f"line {n}", f"a valid OBJ '{tag}' record", repr(line.strip()[:80])) from None
    if not verts or not faces:
        raise InputError(path, "f", "an OBJ mesh with vertices and faces", f"{len(verts)} vertices, {len(faces)} faces")
    V = np.asarray(verts, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(path, "f", f"vertex indices in 1..{len(V)}", f"range {F.min() + 1}..{F.max() + 1}")
    corner_uv = None
    if uvs and all(t is not None for t in face_uv):
        T = np.asarray(face_uv, dtype=np.int64)
        if T.min() < 0 or T.max() >= len(uvs):
            raise InputError(path, "f", f"texture indices in 1..{len(uvs)}", f"range {T.min() + 1}..{T.max() + 1}")
        corner_uv = np.asarray(uvs, dtype=np.float32)[T]
    return V, F.astype(np.int32), corner_uv


def _obj_index(token: str, count: int) -> int:
    i = int(token)
    if i == 0:
        raise ValueError
    return i - 1 if i > 0 else count + i


def load_texture(path: str | Path) -> np.ndarray:
    """[H, W, 3] float32 RGB display values in [0, 1] from an 8- or 16-bit image file."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "file", "an image OpenCV can read (PNG, JPEG, ...)", "unreadable or missing")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1], dtype=np.float32) / np.float32(scale)


# ---------------------------------------------------------------------------- geometry
def vertex_normals(
    vertices: np.ndarray,  # [N, 3]
    faces: np.ndarray,  # [M, 3] int
) -> np.ndarray:
    """[N, 3] float32 area-weighted unit vertex normals (a vertex on no face gets +z)."""
    v = vertices.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])  # length = 2 * area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 0, n / np.where(norm > 0, norm, 1), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


def up_axis_rotation(axis: str) -> np.ndarray:
    """[3, 3] rotation taking a file's up axis ("x", "y" or "z") to world +z."""
    if axis == "z":
        return np.eye(3)
    if axis == "y":  # rotate +90 degrees about x: y -> z, z -> -y
        return np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    if axis == "x":  # rotate -90 degrees about y: x -> z, z -> -x
        return np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])
    raise ValueError(f"up axis must be x, y or z, got {axis!r}")


def normalise_vertices(
    vertices: np.ndarray,  # [N, 3]
    radius: float,
) -> np.ndarray:
    """Centre the box of the vertices at the origin and scale so the farthest vertex is at ``radius``."""
    v = np.asarray(vertices, dtype=np.float64)
    v = v - (v.min(axis=0) + v.max(axis=0)) / 2
    r = np.linalg.norm(v, axis=1).max()
    if r <= 0:
        raise ValueError("a mesh of zero extent cannot be normalised")
    return v * (radius / r)


def noise_waves(count: int, rng: np.random.Generator) -> np.ndarray:
    """[count, 4] float32: unit wave directions (xyz) and phases in [0, 2 pi) (w)."""
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, size=(count, 1))
    return np.concatenate([d, phase], axis=1).astype(np.float32)


# ---------------------------------------------------------------------------- config
def load_mesh_scene(s: Section, material: Material, waves: np.ndarray) -> TriangleMesh:
    """The ``scene: mesh`` scene of a simulate config (``s``: the ``simulate`` section):
    ``mesh_path`` (OBJ), optional ``texture_path``, ``mesh_up_axis``, normalised to
    ``scene_radius``; ``material`` colours an untextured mesh."""
    mesh_path = s.path("mesh_path", what="OBJ mesh file")
    tex_path = s.path("texture_path", none=True, what="texture image")
    up = s.choice("mesh_up_axis", ("x", "y", "z"))
    radius = s.number("scene_radius", lo=0, lo_open=True)
    V, F, corner_uv = load_obj(mesh_path)
    texture = None
    if tex_path is not None:
        if corner_uv is None:
            raise InputError(
                mesh_path,
                "vt",
                f"texture coordinates on every face (texture_path {tex_path} is set)",
                "faces without vt",
            )
        texture = load_texture(tex_path)
    else:
        corner_uv = None
    V = normalise_vertices(V @ up_axis_rotation(up).T, radius).astype(np.float32)
    name = s.text("name", none=True) or mesh_path.stem
    return TriangleMesh(
        vertices=V,
        faces=F,
        normals=vertex_normals(V, F),
        corner_uv=corner_uv,
        texture=texture,
        face_material=np.zeros(len(F), np.int32),
        materials=(material,),
        waves=waves,
        name=name,
    )
