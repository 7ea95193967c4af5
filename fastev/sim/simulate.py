"""The simulator's entry point: mesh + camera path -> events, trajectory and ground truth.

This is how the field makes synthetic event data (EventNeRF: 1000 views over one 360-degree
orbit in 1 s, ESIM / v2e event model). The trainer, the demo and the benchmarks call
:func:`simulate` with the merged ``simulate`` config section (defaults: configs/simulate.yaml).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io_utils import write_image, write_npz
from ..progress_bars import progress_bar
from ..scene.camera import PinholeCamera
from ..scene.events import EventStream
from ..scene.scene import GroundTruth, Scene, SceneMeta
from ..scene.sensor_thresholds import THRESHOLDS_FILE
from ..scene.trajectory import Trajectory
from .builtin import build_builtin_scene
from .esim import COLOR_MODES, EsimSettings, EventBuffer, EventGenerator, log_intensity, sensor_image, subdivisions
from .mesh import Material, TriangleMesh, load_mesh_scene, noise_waves
from .orbit import FilePath, OrbitPath, make_path
from .renderer import Renderer, Shading, cpu_threads, fov_to_frame, optical_flow, resolve_device
from .settings import WHERE, Section

__all__ = [
    "simulate",
    "make_renderer",
    "SimSettings",
    "seeded_rngs",
    "build_scene_mesh",
    "make_camera",
    "gt_view_times",
    "preview_image",
]

_BLOCK_VIEWS = 8  # views rendered per batch (with their in-between frames); affects memory, not results


@dataclass(frozen=True)
class SimSettings:
    """The validated top-level values of a simulate config (sub-sections are read by their modules)."""

    scene: str
    seed: int
    device: str
    threads: int
    width: int
    height: int
    color: str
    fov_deg: float | None
    frame_margin: float
    scene_radius: float
    aabb_margin: float
    noise_waves: int
    material: Material
    esim: EsimSettings
    shading: Shading
    gt_every: int
    gt_offset: float
    flow_dt: float
    preview: bool
    preview_window_frames: int

    @classmethod
    def from_section(cls, s: Section) -> "SimSettings":
        esim = EsimSettings.from_section(s.section("events"))
        g = s.section("gt")
        pv = s.section("preview")
        return cls(
            scene=s.choice("scene", ("builtin", "mesh")),
            seed=s.integer("seed", lo=0),
            device=s.choice("device", ("auto", "cpu", "cuda")),
            threads=s.integer("threads", lo=0, hi=256),
            width=s.integer("width", lo=2, hi=32767),
            height=s.integer("height", lo=2, hi=32767),
            color=s.choice("color", COLOR_MODES),
            fov_deg=s.number("fov_deg", lo=0, hi=179, lo_open=True, none=True),
            frame_margin=s.number("frame_margin", lo=1.0, hi=2.0),
            scene_radius=s.number("scene_radius", lo=0, lo_open=True),
            aabb_margin=s.number("aabb_margin", lo=0),
            noise_waves=s.integer("noise_waves", lo=1, hi=64),
            material=Material.from_section(s.section("material")),
            esim=esim,
            shading=Shading.from_section(s, esim.gamma),
            gt_every=g.integer("every", lo=1),
            gt_offset=g.number("offset", lo=0.0, hi=0.999),
            flow_dt=g.number("flow_dt", lo=0, lo_open=True),
            preview=pv.flag("enabled"),
            preview_window_frames=pv.integer("window_frames", lo=1),
        )


def seeded_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """The two independent random streams of a simulation: (texture, events). Changing an event
    setting never changes the scene's appearance."""
    texture, events = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(texture), np.random.default_rng(events)


def build_scene_mesh(s: Section, settings: SimSettings) -> TriangleMesh:
    """The mesh a simulate config describes (built-in scene, or an OBJ file)."""
    waves = noise_waves(settings.noise_waves, seeded_rngs(settings.seed)[0])
    if settings.scene == "builtin":
        return build_builtin_scene(s, waves)
    return load_mesh_scene(s, settings.material, waves)


