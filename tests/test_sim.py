"""The simulator end to end: event physics, ground-truth flow and depth, determinism, colour, CLI."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fastev.cli import main
from fastev.config import load_config
from fastev.scene import Scene, look_at
from fastev.scene.trajectory import rotation_to_quaternion
from fastev.sim.esim import EventGenerator, bayer_channels, log_intensity, sensor_image
from fastev.sim.orbit import make_path
from fastev.sim.settings import Section
from fastev.sim.simulate import SimSettings, make_renderer, seeded_rngs, simulate

C = 0.25


def cfg(**kw) -> dict:
    """The simulate section with overrides; keys use '__' for '.', e.g. events__threshold_sigma=0."""
    return load_config(overrides=[f"simulate.{k.replace('__', '.')}={v}" for k, v in kw.items()])["simulate"]


def small(**kw) -> dict:
    base = dict(width=48, height=36, views=30)
    base.update(kw)
    return cfg(**base)


def log_frames(c: dict, poses: np.ndarray, color: str = "mono") -> np.ndarray:
    """[F, H, W] log intensity the sensor sees at ``poses`` (rendered again, independently)."""
    with make_renderer(c) as r:
        return np.stack([log_intensity(sensor_image(f.rgb, color), 0.1, 2.2) for f in r.render_many(poses)])


def counts_upto(scene: Scene, times: np.ndarray, sign: int) -> np.ndarray:
    """[F, H, W] events of polarity ``sign`` with t <= times[k]."""
    ev = scene.events
    out = np.zeros((len(times), ev.height, ev.width), np.int64)
    for k, tk in enumerate(times):
        m = (ev.p == sign) & (ev.t <= tk)
        np.add.at(out[k], (ev.y[m], ev.x[m]), 1)
    return out


@pytest.fixture(scope="module")
def exact_scene():
    c = small(events__threshold_sigma=0)
    return c, simulate(c, progress=False)


def test_polarity_sum_tracks_log_intensity_at_every_view(exact_scene):
    c, scene = exact_scene
    tr = scene.trajectory
    L = log_frames(c, tr.poses)
    cum = scene.events.cumulative_at(np.nextafter(tr.timestamps, np.inf)).astype(np.float64)  # t <= t_k
    dev = C * cum - (L - L[0])
    assert len(scene.events) > 2000
    assert np.abs(dev).max() < C + 1e-6
    assert np.abs(dev).max() > 0.5 * C  # the bound is not met trivially
    assert scene.meta.contrast_threshold == C


def test_reference_invariant_with_per_pixel_threshold_spread():
    c = small(views=25)  # default spread 0.03
    scene = simulate(c, progress=False)
    tr = scene.trajectory
    L = log_frames(c, tr.poses)
    st = SimSettings.from_section(Section(c))
    c_pos, c_neg = EventGenerator(L[0], 0.0, st.esim, seeded_rngs(st.seed)[1]).thresholds
    assert 0.02 < c_pos.std() < 0.04
    resid = L - (L[0] + c_pos * counts_upto(scene, tr.timestamps, 1) - c_neg * counts_upto(scene, tr.timestamps, -1))
    assert np.all(resid < c_pos + 1e-6) and np.all(resid > -c_neg - 1e-6)
    # in terms of the nominal C: within one threshold plus the pixel's spread for each event
    dev = C * scene.events.cumulative_at(np.nextafter(tr.timestamps, np.inf)) - (L - L[0])
    n = counts_upto(scene, tr.timestamps, 1) + counts_upto(scene, tr.timestamps, -1)
    spread = np.maximum(np.abs(c_pos - C), np.abs(c_neg - C))
    assert np.all(np.abs(dev) <= C + spread * (n + 1) + 1e-6)
    assert np.any(np.abs(dev) > C)  # the spread shows


def test_flow_and_depth_of_a_translating_camera_match_the_analytic_values(tmp_path):
    """A textured plane 2 m in front of a camera sliding sideways at v: flow = -fx v / Z, depth = Z."""
    obj = tmp_path / "plane.obj"
    obj.write_text("v -1 0 -1\nv 1 0 -1\nv 1 0 1\nv -1 0 1\nf 1 2 3 4\n")  # normalised: corners at radius 1
    v, z = 0.5, 2.0
    times = np.linspace(0.0, 0.1, 11)
    rot = look_at(np.zeros(3), np.array([0.0, 1.0, 0.0]))[:3, :3]
    q = rotation_to_quaternion(rot)
    lines = [f"{t} {-0.05 + v * t} {-z} 0 {q[0]} {q[1]} {q[2]} {q[3]}" for t in times]
    traj = tmp_path / "traj.txt"
    traj.write_text("# t px py pz qx qy qz qw\n" + "\n".join(lines) + "\n")
    c = cfg(
        width=64,
        height=48,
        scene="mesh",
        mesh_path=str(obj),
        mesh_up_axis="z",
        trajectory="file",
        trajectory_file=str(traj),
        fov_deg=60,
        gt__every=2,
    )
    scene = simulate(c, progress=False)
    assert len(scene.trajectory) == 11
    gt = scene.gt
    fx = scene.camera.fx
    m = gt.mask
    assert m.mean() > 0.2
    np.testing.assert_allclose(gt.depth[m], z, rtol=1e-5)
    np.testing.assert_allclose(gt.flow[..., 0][m], -fx * v / z, rtol=1e-3)
    np.testing.assert_allclose(gt.flow[..., 1][m], 0.0, atol=1e-3 * fx * v / z)
    assert np.all(gt.flow[~m] == 0) and np.all(gt.depth[~m] == 0)


def test_flow_moves_the_rendered_image():
    """Warping frame t+dt back by the flow reproduces frame t on textured interior pixels, and the
    flow's own scale fits better than 0.8 or 1.2 times it."""
    c = cfg(width=96, height=72, views=40, preview__enabled="false")
    scene = simulate(c, progress=False)
    path = make_path(Section(c))
    dt = 5e-3  # about one pixel of motion
    yy, xx = np.mgrid[0:72, 0:96].astype(np.float32)
    with make_renderer(c) as r:
        for k in (1, 2):
            t = scene.gt.times[k]
            a, b = r.render_many(path.poses_at(np.array([t, t + dt])))
            Ia, Ib = sensor_image(a.rgb, "mono"), sensor_image(b.rgb, "mono")
            np.testing.assert_allclose(Ia, scene.gt.intensity[k], atol=1e-6)
            flow = scene.gt.flow[k]
            ok = cv2.erode((a.mask & b.mask).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            gy, gx = np.gradient(a.depth)
            ok &= np.hypot(gx, gy) < 0.05  # no occlusion edge nearby
            assert ok.sum() > 300

            def err(scale: float, Ia=Ia, Ib=Ib, flow=flow, ok=ok) -> float:  # this pair's images
                warped = cv2.remap(Ib, xx + scale * flow[..., 0] * dt, yy + scale * flow[..., 1] * dt, cv2.INTER_LINEAR)
                return float(np.abs(warped - Ia)[ok].mean())

            e0, e1 = err(0.0), err(1.0)
            assert e0 > 5e-3 and e1 < 0.3 * e0, (e0, e1)
            assert e1 < err(0.8) and e1 < err(1.2)


def test_same_seed_gives_byte_identical_scene_folders(tmp_path):
    kw = dict(views=15, events__shot_noise_rate=2.0, events__refractory=1e-4)
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        simulate(small(seed=seed, **kw), out_dir=tmp_path / name, progress=False)
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert {"scene.yaml", "events.npz", "trajectory.npz", "gt.npz", "preview.png"} <= set(files)
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    assert (tmp_path / "a" / "events.npz").read_bytes() != (tmp_path / "c" / "events.npz").read_bytes()
    one, two = (simulate(small(seed=3, threads=n, **kw), progress=False).events for n in (1, 2))
    np.testing.assert_array_equal(one.t, two.t)
    np.testing.assert_array_equal(one.x, two.x)


def test_bayer_events_follow_each_pixels_colour_channel():
    c = small(views=20, color="bayer_rggb", events__threshold_sigma=0)
    scene = simulate(c, progress=False)
    assert scene.meta.color == "bayer_rggb"
    gt = scene.gt
    assert gt.intensity.shape == (len(gt), 36, 48, 3)
    assert np.abs(gt.intensity[..., 0] - gt.intensity[..., 2]).max() > 0.2  # the scene has colour
    tr = scene.trajectory
    cum = scene.events.cumulative_at(np.nextafter(tr.timestamps, np.inf)).astype(np.float64)
    L = log_frames(c, tr.poses, "bayer_rggb")
    assert np.abs(C * cum - (L - L[0])).max() < C + 1e-6
    L_mono = log_frames(c, tr.poses, "mono")
    assert np.abs(C * cum - (L_mono - L_mono[0])).max() > C  # the channel matters
    ch = bayer_channels(36, 48)
    assert set(np.unique(ch[scene.events.y, scene.events.x])) == {0, 1, 2}


def test_scene_folder_meta_preview_and_progress(tmp_path, capsys):
    out = tmp_path / "scene"
    simulate(small(views=12), out_dir=out, progress=True)
    err = capsys.readouterr().err
    assert "simulate:" in err and "events" in err
    scene = Scene.load(out)
    ex = scene.meta.extra
    assert ex["log_eps"] == 0.1 and ex["gamma"] == 2.2 and ex["seed"] == 0
    assert abs(ex["background"] - 159 / 255) < 1e-9
    assert ex["generator"]["threshold_sigma"] == 0.03 and ex["generator"]["frames_rendered"] >= 12
    assert np.all(np.array(scene.meta.aabb[:3]) <= -0.5) and np.all(np.array(scene.meta.aabb[3:]) >= 0.5)
    assert len(scene.gt) == 2 and np.all(np.diff(scene.gt.times) > 0)
    bg = scene.gt.intensity[~scene.gt.mask]
    np.testing.assert_allclose(bg, 159 / 255, atol=1e-6)
    preview = cv2.imread(str(out / "preview.png"))
    assert preview.shape == (36, 96, 3)
    with pytest.raises(FileExistsError):
        simulate(small(views=12), out_dir=out, progress=False)
    simulate(small(views=12), out_dir=out, progress=False, overwrite=True)
    assert capsys.readouterr().err == ""


def test_cli_writes_a_scene_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "cli"
    args = [
        "simulate",
        "width=40",
        "height=30",
        "views=12",
        "events.contrast_threshold=0.3",
        "--out",
        str(out),
        "--quiet",
    ]
    assert main(args) == 0
    assert str(out) in capsys.readouterr().out
    scene = Scene.load(out)
    assert (scene.events.width, scene.events.height) == (40, 30) and scene.meta.contrast_threshold == 0.3
    assert main(args) == 2
    assert "exists" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0
    assert main(["simulate", "width=-1", "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    assert "simulate.width" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_the_scene_loads_with_every_field(exact_scene, tmp_path):
    _, scene = exact_scene
    scene.save(tmp_path / "s")
    back = Scene.load(tmp_path / "s")
    np.testing.assert_array_equal(back.events.t, scene.events.t)
    np.testing.assert_array_equal(back.gt.flow, scene.gt.flow)
    assert back.trajectory.covers(back.events.t_start, back.events.t_end)
    assert Path(back.root) == tmp_path / "s"
