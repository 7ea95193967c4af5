"""The web viewer: what it renders (no browser), and the page as a person uses it (headless Chromium
through Playwright: the canvas shows the rendered field, a drag on it moves the camera, the mode
dropdown switches to depth). Skips with the reason where viser, Playwright or Chromium is missing."""

from __future__ import annotations

import os
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import TINY_TRAIN

viser = pytest.importorskip("viser", reason="the viewer extra (viser) is not installed")

from fastev.config import load_config  # noqa: E402
from fastev.evaluation.run import load_run  # noqa: E402
from fastev.priors.scene_prior import scene_windows  # noqa: E402
from fastev.train.trainer import Trainer  # noqa: E402
from fastev.viewer.server import Viewer, ViewerSettings, _c2w, _wxyz  # noqa: E402
from fastev.viewer.views import display_fit, render_mode, view_camera  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
ARTIFACTS = Path(os.environ.get("FASTEV_TEST_ARTIFACTS", Path(__file__).resolve().parent.parent / ".test-artifacts"))


@pytest.fixture(scope="module")
def run(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("viewer") / "run"
    Trainer(tiny_scene, load_config([], [*TINY_TRAIN, "train.steps=6", "train.val_every=0"]), out).run()
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_camera_conversions_round_trip():
    rng = np.random.default_rng(0)
    from fastev.scene.trajectory import quaternion_to_rotation

    R = quaternion_to_rotation(rng.normal(size=4))
    P = _c2w(np.array([1.0, 2.0, 3.0]), _wxyz(R))
    np.testing.assert_allclose(P[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(P[:3, 3], [1, 2, 3])
    cam = view_camera(np.deg2rad(60), 346 / 260, 96)
    assert (cam.width, cam.height) == (96, 72)
    assert cam.fy == pytest.approx(36 / np.tan(np.deg2rad(30)))


def test_modes_render_what_eval_renders(run):
    scene, _, model, _ = load_run(run, "cpu")
    c2w = scene.gt.poses[0]
    cam = scene.camera
    raw = render_mode(model, cam, c2w, "intensity")
    assert raw.image.shape == (cam.height, cam.width, 3) and raw.image.dtype == np.uint8
    from fastev.evaluation.run import render_views

    ref = render_views(model, scene, c2w[None], 4096, progress=False)["color"][0]
    np.testing.assert_allclose(raw.image[..., 0] / 255.0, np.clip(ref[..., 0], 0, 1), atol=1 / 255 + 1e-6)
    fit = display_fit(model, scene, max_side=32)
    assert fit is not None and np.isfinite(fit.A).all()
    mapped = render_mode(model, cam, c2w, "intensity", fit).image
    assert not np.array_equal(mapped, raw.image)
    depth = render_mode(model, cam, c2w, "depth").image
    opacity = render_mode(model, cam, c2w, "opacity").image
    assert depth.shape == opacity.shape == raw.image.shape


def test_views_are_small_while_moving_and_full_when_still(run):
    scene, cfg, model, _ = load_run(run, "cpu")
    v = Viewer(
        model,
        scene,
        scene_windows(scene, cfg.train.window),
        ViewerSettings(port=_free_port(), full_side=40, moving_side=12, still_s=0.2),
    )
    try:

        class _Scene:
            def __init__(self):
                self.images = []

            def set_background_image(self, image, **kw):
                self.images.append(image)

        class _FakeClient:  # the server's side of a browser: its scene handle
            scene = _Scene()

        from fastev.viewer.server import _Client

        fake = _FakeClient()
        v._clients[1] = _Client(scene.gt.poses[0], np.deg2rad(50), 4 / 3, time.perf_counter(), None, fake)
        assert v.step() == 1 and max(fake.scene.images[-1].shape[:2]) == 12  # moving: small
        assert v.step() == 0  # nothing new to draw
        time.sleep(0.25)
        assert v.step() == 1 and max(fake.scene.images[-1].shape[:2]) == 40  # still: full size
        assert v.step() == 0
        v.bump(step=7)  # new weights: drawn again
        assert v.step() == 1
        assert set(v.frame_rates()) == {12, 40}
    finally:
        v.close()


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine (apt install chromium)")
def test_the_page_shows_the_field_and_follows_the_mouse(run):
    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright (pip install playwright) is not installed")
    scene, cfg, model, _ = load_run(run, "cpu")
    port = _free_port()
    v = Viewer(
        model,
        scene,
        scene_windows(scene, cfg.train.window),
        ViewerSettings(port=port, full_side=64, moving_side=16, still_s=0.3),
    )
    found: dict = {}
    errors: list[BaseException] = []
    ARTIFACTS.mkdir(parents=True, exist_ok=True)

    def browse():  # the person: open the page, look, drag the view, switch to depth
        try:
            with sync_api.sync_playwright() as pw:
                browser = pw.chromium.launch(
                    executable_path=CHROMIUM,
                    headless=True,
                    args=[
                        "--no-sandbox",
                        "--disable-gpu",
                        "--disable-quic",
                        "--no-first-run",
                        "--disable-background-networking",
                        "--disable-component-update",
                        "--disable-sync",
                    ],
                )
                page = browser.new_page(viewport={"width": 900, "height": 600})
                page.goto(f"http://127.0.0.1:{port}", wait_until="load")
                canvas = page.locator("canvas").first
                canvas.wait_for(timeout=30000)
                page.get_by_text("Connected").first.wait_for(timeout=30000)
                deadline = time.time() + 60
                while v.stats.frames < 2 and time.time() < deadline:
                    time.sleep(0.2)
                time.sleep(4.0)  # the page fades its loading screen out
                page.screenshot(path=str(ARTIFACTS / "viewer_loaded.png"))
                found["frames_before"] = v.stats.frames
                box = canvas.bounding_box()
                found["box"] = box
                x, y = box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.5
                page.mouse.move(x, y)
                page.mouse.down()
                for k in range(10):
                    page.mouse.move(x + 12 * k, y + 3 * k)
                    time.sleep(0.03)
                page.mouse.up()
                time.sleep(2.5)
                found["sent"] = None if v.last_image is None else v.last_image.copy()
                found["after"] = page.screenshot(path=str(ARTIFACTS / "viewer_after_drag.png"))
                found["frames_after"] = v.stats.frames
                found["camera_after"] = next(iter(v._clients.values())).c2w.copy()
                page.get_by_role("combobox").first.click()  # the viewer's "Show" control
                page.get_by_role("option", name="depth").click()
                time.sleep(2.0)
                found["mode"] = v.mode
                page.screenshot(path=str(ARTIFACTS / "viewer_depth.png"))
                browser.close()
        except BaseException as e:  # reported in the main thread
            errors.append(e)

    camera_before = None
    t = threading.Thread(target=browse, daemon=True)
    t.start()
    try:
        deadline = time.time() + 120
        while t.is_alive() and time.time() < deadline:  # rendering stays in this thread (Taichi's)
            if v.step() == 0:
                time.sleep(0.02)
            if camera_before is None and v._clients:
                camera_before = next(iter(v._clients.values())).c2w.copy()
        t.join(timeout=5)
        if errors:
            raise errors[0]
        assert "after" in found, "the browser did not finish"
        import cv2

        after = cv2.imdecode(np.frombuffer(found["after"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        box = found["box"]
        # the left part of the canvas, below the browser's notice (the control panel covers the right),
        # against the view the viewer sent: the page shows the render, not its own empty background
        assert found["sent"] is not None, "no view was rendered for the page"
        x0, y0 = int(box["x"] + 0.05 * box["width"]), int(box["y"] + 0.35 * box["height"])
        x1, y1 = int(box["x"] + 0.45 * box["width"]), int(box["y"] + 0.95 * box["height"])
        shown = after[y0:y1, x0:x1].astype(float)
        sent = cv2.resize(found["sent"], (int(box["width"]), int(box["height"])), interpolation=cv2.INTER_LINEAR)
        sent = sent[y0 - int(box["y"]) : y1 - int(box["y"]), x0 - int(box["x"]) : x1 - int(box["x"])].astype(float)
        cv2.imwrite(str(ARTIFACTS / "viewer_sent.png"), found["sent"][..., ::-1])
        to_render = np.abs(shown - sent).mean()
        assert to_render < 12, f"the canvas differs from the rendered view by {to_render:.1f} / 255 on average"
        if np.abs(sent - 255).mean() > 20:  # a render unlike a white page: the page is not blank either
            assert np.abs(shown - 255).mean() > 15, "the canvas is blank"
        assert found["frames_after"] > found["frames_before"], "dragging did not render new views"
        assert not np.allclose(camera_before, found["camera_after"]), "the drag did not move the camera"
        assert found["mode"] == "depth"
    finally:
        v.close()
