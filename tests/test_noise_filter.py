"""The background-activity filter (``fastev convert --filter-noise``): isolated events go, edges stay."""

from __future__ import annotations

import numpy as np
import pytest

from error_support import input_error
from fastev.cli import main
from fastev.scene import EventStream, Scene
from fastev.scene.noise_filter import filter_background_activity, supported_events

W, H = 30, 20


def _edge_and_noise(seed: int = 0, n_noise: int = 200):
    """A vertical edge swept left to right over 0.3 s (one event per pixel it crosses, 10 ms per
    column) and isolated noise events at random pixels and times; (stream, [N] bool is_noise)."""
    rng = np.random.default_rng(seed)
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    t_edge = cols.ravel() * 0.01 + rng.uniform(0, 0.002, cols.size)
    x = np.concatenate([cols.ravel(), rng.integers(0, W, n_noise)])
    y = np.concatenate([rows.ravel(), rng.integers(0, H, n_noise)])
    t = np.concatenate([t_edge, rng.uniform(0, 0.3, n_noise)])
    noise = np.concatenate([np.zeros(cols.size, bool), np.ones(n_noise, bool)])
    order = np.argsort(t, kind="stable")
    p = np.ones(len(t), np.int8)
    return EventStream.from_arrays(x[order], y[order], t[order], p, width=W, height=H), noise[order]


def test_hand_case_neighbours_within_dt_and_not_the_pixel_itself():
    # (x, y, t): a pair of neighbours 1 ms apart, the same pixel twice, a far pair, a late neighbour
    ev = EventStream.from_arrays(
        [5, 6, 10, 10, 0, 20, 21],
        [5, 5, 10, 10, 0, 3, 4],
        [0.000, 0.001, 0.002, 0.0025, 0.003, 0.004, 0.030],
        [1] * 7,
        width=W,
        height=H,
    )
    keep = supported_events(ev, 0.005)
    # (6, 5) has its neighbour (5, 5) 1 ms before; (5, 5) has nothing before it; a pixel's own earlier
    # event does not count; (21, 4) is a diagonal neighbour of (20, 3) but 26 ms later
    assert keep.tolist() == [False, True, False, False, False, False, False]
    assert supported_events(ev, 0.03).tolist() == [False, True, False, False, False, False, True]


def test_equal_timestamps_support_each_other_and_the_border_is_safe():
    ev = EventStream.from_arrays(
        [0, 1, W - 1, W - 2], [0, 0, H - 1, H - 1], [0.1, 0.1, 0.2, 0.2], [1, -1, 1, 1], width=W, height=H
    )
    assert supported_events(ev, 0.001).all()


def test_edge_kept_and_most_noise_dropped():
    ev, noise = _edge_and_noise()
    keep = supported_events(ev, 0.012)
    # every edge pixel but the first column has its left neighbour 8-12 ms before it
    edge_kept = keep[~noise].mean()
    assert edge_kept >= 1 - 1 / W - 1e-9
    assert keep[noise].mean() < 0.35  # an isolated event survives only by chance
    kept, dropped = filter_background_activity(ev, 0.012)
    assert len(kept) == keep.sum() and dropped == (~keep).sum()
    np.testing.assert_array_equal(kept.t, ev.t[keep])  # order and values kept


def test_empty_stream_and_bad_dt():
    empty = EventStream.from_arrays([], [], [], [], width=W, height=H)
    assert supported_events(empty, 0.01).shape == (0,)
    ev, _ = _edge_and_noise()
    for bad in (0.0, -1.0, float("nan")):
        with input_error("noise filter dt"):
            supported_events(ev, bad)


def test_convert_filters_and_records_it(tmp_path, capsys):
    ev, noise = _edge_and_noise()
    np.savez(tmp_path / "ev.npz", x=ev.x, y=ev.y, t=ev.t, p=(ev.p > 0).astype(np.int8), width=W, height=H)
    assert main(["convert", str(tmp_path / "ev.npz"), str(tmp_path / "f"), "--filter-noise", "12"]) == 0
    assert "that no neighbour supports within 12 ms" in capsys.readouterr().err
    sc = Scene.load(tmp_path / "f")
    rec = sc.meta.extra["noise_filter"]
    assert rec["dt_s"] == pytest.approx(0.012) and rec["events_in"] == len(ev)
    assert len(sc.events) == len(ev) - rec["dropped"] == int(supported_events(ev, 0.012).sum())
    from fastev.scene.inspect import format_summary, inspect_scene

    text = format_summary(inspect_scene(tmp_path / "f", image=False))
    assert f"{rec['dropped']:,} of {len(ev):,} events dropped at conversion (no neighbour within 12 ms)" in text
    with pytest.raises(SystemExit) as e:  # refused by the argument parser, before anything is read
        main(["convert", str(tmp_path / "ev.npz"), str(tmp_path / "bad"), "--filter-noise", "0", "--quiet"])
    assert e.value.code == 2
    from fastev.scene.convert import read_scene

    with input_error("noise_filter_s (--filter-noise)"):
        read_scene(tmp_path / "ev.npz", noise_filter_s=-0.01, progress=False)
    assert "--filter-noise" in capsys.readouterr().err and not (tmp_path / "bad").exists()
