"""tools/validate_prior.py and tools/prior_model_floor.py (the commands behind the prior's tables in
docs/BENCHMARKS.md) on a tiny scene."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fastev.scene import Scene
from tool_loader import load_tool


def _tool(name: str = "validate_prior"):
    return load_tool(name)


def test_window_lengths_follow_the_trainers_draw():
    tool = _tool()
    assert tool.window_lengths(5, 4, None).tolist() == [4] * 5
    drawn = tool.window_lengths(2000, 4, 50)
    assert drawn.min() >= 1 and drawn.max() <= 50 and 20 < np.median(drawn) < 31


def test_centred_windows_hold_their_view_and_stay_on_the_trajectory():
    tool = _tool()
    frames = np.linspace(0.0, 1.0, 21)
    w = tool.centred_windows(frames, np.array([0.0, 0.5, 1.0]), np.array([4, 6, 4]))
    assert (w.end_frames - w.start_frames).tolist() == [4, 6, 4]
    assert w.start_frames.min() >= 0 and w.end_frames.max() <= 20
    assert w.t0[1] <= 0.5 <= w.t1[1]


def test_flow_errors_on_a_tiny_scene(tiny_scene, tmp_path, capsys):
    out = tmp_path / "rows.json"
    rc = _tool().main(
        [str(tiny_scene), "--frames-max", "5", "--json", str(out), "priors.iterations=5", "priors.min_events=10"]
    )
    assert rc == 0
    (row,) = json.loads(out.read_text())
    assert row["windows"] >= 1 and row["frames_per_window"].startswith("U[1, 5]")
    # the row's plumbing only: at 32 x 24 and 12 degrees of orbit a frame, 5 iterations recover little (the
    # optimiser's accuracy is tested on streams of known flow in test_priors.py, the error's arithmetic below)
    assert math.isfinite(row["median_epe_px"]) and row["median_epe_px"] >= 0 and row["median_flow_px"] > 0
    assert row["model"] == "grid_flow"
    assert capsys.readouterr().out.count("|") > 5  # the Markdown row


@pytest.mark.parametrize("anchor_frames, anchors", [(40, 1), (0, 0)])
def test_contrast_gains_of_an_events_only_scene_name_their_anchors(
    tiny_scene, tmp_path, capsys, anchor_frames, anchors
):
    """No poses, no ground truth: the gain row, with the anchors used, and the note when one anchor
    spans every window (40 frames at 30 fps are longer than the 1 s recording)."""
    s = Scene.load(tiny_scene)
    s.trajectory, s.gt = None, None
    s.save(tmp_path / "events_only")
    out = tmp_path / "row.json"
    rc = _tool().main(
        [
            str(tmp_path / "events_only"),
            "--json",
            str(out),
            "priors.iterations=5",
            "priors.min_events=10",
            "train.window.events_only_fps=30",
            "train.window.max_frames=2",
            f"priors.anchor_frames={anchor_frames}",
        ]
    )
    assert rc == 0
    (row,) = json.loads(out.read_text())
    assert row["windows"] >= 2 and math.isfinite(row["median_gain"]) and row["anchors"] == anchors
    text = capsys.readouterr().out
    if anchors:
        assert "1 anchor of" in text and "note: one anchor window" in text and row["anchor_note"]
    else:
        assert "windows fitted alone" in text and "note:" not in text and row["anchor_note"] is None


@pytest.mark.parametrize("answer", ["truth", "rest"])
def test_flow_error_measures_against_the_ground_truth(tiny_scene, tmp_path, answer):
    """The error arithmetic itself (units, sign, the window's duration): a prior that answers the ground
    truth's displacement scores ~0 px, one that answers "no motion" scores the flow's own size."""
    tool = _tool()
    scene = Scene.load(tiny_scene)
    real = tool.compute_motion_prior

    def oracle(events, windows, settings, **kw):
        prior = real(events, windows, settings, **kw)
        dt = (windows.t1 - windows.t0)[:, None, None, None]
        truth = scene.gt.flow[: len(windows)] * dt  # every ground-truth view, in order
        prior.flow = (truth if answer == "truth" else 0.0 * truth).astype(np.float16)
        return prior

    tool.compute_motion_prior = oracle
    out = tmp_path / "rows.json"
    assert (
        tool.main([str(tiny_scene), "--frames", "4", "--json", str(out), "priors.iterations=2", "priors.min_events=10"])
        == 0
    )
    (row,) = json.loads(out.read_text())
    assert row["windows"] >= 2 and row["median_flow_px"] > 0.5
    if answer == "truth":
        assert row["median_epe_px"] < 0.01 * row["median_flow_px"]
    else:
        assert row["median_relative_epe"] == pytest.approx(1.0, abs=1e-3)


def test_refit_report_scores_each_blurred_window_both_ways(tiny_scene, tmp_path, capsys):
    # --refits: the windows below gain 1 on the anchors' motion, with that motion and with their own fit
    out = tmp_path / "rows.json"
    assert (
        _tool().main(
            [
                str(tiny_scene),
                "--frames-max",
                "2",
                "--refits",
                "--json",
                str(out),
                "priors.iterations=5",
                "priors.min_events=10",
                "priors.anchor_frames=4",
                "priors.anchor_stride=2",
            ]
        )
        == 0
    )
    (row,) = json.loads(out.read_text())
    assert row["refits"], "this tiny case has a window blurred by the anchors (gain 0.995)"
    for q in row["refits"]:
        assert q["gain_anchors"] < 1.0 and 1 <= q["frames"] <= 2
        assert (q["gain_own"] > q["gain_anchors"]) if q["refitted"] else (q["gain_own"] == q["gain_anchors"])
        assert math.isfinite(q["epe_anchors_px"]) and math.isfinite(q["epe_own_px"])
        assert q["refitted"] or q["epe_own_px"] == q["epe_anchors_px"]
    assert "on the anchors' motion" in capsys.readouterr().out


def test_start_time_error_reads_the_flow_where_the_content_was_at_the_start():
    # a camera moving +0.1 m/s along x past a plane at 2 m, then one with a nearer strip (parallax): a flow
    # that is exact in the start convention scores 0, one off by 1 px scores 1, and the middle-time
    # reading of the strip's field (placed half a displacement off) scores worse than the start-time one
    from types import SimpleNamespace

    from fastev.priors.windows import Windows
    from fastev.scene.camera import PinholeCamera
    from fastev.scene.trajectory import Trajectory

    tool = _tool()
    cam = PinholeCamera.from_fov(40, 20, 60.0)
    times = np.linspace(0.0, 1.0, 11)
    poses = np.tile(np.eye(4), (11, 1, 1))
    poses[:, 0, 3] = 0.1 * times
    traj = Trajectory(times, poses)
    depth = np.full((20, 40), 2.0)
    gt = SimpleNamespace(depth=depth[None], poses=traj.interpolate(np.array([0.5])))
    scene = SimpleNamespace(gt=gt, camera=cam, trajectory=traj)
    w = Windows(np.array([0]), np.array([10]), np.array([0.0]), np.array([1.0]), 10, 0)
    m = np.zeros((20, 40), bool)
    m[5:15, 10:30] = True
    flow = np.zeros((20, 40, 2))
    flow[..., 0] = -cam.fx * 0.1 / 2.0
    assert tool.start_time_error(scene, flow, w, np.array([0]), 0, m) == pytest.approx(0.0, abs=1e-6)
    assert tool.start_time_error(scene, flow + [1.0, 0.0], w, np.array([0]), 0, m) == pytest.approx(1.0, abs=1e-6)
    # a strip at 1 m moves twice as fast: at the window's start it sat half its displacement further right
    near = depth.copy()
    near[:, 15:25] = 1.0
    scene.gt = SimpleNamespace(depth=near[None], poses=gt.poses)
    fast, slow = -cam.fx * 0.1, -cam.fx * 0.1 / 2.0
    xs = np.arange(40)[None, :].repeat(20, 0)
    middle = np.where(((xs >= 15) & (xs < 25))[..., None], [fast, 0.0], [slow, 0.0])
    shift = -fast / 2.0  # px: the strip's start position, right of its middle
    start = np.where(((xs >= 15 + shift) & (xs < 25 + shift))[..., None], [fast, 0.0], [slow, 0.0])
    strip = np.zeros((20, 40), bool)
    strip[5:15, 15:25] = True
    e_start, e_middle = (tool.start_time_error(scene, f, w, np.array([0]), 0, strip) for f in (start, middle))
    assert e_start < 0.1 * abs(fast) and e_middle > 2 * e_start
    # no depth: no score
    assert math.isnan(tool.start_time_error(SimpleNamespace(gt=SimpleNamespace(depth=None)), flow, w, [0], 0, m))


def test_flow_errors_honour_the_batch_size(tiny_scene, tmp_path):
    # priors.batch_windows reaches the prior (windows per launch), and does not change the flow error
    tool, seen = _tool(), []
    real = tool.compute_motion_prior
    tool.compute_motion_prior = lambda *a, **k: (seen.append(a[2].batch_windows), real(*a, **k))[1]
    rows = []
    for b in (1, 64):
        out = tmp_path / f"rows{b}.json"
        assert (
            tool.main(
                [
                    str(tiny_scene),
                    "--frames-max",
                    "5",
                    "--json",
                    str(out),
                    "priors.iterations=5",
                    "priors.min_events=10",
                    f"priors.batch_windows={b}",
                ]
            )
            == 0
        )
        rows.append(json.loads(out.read_text())[0])
    assert seen == [1, 64]
    assert math.isclose(rows[0]["median_epe_px"], rows[1]["median_epe_px"], rel_tol=1e-3, abs_tol=1e-4)


def test_model_floor_fits_what_each_model_can_represent():
    floor = _tool("prior_model_floor")
    g = np.random.default_rng(0)
    xy = g.uniform([0, 0], [79, 59], (400, 2))  # pixel positions of an 80 x 60 image
    # a translation plus a zoom about the centre: a homography fits exactly, and so does any node field
    # (it is affine); a depth-like bump in the flow: only fine node fields follow it
    affine = 2.0 + 0.05 * (xy - [40, 30])
    assert floor.homography_residual(xy, affine) < 1e-6
    assert floor.node_field_residual(xy, affine, 3, 60, 80) < 1e-6
    bump = np.exp(-((xy - [40, 30]) ** 2).sum(1) / 200.0)[:, None] * [6.0, 0.0]
    coarse, fine = (floor.node_field_residual(xy, bump, n, 60, 80) for n in (3, 17))
    assert fine < 0.5 * coarse and floor.homography_residual(xy, bump) > fine


def test_model_floor_runs_on_a_tiny_scene(tiny_scene, capsys):
    assert _tool("prior_model_floor").main([str(tiny_scene), "--views", "3", "--frames", "4", "--nodes", "3"]) == 0
    assert capsys.readouterr().out.count("homography") >= 1


def test_contrast_check_scores_the_prior_against_the_ground_truth_field(tiny_scene, capsys):
    floor = _tool("prior_model_floor")

    rows = floor.contrast_check(
        Scene.load(tiny_scene), 3, 4, ["priors.iterations=5", "priors.min_events=10", "priors.grid_nodes=[5,5]"]
    )
    assert rows
    for _, g_fit, g_gt, e_fit, e_gt in rows:
        assert math.isfinite(g_fit) and math.isfinite(g_gt) and g_fit > 0 and g_gt > 0
        assert e_gt <= e_fit + 1e-6  # least squares on the held nodes: never worse than the prior's field
    assert (
        floor.main(
            [
                str(tiny_scene),
                "--contrast",
                "--views",
                "3",
                "--frames",
                "4",
                "priors.iterations=5",
                "priors.min_events=10",
            ]
        )
        == 0
    )
    assert "contrast gain prior" in capsys.readouterr().out


def test_event_model_check_on_a_tiny_scene(tiny_scene, capsys):
    tool = _tool("check_event_model")

    scene = Scene.load(tiny_scene)
    rows = tool.linear_model_errors(scene, 4, [1.0, 4.0])
    assert len(rows) == 3 and sum(n for _, _, n in rows) > 0
    assert all(e >= 0 and z >= 0 and math.isfinite(e) for e, z, _ in rows)
    # the summed polarity is what the stream holds: its total equals the sum of signs in the interval
    t0, t1 = float(scene.events.t[0]), float(scene.events.t[-1]) + 1e-6
    assert tool.summed_polarity(scene, t0, t1).sum() == np.sign(scene.events.p.astype(float)).sum()
    assert tool.main([str(tiny_scene), "--frames", "2", "4", "--bins", "1", "4"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n| 2 |") + out.count("\n| 4 |") == 2 and "|d| >= 4 px" in out


def test_geometry_check_finds_the_de_rotated_flow_exact_and_the_magnitude_off(tiny_scene, capsys):
    # ground truth in the geometry loss: on the built-in orbit the de-rotated flow gives the true depths
    # (loss ~0 at the true depth), the paper's |F| does not; the prior's rows run and are finite
    rc = _tool("check_geometry_prior").main(
        [str(tiny_scene), "--prior-frames", "3", "priors.iterations=5", "priors.min_events=10"]
    )
    assert rc == 0
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines() if line.startswith("| builtin")]
    by = {(r[1].strip(), r[2].strip()): [float(v) for v in r[3:]] for r in rows}
    views, corr, offset, loss_true, loss_const, target_err, shape_err = by[("ground-truth flow", "de-rotated")]
    assert loss_true < 0.01 and target_err < 0.02 and shape_err < 0.02 and corr > 0.99
    views, corr, offset, loss_true_f, loss_const_f, target_err_f, shape_err_f = by[
        ("ground-truth flow", "abs F (the paper)")
    ]
    assert loss_true_f > 0.1 and target_err_f > 0.3 and shape_err_f > 0.1 and offset < -0.3
    assert any(k[0].startswith("prior, 3-frame") for k in by)
    assert all(np.isfinite(v).all() for v in by.values())


def test_stage_times_name_each_stage_and_restore_the_module(tiny_scene, tmp_path, capsys):
    from fastev.priors import cmax

    stage = cmax._stage
    out = tmp_path / "rows.json"
    assert (
        _tool().main(
            [
                str(tiny_scene),
                "--frames",
                "4",
                "--stage-times",
                "--json",
                str(out),
                "priors.iterations=3",
                "priors.min_events=10",
            ]
        )
        == 0
    )
    (row,) = json.loads(out.read_text())
    assert any(k.startswith("translation 1x1") for k in row["stage_seconds"])
    assert any(k.startswith("grid_flow") for k in row["stage_seconds"])
    assert all(v >= 0 for v in row["stage_seconds"].values())
    assert cmax._stage is stage  # the timers are gone after the command
    assert "multi-start search" in capsys.readouterr().out


def test_window_displacement_is_exact_for_known_motions():
    from fastev.priors import validation
    from fastev.scene.camera import PinholeCamera

    cam = PinholeCamera.from_fov(16, 12, 60.0)
    depth = np.full((12, 16), 2.0)
    depth[0, 0] = 0.0  # no depth there: no displacement
    still = np.eye(4)
    assert np.allclose(np.nan_to_num(validation.window_displacement(cam, depth, still, still, still)), 0.0)
    # the camera moving 0.1 m along +x (OpenCV axes): a plane at 2 m moves by -fx * 0.1 / 2 px in u
    t0, t1 = still.copy(), still.copy()
    t0[0, 3], t1[0, 3] = -0.05, 0.05
    d = validation.window_displacement(cam, depth, still, t0, t1)
    assert np.isnan(d[0, 0]).all()
    np.testing.assert_allclose(d[1:, :, 0], -cam.fx * 0.1 / 2.0, rtol=1e-9)
    np.testing.assert_allclose(d[1:, :, 1], 0.0, atol=1e-9)
    # a nearer point moves more (parallax), in proportion to its inverse depth
    depth[5, 5] = 1.0
    assert validation.window_displacement(cam, depth, still, t0, t1)[5, 5, 0] == pytest.approx(-cam.fx * 0.1)


def test_error_parts_split_the_flow_error_and_check_the_lines(tiny_scene, capsys):
    tool = _tool("prior_error_parts")
    assert (
        tool.main([str(tiny_scene), "--views", "2", "--frames", "2", "priors.iterations=5", "priors.min_events=10"])
        == 0
    )
    lines = [r.split("|")[1:-1] for r in capsys.readouterr().out.splitlines() if r.startswith("| ")]
    header, median = [c.strip() for c in lines[0]], [float(c) for c in lines[-1][1:]]
    assert header[1:] == [
        "frames",
        "epe_px",
        "true_px",
        "mean_flow_error_px",
        "best_scale",
        "epe_rescaled_px",
        "truth_linearised_px",
        "truth_off_line_px",
    ]
    assert np.isfinite(median).all() and median[0] == 2 and median[1] > 0 and median[2] > 0
    # the simulator's true flow lies on the poses' lines (to the error of flow x duration over 24-degree windows)
    assert median[-1] < 0.05 * median[2], median
    # flow x duration is close to the exact displacement, not equal to it over 24 degrees of orbit
    assert 0 < median[-2] < 0.25 * median[2], median
    # the orbit: exact on lines at small turns, bent past MAX_LINE_ERROR_PX at large ones
    errors = dict(tool.orbit_line_errors(96, 72, 60.0))
    assert errors[2.0] < 0.01 and errors[90.0] > 1.0
    assert all(errors[a] <= errors[b] for a, b in zip(sorted(errors), sorted(errors)[1:]))
