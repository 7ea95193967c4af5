"""Simulator inputs: config checking, OBJ meshes, trajectory files, orbits, the built-in scene."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import NO_DATA
from conftest import SHARED_DATA as SHARED
from error_support import input_error
from fastev.config import load_config
from fastev.sim.builtin import build_builtin_scene
from fastev.sim.mesh import Material, load_mesh_scene, load_obj, noise_waves, vertex_normals
from fastev.sim.orbit import Orbit, read_trajectory_file
from fastev.sim.settings import Section
from fastev.sim.simulate import make_renderer, simulate
from tool_loader import load_tool

MATERIAL = Material("checker", 5.0, 3.0, (0.1, 0.1, 0.1), (0.9, 0.9, 0.9))
WAVES = noise_waves(8, np.random.default_rng(0))


def cfg(*overrides: str) -> dict:
    return load_config(overrides=[f"simulate.{o}" for o in overrides])["simulate"]


@pytest.mark.parametrize(
    "override, key",
    [
        ("width=-3", "simulate.width"),
        ("height=1.5", "simulate.height"),
        ("events.contrast_threshold=0", "simulate.events.contrast_threshold"),
        ("events.threshold_sigma=-0.1", "simulate.events.threshold_sigma"),
        ("events.max_subdivisions=0", "simulate.events.max_subdivisions"),
        ("events.gamma=nan", "simulate.events.gamma"),
        ("color=rgb", "simulate.color"),
        ("device=gpu", "simulate.device"),
        ("scene=mesh", "simulate.mesh_path"),
        ("scene=nerf", "simulate.scene"),
        ("trajectory=file", "simulate.trajectory_file"),
        ("views=1", "simulate.views"),
        ("orbit.elevation_deg=85", "simulate.orbit.wobble_deg"),
        ("orbit.radius=0", "simulate.orbit.radius"),
        ("lighting.ambient=0.5", "simulate.lighting.diffuse"),
        ("gt.every=0", "simulate.gt.every"),
        ("seed=true", "simulate.seed"),
        ("material.color_a=[1, 2]", "simulate.material.color_a"),
        ("builtin.primitives=[{shape: cone, center: [0, 0, 0], material: 0}]", "simulate.builtin.primitives[0].shape"),
        (
            "builtin.primitives=[{shape: sphere, center: [0, 0, 0], radius: 1, material: 7}]",
            "simulate.builtin.primitives[0].material",
        ),
        ("orbit.radius=1.02", "simulate.fov_deg"),
    ],
)
def test_bad_config_values_name_their_key(override, key, tmp_path):
    with input_error(key):
        simulate(cfg(override), out_dir=tmp_path / "never", progress=False)
    assert not (tmp_path / "never").exists()


def test_missing_mesh_file_and_texture_without_uvs(tmp_path):
    with input_error("simulate.mesh_path"):
        simulate(cfg("scene=mesh", f"mesh_path={tmp_path / 'nope.obj'}"), progress=False)
    obj = tmp_path / "tri.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    tex = tmp_path / "tex.png"
    import cv2

    cv2.imwrite(str(tex), np.zeros((4, 4, 3), np.uint8))
    with input_error("vt", where_ends="tri.obj"):
        load_mesh_scene(Section(cfg("scene=mesh", f"mesh_path={obj}", f"texture_path={tex}")), MATERIAL, WAVES)


def test_obj_reader_triangulates_polygons_and_reads_uvs(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text(
        "# a quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "vn 0 0 1\nf 1/1/1 2/2/1 3/3/1 -1/-1/1\n"
    )
    V, F, uv = load_obj(p)
    assert V.shape == (4, 3) and F.tolist() == [[0, 1, 2], [0, 2, 3]]
    np.testing.assert_allclose(uv[1], [[0, 0], [1, 1], [0, 1]])
    np.testing.assert_allclose(vertex_normals(V, F), np.tile([0, 0, 1.0], (4, 1)))
    p.write_text("v 0 0 0\nv 1 0 0\nf 1 2 x\n")
    with input_error("line 3", where_ends="quad.obj"):
        load_obj(p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with input_error("f", where_ends="quad.obj"):  # vertex 9 of 3
        load_obj(p)


def test_trajectory_files_text_and_npz(tmp_path):
    txt = tmp_path / "t.txt"
    txt.write_text("# t px py pz qx qy qz qw\n0.0 1 2 3 0 0 0 1\n0.5 1 2 4 0 0 0.7071068 0.7071068\n")
    tr = read_trajectory_file(txt)
    np.testing.assert_allclose(tr.timestamps, [0, 0.5])
    np.testing.assert_allclose(tr.poses[1, :3, 3], [1, 2, 4])
    np.testing.assert_allclose(tr.poses[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    npz = tmp_path / "t.npz"
    np.savez(npz, timestamps=tr.timestamps, poses=tr.poses)
    np.testing.assert_array_equal(read_trajectory_file(npz).poses, tr.poses)
    txt.write_text("0.0 1 2 3 0 0 0 1\n0.5 1 2\n")
    with input_error("line 2", where_ends="t.txt"):
        read_trajectory_file(txt)
    txt.write_text("0.0 1 2 3 0 0 0 2\n")
    with input_error("line 1"):  # 8 numbers, a quaternion of norm 2
        read_trajectory_file(txt)
    np.savez(npz, t=tr.timestamps)
    with input_error("timestamps/poses", where_ends="t.npz"):  # a missing array, not an unreadable file
        read_trajectory_file(npz)
    np.savez(npz, timestamps=tr.timestamps[::-1], poses=tr.poses)
    with input_error("timestamps"):  # the trajectory's own check, under its own field
        read_trajectory_file(npz)


def test_orbit_looks_at_the_origin_from_its_radius_and_elevation():
    o = Orbit(
        radius=3.0,
        elevation_deg=20.0,
        wobble_deg=10.0,
        wobble_cycles=2.0,
        turns=1.0,
        start_azimuth_deg=0.0,
        duration=1.0,
    )
    t = np.linspace(0, 1, 41)
    P = o.poses_at(t)
    c = P[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), 3.0)
    np.testing.assert_allclose(np.einsum("ni,ni->n", P[:, :3, 2], -c / 3.0), 1.0, atol=1e-12)  # z toward origin
    assert np.all(P[:, 2, 1] < 0)  # image y (down) points down in the world
    elev = np.degrees(np.arcsin(c[:, 2] / 3.0))
    np.testing.assert_allclose(elev, 20 + 10 * np.sin(4 * np.pi * t), atol=1e-9)
    np.testing.assert_allclose(P[0], P[-1], atol=1e-12)  # one closed turn
    az = np.unwrap(np.arctan2(c[:, 1], c[:, 0]))
    np.testing.assert_allclose(az, 2 * np.pi * t, atol=1e-9)


def test_builtin_scene_fits_the_unit_sphere_with_outward_normals():
    m = build_builtin_scene(Section(cfg()), WAVES)
    r = np.linalg.norm(m.vertices, axis=1)
    assert abs(r.max() - 1.0) < 1e-5
    V, F = m.vertices.astype(np.float64), m.faces
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    sphere = m.face_material == 0
    centre = V[F[sphere]].reshape(-1, 3).mean(axis=0)
    out = np.einsum("ni,ni->n", n[sphere], V[F[sphere]].mean(axis=1) - centre)
    assert np.all(out > 0)
    assert len(m.materials) == 3 and set(np.unique(m.face_material)) == {0, 1, 2}


def test_renders_are_consistent_and_textured():
    c = cfg("width=64", "height=48")
    from fastev.scene import look_at

    pose = look_at(np.array([3.0, 0.5, 1.0]), np.zeros(3))
    with make_renderer(c) as r:
        a = r.render(pose, points=True)
        b, b2 = r.render_many(np.stack([pose, pose]))
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(b.rgb, b2.rgb)
    m = a.mask
    assert 0.1 < m.mean() < 0.9
    assert a.rgb[m].std() > 0.1 and a.rgb[m].min() >= 0 and a.rgb[m].max() <= 1
    # depth is the distance along the optical axis to the point hit
    cam_pts = (a.points[m] - pose[:3, 3]) @ pose[:3, :3]
    np.testing.assert_allclose(cam_pts[:, 2], a.depth[m], rtol=1e-5)


@pytest.mark.skipif(
    not (SHARED / "meshes" / "spot" / "spot_triangulated.obj").is_file(), reason=f"the Spot mesh is {NO_DATA}"
)
def test_spot_with_its_texture_renders_from_the_shared_data():
    spot = SHARED / "meshes" / "spot"
    c = cfg(
        "scene=mesh",
        f"mesh_path={spot / 'spot_triangulated.obj'}",
        f"texture_path={spot / 'spot_texture.png'}",
        "width=64",
        "height=48",
    )
    m = load_mesh_scene(Section(c), MATERIAL, WAVES)
    assert m.name == "spot_triangulated" and m.texture.shape == (1024, 1024, 3) and m.corner_uv.shape == (5856, 3, 2)
    assert abs(np.linalg.norm(m.vertices, axis=1).max() - 1.0) < 1e-5
    V_file = load_obj(spot / "spot_triangulated.obj")[0]
    assert np.corrcoef(V_file[:, 1], m.vertices[:, 2])[0, 1] > 0.9999  # the file's y-up turned to world z-up
    from fastev.scene import look_at

    with make_renderer(c) as r:
        f = r.render(look_at(np.array([3.0, 0.0, 0.5]), np.zeros(3)))
    assert f.mask.mean() > 0.1 and f.rgb[f.mask].std() > 0.05


def _benchmark_tool():
    return load_tool("make_benchmark_scenes")


def test_benchmark_scene_tool_makes_small_scenes(tmp_path, capsys):
    tool = _benchmark_tool()
    only = ["builtin", "spot", "teapot"] if (SHARED / "meshes" / "teapot.obj").is_file() else ["builtin"]
    assert (
        tool.main(
            [
                "--out",
                str(tmp_path),
                "--data",
                str(SHARED),
                "--only",
                *only,
                "--quiet",
                "width=32",
                "height=24",
                "views=10",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    for name in only:
        assert f"{name}: " in out and " s\n" in out
        assert (tmp_path / name / "scene.yaml").is_file()
    if "spot" in only:
        assert "spot_texture.png" in (tmp_path / "spot" / "scene.yaml").read_text()
    with input_error("simulate.mesh_path"):
        tool.main(["--out", str(tmp_path / "x"), "--data", str(tmp_path / "nowhere"), "--only", "suzanne", "--quiet"])
