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
    assert img[:LABEL_BAND].max() > 150                       # the labels are drawn, light on black
    body = img[LABEL_BAND:]
    for k, t in enumerate(tiles):                             # every tile intact, 4 px apart, bottom-padded
        x = k * 34
        np.testing.assert_array_equal(body[:t.shape[0], x:x + 30], t)
        assert body[:, x + 30:x + 34].max() == 0 and (body[t.shape[0]:, x:x + 30] == 0).all()
    plain = cv2.imread(str(save_panel(tmp_path / "q.png", tiles)))
    assert plain.shape == (20, 102, 3)


def test_the_ablation_row_takes_each_runs_render_without_its_old_label(tmp_path):
    runs = {}
    for k, value in enumerate((90, 160)):
        (tmp_path / f"r{k}" / "eval").mkdir(parents=True)
        # an eval panel: ground truth, render, error, depth, gt depth
        save_panel(tmp_path / f"r{k}" / "eval" / "view_000.png", [_tile(30), _tile(value), _tile(0), _tile(0), _tile(0)],
                   ["ground truth", "render (fitted)", "|error| x4", "depth", "gt depth"])
        runs[f"without run {k} (detail)"] = {"run": str(tmp_path / f"r{k}")}
    _image_row(tmp_path, "row", runs)
    img = cv2.imread(str(tmp_path / "row.png"))
    assert img.shape == (LABEL_BAND + 20, 3 * 34, 3)
    body = img[LABEL_BAND:]
    for k, value in enumerate((30, 90, 160)):                 # ground truth once, then each run's render
        np.testing.assert_array_equal(body[:, k * 34:k * 34 + 30], _tile(value))
