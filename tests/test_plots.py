"""fastev.plots: the panels and curves that runs and benchmarks write."""

import cv2
import numpy as np

from fastev.bench import _image_row
from fastev.plots import LABEL_BAND, save_panel


def _tile(value: int, h: int = 20, w: int = 30) -> np.ndarray:
    return np.full((h, w, 3), value, np.uint8)


def test_labels_go_in_a_band_above_the_tiles_never_over_them(tmp_path):
    tiles = [_tile(40), _tile(120), _tile(200, h=15)]
    img = cv2.imread(str(save_panel(tmp_path / "p.png", tiles, ["a", "bb", "ccc"])))
    assert img.shape == (LABEL_BAND + 20, 3 * (30 + 4), 3)
    assert img[:LABEL_BAND].max() > 150  # the labels are drawn, light on black
    body = img[LABEL_BAND:]
    for k, t in enumerate(tiles):  # every tile intact, 4 px apart, bottom-padded
        x = k * 34
        np.testing.assert_array_equal(body[: t.shape[0], x : x + 30], t)
        assert body[:, x + 30 : x + 34].max() == 0 and (body[t.shape[0] :, x : x + 30] == 0).all()
    plain = cv2.imread(str(save_panel(tmp_path / "q.png", tiles)))
    assert plain.shape == (20, 102, 3)


def test_the_ablation_row_takes_each_runs_render_without_its_old_label(tmp_path):
    runs = {}
    for k, value in enumerate((90, 160)):
        (tmp_path / f"r{k}" / "eval").mkdir(parents=True)
        # an eval panel: ground truth, render, error, depth, gt depth
        save_panel(
            tmp_path / f"r{k}" / "eval" / "view_000.png",
            [_tile(30), _tile(value), _tile(0), _tile(0), _tile(0)],
            ["ground truth", "render (fitted)", "|error| x4", "depth", "gt depth"],
        )
        runs[f"without run {k} (detail)"] = {"run": str(tmp_path / f"r{k}")}
    _image_row(tmp_path, "row", runs)
    img = cv2.imread(str(tmp_path / "row.png"))
    assert img.shape == (LABEL_BAND + 20, 3 * 34, 3)
    body = img[LABEL_BAND:]
    for k, value in enumerate((30, 90, 160)):  # ground truth once, then each run's render
        np.testing.assert_array_equal(body[:, k * 34 : k * 34 + 30], _tile(value))


def test_curves_are_drawn_by_matplotlib_with_labelled_axes(tmp_path):
    from fastev.plots import plot_curves

    x = np.arange(50)
    series = {"total": (x, np.exp(-x / 10.0) + 0.01), "geo": (x, np.full(50, np.nan))}
    img = cv2.imread(
        str(plot_curves(tmp_path / "c.png", series, "losses", "step", "loss", log_y=True, size=(400, 300)))
    )
    assert img.shape == (300, 400, 3)
    assert (img < 128).any() and (img > 250).mean() > 0.5  # ink on a light background


def test_curves_without_matplotlib_name_the_extra(tmp_path, monkeypatch):
    import fastev.plots as plots
    from fastev.errors import MissingDependencyError

    monkeypatch.setattr(plots, "plots_available", lambda: False)
    try:
        plots.plot_curves(tmp_path / "c.png", {"a": ([0, 1], [1, 2])}, "t", "x", "y")
    except MissingDependencyError as e:
        assert "fastev[plots]" in str(e) and not (tmp_path / "c.png").exists()
    else:
        raise AssertionError("no error without matplotlib")


def test_video_is_h264_that_browsers_play(tmp_path):
    import imageio.v3 as iio

    from fastev.video import write_video

    frames = [np.full((25, 33, 3), 10 * i, np.uint8) for i in range(6)]  # odd sizes: padded to even
    path = write_video(tmp_path / "v.mp4", frames, fps=12)
    meta = iio.immeta(path, plugin="FFMPEG")
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p") and meta["fps"] == 12
    back = iio.imread(path, plugin="FFMPEG")
    assert back.shape == (6, 26, 34, 3)
    assert abs(int(back[5, :25, :33].mean()) - 50) <= 3


def test_render_video_setting_is_checked_up_front(monkeypatch):
    import fastev.evaluation.novel as novel
    import fastev.video as video
    from fastev.config import load_settings
    from fastev.errors import InputError, MissingDependencyError

    monkeypatch.setattr(video, "video_available", lambda: False)
    monkeypatch.setattr(novel, "video_available", lambda: False)

    def render(video):
        return load_settings([], [f"render.video={video}"]).render

    assert novel.video_wanted(render("auto")) is False and novel.video_wanted(render("false")) is False
    try:
        novel.video_wanted(render("true"))
    except MissingDependencyError as e:
        assert "fastev[video]" in str(e)
    else:
        raise AssertionError("video: true without the extra passed")
    try:
        render("sometimes")
    except InputError as e:
        assert e.field == "render.video" and e.where == "command line"
    else:
        raise AssertionError("a bad render.video passed")
