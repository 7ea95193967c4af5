"""Hot pixels: found by ``find_hot_pixels``, dropped by ``fastev convert --drop-hot-pixels``, listed by inspect."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fastev.cli import main
from fastev.scene import EventStream, Scene, hot_pixels
from fastev.scene.convert import read_scene
from fastev.scene.hot_pixels import drop_hot_pixels, find_hot_pixels, hot_pixel_warning
from fastev.scene.inspect import format_summary, inspect_scene

W, H = 40, 30
HOT = [(5, 7, 300), (0, 0, 120), (39, 0, 80)]  # (x, y, events): inside, and two corners


def _stream(hot=HOT, seed: int = 0) -> EventStream:
    """A vertical edge swept across the image (every pixel it passes fires 4 times) plus hot pixels
    firing at random times."""
    rng = np.random.default_rng(seed)
    xs, ys, ts = [], [], []
    for col in range(W):  # the edge: column col at t = col / W
        for row in range(H):
            for k in range(4):
                xs.append(col), ys.append(row), ts.append((col + 0.2 * k + 0.1 * rng.random()) / W)
    for x, y, n in hot:
        xs += [x] * n
        ys += [y] * n
        ts += list(rng.uniform(0, 1, n))
    order = np.argsort(ts, kind="stable")
    x, y, t = (np.asarray(a)[order] for a in (xs, ys, ts))
    p = rng.choice([-1, 1], len(t))
    return EventStream.from_arrays(x, y, t, p, width=W, height=H)


def test_finds_exactly_the_hot_pixels_worst_first():
    ev = _stream()
    hot = find_hot_pixels(ev)
    # a hot pixel also carries the edge's 4 events
    assert [(int(x), int(y), int(c)) for x, y, c in zip(hot.x, hot.y, hot.counts)] == [(x, y, n + 4) for x, y, n in HOT]
    assert hot.event_share == pytest.approx(sum(n + 4 for *_, n in HOT) / len(ev))
    assert hot.mask(H, W).sum() == 3 and hot.mask(H, W)[7, 5]


def test_an_edge_alone_or_a_busy_neighbourhood_is_not_hot():
    assert len(find_hot_pixels(_stream(hot=[]))) == 0
    # a pixel at 10x the median but with busy neighbours (a bright texture patch) is not hot
    ev = _stream(hot=[(x, y, 60) for x in (10, 11, 12) for y in (10, 11, 12)])
    assert len(find_hot_pixels(ev)) == 0
    # the neighbours' test: 4 events around, so a hot pixel needs more than 10 x (4 + 1)
    assert len(find_hot_pixels(_stream(hot=[(20, 20, 46)]))) == 0
    assert len(find_hot_pixels(_stream(hot=[(20, 20, 47)]))) == 1
    # at a corner the mean is over its 3 neighbours (4 each), not 8 with zeros outside the image
    assert len(find_hot_pixels(_stream(hot=[(39, 29, 40)]))) == 0
    # the floor: isolated pixels with 2 events each (median 2), so a hot one needs 10 x 2
    x = np.concatenate([np.arange(0, 40, 2), [21]]).repeat(2)
    y = np.concatenate([np.full(20, 4), [21]]).repeat(2)
    for n, found in ((19, 0), (20, 1)):
        xs, ys = np.concatenate([x, np.full(n - 2, 21)]), np.concatenate([y, np.full(n - 2, 21)])
        sparse = EventStream.from_arrays(xs, ys, np.linspace(0, 1, len(xs)), np.ones(len(xs)), width=W, height=H)
        assert len(find_hot_pixels(sparse)) == found


def test_drop_removes_exactly_their_events_and_keeps_order():
    ev = _stream()
    out = drop_hot_pixels(ev, find_hot_pixels(ev))
    assert len(out) == len(ev) - sum(n + 4 for *_, n in HOT)
    assert np.all(np.diff(out.t) >= 0)
    keep = ~np.isin(ev.y.astype(int) * W + ev.x.astype(int), [y * W + x for x, y, _ in HOT])
    np.testing.assert_array_equal(out.t, ev.t[keep])
    np.testing.assert_array_equal(out.p, ev.p[keep])
    assert drop_hot_pixels(out, find_hot_pixels(out)) is out  # none left: the same stream back


def test_bad_factor_and_empty_stream():
    with pytest.raises(ValueError, match="factor"):
        find_hot_pixels(_stream(), 1.0)
    with pytest.raises(ValueError, match="factor"):
        find_hot_pixels(_stream(), float("nan"))
    empty = EventStream.from_arrays([], [], [], [], width=W, height=H)
    assert len(find_hot_pixels(empty)) == 0 and find_hot_pixels(empty).event_share == 0.0


def _npz(path: Path, ev: EventStream) -> None:
    np.savez(path, x=ev.x, y=ev.y, t=ev.t, p=(ev.p > 0).astype(np.int8), width=W, height=H)


def test_convert_drops_them_and_records_it(tmp_path, capsys):
    ev = _stream()
    _npz(tmp_path / "ev.npz", ev)
    # kept by default, listed by inspect with the hint
    assert main(["convert", str(tmp_path / "ev.npz"), str(tmp_path / "raw"), "--quiet"]) == 0
    info = inspect_scene(tmp_path / "raw", image=False)
    assert info["events"] == len(ev) and info["hot_pixels"]["pixels"] == 3
    assert info["hot_pixels"]["worst"][0] == [5, 7, 304] and info["hot_pixels_dropped"] is None
    assert "--drop-hot-pixels" in format_summary(info)
    # dropped with the flag, recorded in scene.yaml, none left
    capsys.readouterr()
    assert main(["convert", str(tmp_path / "ev.npz"), str(tmp_path / "clean"), "--drop-hot-pixels"]) == 0
    assert "of 3 hot pixels" in capsys.readouterr().err
    sc = Scene.load(tmp_path / "clean")
    assert len(sc.events) == len(ev) - sum(n + 4 for *_, n in HOT)
    rec = sc.meta.extra["hot_pixels_dropped"]
    assert rec["pixels"] == 3 and rec["factor"] == 10.0 and rec["events"] == sum(n + 4 for *_, n in HOT)
    info = inspect_scene(tmp_path / "clean", image=False)
    assert info["hot_pixels"]["pixels"] == 0 and "3 dropped at conversion" in format_summary(info)
    # a stricter factor finds only the worst; a bad one is an error before anything is written
    strict = read_scene(tmp_path / "ev.npz", hot_pixel_factor=60.0, progress=False)
    assert strict.meta.extra["hot_pixels_dropped"]["pixels"] == 1
    assert (
        main(["convert", str(tmp_path / "ev.npz"), str(tmp_path / "bad"), "--drop-hot-pixels", "0.5", "--quiet"]) == 2
    )
    assert "factor" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_warning_names_the_scene_above_one_percent(monkeypatch):
    msg = hot_pixel_warning(_stream(), "scenes/x")  # 512 of 5300 events on hot pixels
    assert msg.startswith("warning: scenes/x: 3 hot pixels hold 9.7 % of the events") and "--drop-hot-pixels" in msg
    assert "1.1 %" in hot_pixel_warning(_stream(hot=[(5, 7, 50)]), "s")  # 54 of 4850
    assert hot_pixel_warning(_stream(hot=[]), "s") is None
    monkeypatch.setattr(hot_pixels, "WARN_SHARE", 0.02)  # under the share: quiet
    assert hot_pixel_warning(_stream(hot=[(5, 7, 50)]), "s") is None