def make_camera(settings: SimSettings, path: OrbitPath | FilePath) -> PinholeCamera:
    """Ideal pinhole; ``fov_deg`` (horizontal) or, if null, the field of view that frames the
    scene's bounding sphere from the path's closest approach, enlarged by ``frame_margin``."""
    fov = settings.fov_deg
    if fov is None:
        dist = path.min_distance
        if dist <= settings.scene_radius * settings.frame_margin:
            raise InputError(
                WHERE,
                "simulate.fov_deg",
                "a field of view in degrees (the camera comes within "
                f"{dist:.3f} m of the origin, too close to frame the scene automatically)",
                "null",
            )
        fov = fov_to_frame(settings.scene_radius, dist, settings.frame_margin, settings.width, settings.height)
        if fov >= 179:
            raise InputError(
                WHERE,
                "simulate.fov_deg",
                f"a field of view in degrees (automatic framing needs {fov:.1f} degrees)",
                "null",
            )
    return PinholeCamera.from_fov(settings.width, settings.height, fov)


def make_renderer(cfg: dict) -> Renderer:
    """The ground-truth renderer of a simulate config (its mesh, camera, lighting, device):
    renders the simulated scene from any pose, e.g. novel views for evaluation.

    Args:
        cfg: the ``simulate`` section of :func:`fastev.config.load_config` (defaults: configs/simulate.yaml).

    Returns:
        The :class:`fastev.sim.renderer.Renderer`, a context manager (``with``, or ``close()``: its
        worker threads are released at the end); ``render(c2w)`` renders one [4, 4] camera-to-world pose.

    Raises:
        InputError: naming the key, for a bad config value.

    >>> from fastev.config import load_config
    >>> from fastev.scene import look_at
    >>> with make_renderer(load_config(overrides=["simulate.width=48", "simulate.height=36"])["simulate"]) as r:
    ...     r.render(look_at(np.array([3.0, 0, 0]), np.zeros(3))).rgb.shape
    (36, 48, 3)
    """
    s, st, path = _settings(cfg)
    return _renderer(build_scene_mesh(s, st), make_camera(st, path), st)


def _settings(cfg: dict) -> tuple[Section, SimSettings, OrbitPath | FilePath]:
    s = Section(cfg, "simulate")
    return s, SimSettings.from_section(s), make_path(s)


def _renderer(mesh: TriangleMesh, camera: PinholeCamera, st: SimSettings) -> Renderer:
    return Renderer(mesh, camera, st.shading, resolve_device(st.device), cpu_threads(st.threads))


def gt_view_times(
    view_times: np.ndarray,  # [F] seconds
    every: int,
    offset: float,
) -> np.ndarray:
    """[V] seconds of the test views: ``offset`` of a frame interval after every ``every``-th frame."""
    i = np.arange(0, len(view_times) - 1, every)
    return view_times[i] + offset * (view_times[i + 1] - view_times[i])


