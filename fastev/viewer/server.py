"""The web viewer (viser, the optional extra ``viewer``): orbit a camera around a run's field in the
browser, switch intensity / depth / opacity, see the training cameras and the events of a window.

Rendering happens only where ``Viewer.step`` is called (the main loop of ``fastev view``, or between
training steps): viser's callbacks run in its own threads and only record what a client asked for,
so the field, Taichi and CUDA are used from one thread. While a client's camera moves, views are
rendered small (``moving_side`` pixels); once it has been still for ``still_s`` seconds, at
``full_side`` pixels.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MissingDependencyError
from .views import MODES, display_fit, events_image, fit_from_metrics, render_mode, view_camera

__all__ = ["Viewer", "ViewerSettings", "VIEWER_EXTRA", "require_viser"]

VIEWER_EXTRA = "pip install 'fastev[viewer]' (viser)"
RESEND_S = 1.0  # seconds after a view is sent until it is sent once more


def require_viser():
    """The viser module, or a MissingDependencyError naming the extra.

    Returns:
        The imported ``viser`` module.

    Raises:
        MissingDependencyError: naming the extra (``VIEWER_EXTRA``) when viser is not installed.
    """
    try:
        import viser
    except ImportError:
        raise MissingDependencyError(f"the viewer needs viser: {VIEWER_EXTRA}") from None
    return viser


@dataclass
class ViewerSettings:
    """Where the viewer serves its page and how large it renders.

    Attributes:
        host, port: where the page is served (127.0.0.1: this machine only; reach a server through
            ``ssh -L PORT:localhost:PORT``).
        full_side, moving_side: the longer side in pixels of a still and of a moving view.
        still_s: seconds without camera motion before the full view.
        frusta: training cameras drawn at most.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    full_side: int = 346
    moving_side: int = 96
    still_s: float = 0.25
    frusta: int = 40


@dataclass
class _Client:
    """What one browser asked for: its camera (OpenCV c2w), when it last moved, what is on its screen."""

    c2w: np.ndarray
    fov_y: float
    aspect: float
    moved_at: float
    shown: tuple | None = None  # (camera key, side, mode, model version) of the image on screen
    handle: object = None
    image: np.ndarray | None = None  # the latest view sent, sent once more a moment later (a page that
    sent_at: float = 0.0  # was still loading when it came drops it)
    resent: bool = True


@dataclass
class _Stats:
    frames: int = 0
    seconds: float = 0.0
    last_side: int = 0
    per_side: dict = field(default_factory=dict)  # side -> [frames, seconds]


def _c2w(position: np.ndarray, wxyz: np.ndarray) -> np.ndarray:
    """[4, 4] camera-to-world from viser's camera (OpenCV axes: +z forward, +y down, as fastev's)."""
    w, x, y, z = (float(v) for v in wxyz)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    P = np.eye(4)
    P[:3, :3], P[:3, 3] = R, np.asarray(position, float)
    return P


def _wxyz(R: np.ndarray) -> np.ndarray:
    from ..scene.trajectory import rotation_to_quaternion

    x, y, z, w = rotation_to_quaternion(R)
    return np.array([w, x, y, z])