def simulate(cfg: dict, out_dir: Path | None = None, progress: bool = True, overwrite: bool = False) -> Scene:
    """Simulate an event camera moving around a mesh; return (and, with ``out_dir``, write) the scene.

    Every value is checked first; a bad one raises InputError naming its key. The same config and
    seed give byte-identical output on the same Warp device.

    Args:
        cfg: the ``simulate`` section of :func:`fastev.config.load_config` (defaults merged with
            presets and overrides).
        out_dir: with ``out_dir`` the scene folder and ``preview.png`` are written (an existing folder
            needs ``overwrite``); None: nothing is written.
        progress: print progress bars and a summary on stderr.
        overwrite: replace an existing ``out_dir``.

    Returns:
        The Scene. The result holds the events, the camera, the trajectory (the view poses at the view
        timestamps), meta (C, aabb, colour layout, extra: log_eps, gamma, background, seed, generator
        settings, the config) and ground truth at the test views.

    Raises:
        InputError: naming the key, for a bad config value.
        FileExistsError: ``out_dir`` exists and ``overwrite`` is False.

    >>> from fastev.config import load_config
    >>> cfg = load_config(overrides=["simulate.width=48", "simulate.height=36", "simulate.views=20"])
    >>> scene = simulate(cfg["simulate"], progress=False)
    >>> scene.events.width, len(scene.trajectory)
    (48, 20)
    """
    s, st, path = _settings(cfg)
    if out_dir is not None and Path(out_dir).exists() and not overwrite:
        raise FileExistsError(f"{out_dir} exists (pass overwrite=True / --overwrite to replace it)")
    mesh = build_scene_mesh(s, st)
    camera = make_camera(st, path)
    start = time.perf_counter()
    view_times = path.view_times
    view_poses = path.poses_at(view_times)
    gt_times = gt_view_times(view_times, st.gt_every, st.gt_offset)
    with _renderer(mesh, camera, st) as renderer:
        events, rendered, thresholds = _simulate_events(
            renderer, path, view_times, view_poses, st, seeded_rngs(st.seed)[1], progress
        )
        gt = _ground_truth(renderer, path, gt_times, st, progress)
    if progress:
        print(
            f"simulate: {len(events)} events from {rendered} rendered frames, {len(gt)} test views in "
            f"{time.perf_counter() - start:.1f} s",
            file=sys.stderr,
        )

    lo, hi = mesh.bounds
    aabb = tuple(float(v) for v in np.concatenate([lo - st.aabb_margin, hi + st.aabb_margin]))
    source = "fastev simulate: built-in scene" if st.scene == "builtin" else f"fastev simulate: {s.raw('mesh_path')}"
    extra = {
        "log_eps": st.esim.log_eps,
        "gamma": st.esim.gamma,
        "background": st.shading.background,
        "seed": st.seed,
        "generator": {"model": "esim", **st.esim.to_dict(), "frames_rendered": rendered},
        "test_views": {"every": st.gt_every, "offset_frames": st.gt_offset},
        "config": _plain_config(cfg),
    }
    meta = SceneMeta(
        name=mesh.name,
        aabb=aabb,
        contrast_threshold=st.esim.contrast_threshold,
        color=st.color,
        source=source,
        extra=extra,
    )
    trajectory = Trajectory(view_times, view_poses, source="fastev simulate")
    scene = Scene(events=events, camera=camera, trajectory=trajectory, meta=meta, gt=gt)
    if out_dir is not None:
        preview = preview_image(scene, st.preview_window_frames) if st.preview else None
        scene.save(out_dir, overwrite=overwrite)
        # the sensor's true per-pixel thresholds, to judge learned ones (train.event.pixel_thresholds)
        write_npz(
            Path(out_dir) / THRESHOLDS_FILE,
            threshold_pos=thresholds[0].astype(np.float32),
            threshold_neg=thresholds[1].astype(np.float32),
        )
        if preview is not None:
            write_image(Path(out_dir) / "preview.png", preview)
    return scene


def _simulate_events(
    renderer: Renderer,
    path,
    view_times: np.ndarray,
    view_poses: np.ndarray,
    st: SimSettings,
    rng: np.random.Generator,
    progress: bool,
) -> tuple[EventStream, int, tuple]:
    """Render the views (and the adaptive in-between frames) and run ESIM over them in time order;
    the events, the number of frames rendered and the per-pixel thresholds ([H, W] C+, [H, W] C-).
    ``progress``: a bar of the views on stderr.

    Views are taken in blocks: render the block's views, choose each interval's subdivisions,
    render all the in-between frames of the block at once (on the renderer's threads), then
    advance the event generator frame by frame.
    """
    esim = st.esim

    def sense(frame) -> tuple[np.ndarray, np.ndarray]:
        return log_intensity(sensor_image(frame.rgb, st.color), esim.log_eps, esim.gamma), frame.mask

    L_prev, m_prev = renderer.render_many(view_poses[:1], sense)[0]
    gen = EventGenerator(L_prev, view_times[0], esim, rng)
    buf = EventBuffer()
    rendered = 1
    F = len(view_times)
    bar = progress_bar(F, "simulate: events", "view", progress, initial=1)
    for b0 in range(1, F, _BLOCK_VIEWS):
        idx = np.arange(b0, min(b0 + _BLOCK_VIEWS, F))
        views = renderer.render_many(view_poses[idx], sense)
        plans = []
        for i, (L_cur, m_cur) in zip(idx, views):
            n = subdivisions(L_prev, L_cur, m_prev == m_cur, esim)
            plans.append(view_times[i - 1] + (view_times[i] - view_times[i - 1]) * np.arange(1, n) / n)
            L_prev, m_prev = L_cur, m_cur
        t_sub = np.concatenate(plans)
        between = iter(renderer.render_many(path.poses_at(t_sub), sense) if len(t_sub) else [])
        for i, plan, (L_cur, _) in zip(idx, plans, views):
            for t in plan:
                buf.add(gen.advance(t, next(between)[0]))
            buf.add(gen.advance(view_times[i], L_cur))
        rendered += len(idx) + len(t_sub)
        bar.set_postfix_str(f"{rendered} frames rendered, {buf.count} events", refresh=False)
        bar.update(len(idx))
    bar.close()
    x, y, t, p = buf.arrays()
    cam = renderer.camera
    events = EventStream.from_arrays(x, y, t, p, width=cam.width, height=cam.height, source="fastev simulate")
    return events, rendered, gen.thresholds