class Viewer:
    """A viser server showing ``model`` (a fastev Model) of ``scene``.

    Args:
        model: the field to render (its weights may change between ``step`` calls: ``bump`` says so).
        scene: the run's scene (cameras, events, ground truth for the colour fit).
        windows: the training windows (``fastev.priors.scene_prior.scene_windows``), for the events panel.
        settings: where to serve and how large to render.
        metrics: a stored evaluation (``RUN/eval/metrics.json``) whose colour fit to use, if any.
        training: show the training panel (step, loss curve).
    """

    def __init__(
        self,
        model,
        scene,
        windows,
        settings: ViewerSettings | None = None,
        metrics: dict | None = None,
        training: bool = False,
    ):
        viser = require_viser()
        self.model, self.scene, self.windows = model, scene, windows
        self.s = settings or ViewerSettings()
        self.version = 0  # bumped when the weights change
        self.mode = "intensity"
        self.stats = _Stats()
        self.last_image: np.ndarray | None = None  # [H, W, 3] uint8 RGB: the latest view sent to a client
        self._lock = threading.Lock()
        self._clients: dict[int, _Client] = {}
        self.fit = fit_from_metrics(metrics) if metrics else None
        self._fit_version = 0 if self.fit is not None else -1
        self.server = viser.ViserServer(host=self.s.host, port=self.s.port, verbose=False)
        self.server.scene.set_up_direction(self._up())
        self._frusta()
        self._gui(training)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    # ------------------------------------------------------------------ set-up
    def _up(self) -> str:
        """The world axis the training cameras' 'up' (-y of OpenCV) points along on average."""
        ups = -self.scene.trajectory.poses[:, :3, 1]
        mean = ups.mean(0)
        k = int(np.argmax(np.abs(mean)))
        return ("+" if mean[k] >= 0 else "-") + "xyz"[k]

    def _gui(self, training: bool) -> None:
        gui = self.server.gui
        self._mode = gui.add_dropdown("Show", MODES, initial_value=self.mode)
        self._mode.on_update(lambda _: self._set_mode(self._mode.value))
        self._refit = gui.add_button("Fit colours to the ground truth", disabled=self.scene.gt is None)
        self._refit.on_click(lambda _: self._ask_refit())
        self._fps = gui.add_markdown("")
        n = len(self.windows)
        self._window = gui.add_slider("Window", 0, max(n - 1, 0), 1, initial_value=n // 2, disabled=n <= 1)
        self._window.on_update(lambda _: self._show_window())
        self._events = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="Events of the window")
        self._show_window()
        self._step = self._curve = None
        if training:
            self._step = gui.add_markdown("step 0")
            self._curve = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                (self._series("step"), self._series("loss")),
                title="training loss (log scale)",
                aspect=1.6,
                scales={"x": {"time": False, "auto": True}, "y": {"distr": 3}},
            )
        self._refit_wanted = self.fit is None and self.scene.gt is not None

    @staticmethod
    def _series(label: str) -> dict:
        return {"label": label} if label == "step" else {"label": label, "stroke": "#d95f02", "width": 1.5}

    def _frusta(self) -> None:
        cam, tr = self.scene.camera, self.scene.trajectory
        fov_y = 2 * np.arctan(0.5 * cam.height / cam.fy)
        pick = np.unique(np.linspace(0, len(tr) - 1, min(self.s.frusta, len(tr))).round().astype(int))
        scale = 0.02 * float(np.linalg.norm(np.ptp(tr.centres, axis=0)) or 1.0)
        self._frustum_handles = {}
        for i in pick:
            P = tr.poses[i]
            self._frustum_handles[int(i)] = self.server.scene.add_camera_frustum(
                f"/cameras/{int(i):06d}",
                fov=float(fov_y),
                aspect=cam.width / cam.height,
                scale=scale,
                wxyz=_wxyz(P[:3, :3]),
                position=P[:3, 3],
                color=(120, 120, 120),
            )

    def _show_window(self) -> None:
        """The selected window's events in the panel, and on the frustum of its end camera (its start
        camera beside it), so the events sit where they were seen from."""
        if not len(self.windows):
            return
        w = int(self._window.value)
        img = events_image(self.scene, float(self.windows.t0[w]), float(self.windows.t1[w]))
        self._events.image = img
        cam, tr = self.scene.camera, self.scene.trajectory
        fov_y = float(2 * np.arctan(0.5 * cam.height / cam.fy))
        scale = 0.05 * float(np.linalg.norm(np.ptp(tr.centres, axis=0)) or 1.0)
        for name, frame, color, image in (
            ("start", self.windows.start_frames[w], (40, 90, 220), None),
            ("end", self.windows.end_frames[w], (220, 60, 40), img),
        ):
            P = tr.poses[int(frame)]
            self.server.scene.add_camera_frustum(
                f"/window/{name}",
                fov=fov_y,
                aspect=cam.width / cam.height,
                scale=scale,
                wxyz=_wxyz(P[:3, :3]),
                position=P[:3, 3],
                color=color,
                image=image,
            )

    # ------------------------------------------------------------------ client callbacks (viser's threads)
    def _connect(self, client) -> None:
        tr = self.scene.trajectory
        P = self.scene.gt.poses[0] if self.scene.gt is not None and len(self.scene.gt) else tr.poses[0]
        aabb = np.asarray(self.scene.meta.aabb)
        client.camera.position = P[:3, 3]
        client.camera.wxyz = _wxyz(P[:3, :3])
        client.camera.look_at = (aabb[:3] + aabb[3:]) / 2
        with self._lock:
            self._clients[client.client_id] = _Client(
                P.copy(), float(client.camera.fov), float(client.camera.aspect), time.perf_counter(), None, client
            )

        @client.camera.on_update
        def _(camera) -> None:
            with self._lock:
                c = self._clients.get(client.client_id)
                if c is not None:
                    c.c2w = _c2w(camera.position, camera.wxyz)
                    c.fov_y, c.aspect, c.moved_at = float(camera.fov), float(camera.aspect), time.perf_counter()

    def _disconnect(self, client) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)

    def _set_mode(self, mode: str) -> None:
        with self._lock:
            self.mode = mode

    def _ask_refit(self) -> None:
        with self._lock:
            self._refit_wanted = True

    # ------------------------------------------------------------------ rendering (the caller's thread)
    def bump(self, step: int | None = None, loss: list[tuple[int, float]] | None = None) -> None:
        """The weights changed (training): views are rendered again; ``step`` and the ``loss`` curve
        update the training panel.

        Args:
            step: the training step now (None: the panel keeps its text).
            loss: the loss curve so far, (step, loss) pairs (None or empty: unchanged).
        """
        self.version += 1
        if step is not None and self._step is not None:
            self._step.content = f"step {step}"
        if loss and self._curve is not None:
            steps = np.array([s for s, _ in loss], float)
            vals = np.array([max(v, 1e-12) for _, v in loss], float)
            self._curve.data = (steps, vals)

    def step(self, budget_s: float | None = None) -> int:
        """Render what the clients are waiting for (small while a camera moves, full once it is still),
        stopping when ``budget_s`` seconds are spent. Call it from the thread that owns the field.

        Args:
            budget_s: seconds to spend at most (None: everything pending).

        Returns:
            The number of views rendered.
        """
        t_start = time.perf_counter()
        if self._refit_wanted:
            self.fit, self._refit_wanted, self._fit_version = display_fit(self.model, self.scene), False, self.version
        done = 0
        with self._lock:
            todo = list(self._clients.items())
            mode = self.mode
        for _, c in todo:
            if budget_s is not None and time.perf_counter() - t_start >= budget_s:
                break
            still = time.perf_counter() - c.moved_at >= self.s.still_s
            side = self.s.full_side if still else self.s.moving_side
            key = (c.c2w.tobytes(), round(c.fov_y, 4), round(c.aspect, 3))
            want = (key, side, mode, self.version)
            if c.shown == want or (
                c.shown is not None and c.shown[:3] == want[:3] and c.shown[1] >= side and c.shown[3] == self.version
            ):
                if not c.resent and time.perf_counter() - c.sent_at > RESEND_S:
                    self._send(c, c.image)
                    c.resent = True
                continue
            cam = view_camera(c.fov_y, c.aspect, side)
            res = render_mode(self.model, cam, c.c2w, mode, self.fit)
            if not self._send(c, res.image):
                continue
            c.shown, c.image, c.sent_at, c.resent = want, res.image, time.perf_counter(), False
            self.last_image = res.image
            done += 1
            self._count(side, res.seconds)
        return done

    @staticmethod
    def _send(c: _Client, image: np.ndarray) -> bool:
        try:
            c.handle.scene.set_background_image(image, format="jpeg", jpeg_quality=90)
        except Exception:  # the client left while we rendered
            return False
        return True

    def _count(self, side: int, seconds: float) -> None:
        st = self.stats
        st.frames += 1
        st.seconds += seconds
        st.last_side = side
        f, s = st.per_side.get(side, [0, 0.0])
        st.per_side[side] = [f + 1, s + seconds]
        self._fps.content = f"{side} px view: {1.0 / max(seconds, 1e-6):.1f} frames/s"

    def frame_rates(self) -> dict[int, float]:
        """Frames per second of the views rendered so far, by longer side in pixels.

        Returns:
            {longer side in pixels: frames per second of rendering}.
        """
        return {side: f / max(s, 1e-9) for side, (f, s) in self.stats.per_side.items()}

    def url(self) -> str:
        """The page's address.

        Returns:
            ``http://HOST:PORT`` of the running server.
        """
        return f"http://{self.s.host}:{self.server.get_port()}"

    def close(self) -> None:
        """Stop the server (the page stops updating)."""
        self.server.stop()


def read_metrics(run_dir: str | Path) -> dict | None:
    """``RUN/eval/metrics.json`` if an evaluation wrote one, else None."""
    p = Path(run_dir) / "eval" / "metrics.json"
    try:
        return json.loads(p.read_text()) if p.is_file() else None
    except (OSError, ValueError):
        return None