def _ground_truth(renderer: Renderer, path, times: np.ndarray, st: SimSettings, progress: bool) -> GroundTruth:
    """Intensity (mono [V, H, W] or RGB [V, H, W, 3]), depth, mask and optical flow at the test views
    (``progress``: a bar of them on stderr)."""
    poses = path.poses_at(times)
    t_lo, t_hi = times - st.flow_dt / 2, times + st.flow_dt / 2
    if isinstance(path, FilePath):  # a recorded path ends: difference over the part inside it
        t_lo, t_hi = np.maximum(t_lo, path.view_times[0]), np.minimum(t_hi, path.view_times[-1])
    before, after = path.poses_at(t_lo), path.poses_at(t_hi)
    intensity, depth, mask, flow = [], [], [], []
    bar = progress_bar(len(times), "simulate: ground truth", "view", progress)
    for b0 in range(0, len(times), _BLOCK_VIEWS):
        ks = range(b0, min(b0 + _BLOCK_VIEWS, len(times)))
        for k, fr in zip(ks, renderer.render_many(poses[list(ks)], points=True)):
            intensity.append(fr.rgb if st.color == "bayer_rggb" else sensor_image(fr.rgb, "mono"))
            depth.append(fr.depth)
            mask.append(fr.mask)
            flow.append(optical_flow(renderer.camera, fr.points, fr.mask, before[k], after[k], t_hi[k] - t_lo[k]))
        bar.update(len(ks))
    bar.close()
    return GroundTruth(
        times=times,
        poses=poses,
        intensity=np.clip(np.stack(intensity), 0, 1).astype(np.float32),
        depth=np.stack(depth).astype(np.float32),
        mask=np.stack(mask),
        flow=np.stack(flow).astype(np.float32),
    )


def preview_image(scene: Scene, window_frames: int) -> np.ndarray:
    """[H, 2W, 3] uint8 BGR: the middle test view beside the events of the ``window_frames``
    frames before it (red positive, blue negative on white, saturating at the 99th percentile)."""
    gt = scene.gt
    k = len(gt) // 2
    img = gt.intensity[k]
    left = np.repeat(img[:, :, None], 3, axis=2) if img.ndim == 2 else img[:, :, ::-1]
    t1 = float(gt.times[k])
    frame_dt = float(np.median(np.diff(scene.trajectory.timestamps)))
    net = scene.events.accumulate(t1 - window_frames * frame_dt, t1).astype(np.float32)
    scale = np.percentile(np.abs(net[net != 0]), 99) if np.any(net) else 1.0
    a = np.clip(np.abs(net) / scale, 0, 1)[:, :, None]
    red, blue = np.array([0, 0, 1.0]), np.array([1.0, 0, 0])
    colour = np.where(net[:, :, None] > 0, red, blue)
    right = (1 - a) * 1.0 + a * colour
    return (np.concatenate([left, right], axis=1) * 255 + 0.5).astype(np.uint8)


def _plain_config(d):
    """The config with paths as strings (for scene.yaml)."""
    if isinstance(d, dict):
        return {k: _plain_config(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain_config(v) for v in d]
    return str(d) if isinstance(d, Path) else d
