"""Scene.load refuses damaged scene folders with one InputError naming the file, the field and what
was expected (docs/SCENE_FORMAT.md, "Validation"), and still loads a valid one.

Each test copies the tiny simulated scene, damages one thing and checks the error.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from fastev.errors import InputError
from fastev.scene import Scene


@pytest.fixture
def scene_dir(tiny_scene, tmp_path) -> Path:
    d = tmp_path / "s"
    shutil.copytree(tiny_scene, d)
    return d


def _doc(d: Path) -> dict:
    return yaml.safe_load((d / "scene.yaml").read_text())


def _edit(d: Path, key: str, value=None, delete: bool = False) -> None:
    """Set (or delete) the dotted ``key`` of d/scene.yaml."""
    doc = _doc(d)
    *parents, last = key.split(".")
    node = doc
    for k in parents:
        node = node[k]
    if delete:
        del node[last]
    else:
        node[last] = value
    (d / "scene.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def _npz_edit(d: Path, name: str, **arrays) -> None:
    z = dict(np.load(d / name))
    z.update(arrays)
    np.savez(d / name, **z)


def _refused(d: Path, field: str, expected: str, file: str = "scene.yaml") -> InputError:
    """Scene.load(d) fails naming d/``file`` (the full path), ``field`` and an expectation holding
    ``expected``; the message is one line, not an error wrapped in another."""
    with pytest.raises(InputError) as e:
        Scene.load(d)
    err = e.value
    assert err.where == str(d / file), str(err)
    assert err.field == field, str(err)
    assert expected in err.expected, str(err)
    assert str(err).count("field ") == 1 and "\n" not in str(err), str(err)
    return err


def test_valid_scene_loads(scene_dir):
    sc = Scene.load(scene_dir)
    doc = _doc(scene_dir)
    assert len(sc.events) == doc["events"]["count"] > 0
    assert len(sc.trajectory) == doc["trajectory"]["count"] >= 2
    assert len(sc.gt) == doc["ground_truth"]["views"]
    assert sc.gt.mask.dtype == np.bool_ and sc.gt.depth.min() >= 0
    assert Scene.load(scene_dir, load_gt=False).gt is None


# ------------------------------------------------------------------------ 1. numbers in scene.yaml
@pytest.mark.parametrize(
    "key, value, field, expected",
    [
        ("sensor.width", "abc", "sensor.width", "an integer"),
        ("sensor.width", 32.5, "sensor.width", "an integer"),
        ("sensor.width", True, "sensor.width", "an integer"),
        ("sensor.height", 0, "sensor.height", "an integer >= 1"),
        ("events.count", "many", "events.count", "an integer"),
        ("contrast_threshold", "high", "contrast_threshold", "a finite number > 0"),
        ("contrast_threshold", -0.25, "contrast_threshold", "a finite number > 0"),
        ("bounds.aabb", "everywhere", "bounds.aabb", "6 finite numbers"),
        ("bounds.aabb", [1, 1, 1, -1, -1, -1], "bounds.aabb", "min < max"),
        ("color", "rgb", "color", "mono, bayer_rggb"),
        ("extra.gamma", "two", "extra.gamma", "a finite number > 0"),
        ("extra.log_eps", -1.0, "extra.log_eps", "a finite number > 0"),
        ("extra.background", float("nan"), "extra.background", "<= 1"),
        ("extra.refractory_period_s", -1e-4, "extra.refractory_period_s", ">= 0"),
        ("extra", [1, 2], "extra", "a mapping"),
        ("camera.fx", "big", "camera.fx", "a finite number > 0"),
        ("camera.cx", float("nan"), "camera.cx", "a finite number"),
        ("camera.width", -32, "camera.width", "an integer >= 1"),
        ("camera.width", 40, "camera.width", "the sensor's width, 32"),
        ("camera.distortion", [0.0, 0.0], "camera.distortion", "5 finite numbers"),
        ("format_version", True, "format_version", "1"),
    ],
)
def test_bad_yaml_values_are_refused(scene_dir, key, value, field, expected):
    _edit(scene_dir, key, value)
    err = _refused(scene_dir, field, expected)
    assert repr(value)[:4] in (err.got or ""), str(err)  # says what it got


def test_number_text_and_whole_floats_still_load(scene_dir):
    _edit(scene_dir, "contrast_threshold", "2.5e-1")  # YAML 1.1 reads 2.5e-1 as text
    _edit(scene_dir, "sensor.width", 32.0)
    _edit(scene_dir, "extra.gamma", "2.2")
    sc = Scene.load(scene_dir)
    assert sc.meta.contrast_threshold == 0.25 and sc.events.width == 32 and sc.meta.extra["gamma"] == 2.2


# ------------------------------------------------------------------------ 2. no events
def test_zero_events_refused(scene_dir):
    z = dict(np.load(scene_dir / "events.npz"))
    np.savez(scene_dir / "events.npz", **{k: v[:0] for k, v in z.items()})
    _edit(scene_dir, "events.count", 0)
    _refused(scene_dir, "x/y/t/p", "at least one event", "events.npz")


# ------------------------------------------------------------------------ 3. integer times
def test_integer_event_times_refused(scene_dir):
    t = np.load(scene_dir / "events.npz")["t"]
    _npz_edit(scene_dir, "events.npz", t=np.round(t * 1e6).astype(np.int64))
    err = _refused(scene_dir, "t", "float64 seconds", "events.npz")
    assert "fastev convert" in err.expected and "int64" in err.got


def test_integer_trajectory_times_refused(scene_dir):
    ts = np.load(scene_dir / "trajectory.npz")["timestamps"]
    _npz_edit(scene_dir, "trajectory.npz", timestamps=np.arange(len(ts), dtype=np.int64))
    err = _refused(scene_dir, "timestamps", "float64 seconds", "trajectory.npz")
    assert "fastev convert" in err.expected


# ------------------------------------------------------------------------ 4. counts and times in scene.yaml
@pytest.mark.parametrize(
    "key, value, field, expected, file",
    [
        ("events.t_start", 0.5, "events.t_start", "the time of the first event", "scene.yaml"),
        ("events.t_end", "late", "events.t_end", "a finite number", "scene.yaml"),
        ("events.t_end", 99.0, "events.t_end", "the time of the last event", "scene.yaml"),
        ("events.count", 3, "x/y/t/p", "3 events (scene.yaml events.count)", "events.npz"),
        ("trajectory.count", 3, "timestamps/poses", "3 poses (scene.yaml trajectory.count)", "trajectory.npz"),
        ("ground_truth.views", 9, "times", "9 views (scene.yaml ground_truth.views)", "gt.npz"),
    ],
)
def test_yaml_counts_and_times_checked_against_arrays(scene_dir, key, value, field, expected, file):
    _edit(scene_dir, key, value)
    _refused(scene_dir, field, expected, file)


@pytest.mark.parametrize("key", ["events", "sensor", "camera", "bounds", "events.t_start", "trajectory.count"])
def test_required_entries(scene_dir, key):
    _edit(scene_dir, key, delete=True)
    _refused(scene_dir, key, "a value")


def test_optional_blocks_may_be_null(scene_dir):
    _edit(scene_dir, "ground_truth", None)
    _edit(scene_dir, "trajectory", None)
    sc = Scene.load(scene_dir)
    assert sc.gt is None and sc.trajectory is None


# ------------------------------------------------------------------------ 5. ground truth
def test_negative_depth_refused_zero_depth_allowed(scene_dir):
    depth = np.load(scene_dir / "gt.npz")["depth"].copy()
    depth[0] = 0.0  # background: allowed
    _npz_edit(scene_dir, "gt.npz", depth=depth)
    assert Scene.load(scene_dir).gt.depth[0].max() == 0
    depth[0, 1, 2] = -5.0
    _npz_edit(scene_dir, "gt.npz", depth=depth)
    _refused(scene_dir, "depth", ">= 0", "gt.npz")
    depth[0, 1, 2] = np.inf
    _npz_edit(scene_dir, "gt.npz", depth=depth)
    _refused(scene_dir, "depth", "finite", "gt.npz")


def test_integer_mask_refused(scene_dir):
    mask = np.load(scene_dir / "gt.npz")["mask"].astype(np.uint8) * 7
    _npz_edit(scene_dir, "gt.npz", mask=mask)
    _refused(scene_dir, "mask", "bool", "gt.npz")


def test_gt_time_outside_trajectory_refused(scene_dir):
    times = np.load(scene_dir / "gt.npz")["times"].copy()
    times[0] = np.load(scene_dir / "trajectory.npz")["timestamps"][-1] + 5.0
    _npz_edit(scene_dir, "gt.npz", times=times)
    _refused(scene_dir, "times", "inside the trajectory's span", "gt.npz")


# ------------------------------------------------------------------------ 6. keys, name, paths
def test_unknown_keys_refused(scene_dir):
    _edit(scene_dir, "sensr", {"width": 32})
    err = _refused(scene_dir, "sensr", "one of the scene.yaml keys")
    assert "sensor" in err.expected and "ground_truth" in err.expected
    _edit(scene_dir, "sensr", delete=True)
    _edit(scene_dir, "camera.distorton", [0, 0, 0, 0, 0])
    _refused(scene_dir, "camera.distorton", "one of the keys of camera")


def test_name_must_be_text(scene_dir):
    _edit(scene_dir, "name", [1, 2])
    _refused(scene_dir, "name", "text")


@pytest.mark.parametrize("value", ["../../scene/events.npz", "/etc/events.npz", "a/../../events.npz"])
def test_data_file_outside_scene_refused(scene_dir, value):
    _edit(scene_dir, "events.file", value)
    err = _refused(scene_dir, "events.file", "inside")
    assert "leaves the scene folder" in err.got


def test_distortion_required(scene_dir):
    # SCENE_FORMAT.md lists camera.distortion without a default: no silent zeros
    _edit(scene_dir, "camera.distortion", delete=True)
    _refused(scene_dir, "camera.distortion", "a value")


# ------------------------------------------------------------------------ 7. messages
def test_text_file_is_not_an_npz(scene_dir):
    (scene_dir / "events.npz").write_text("x,y,t,p\n1,2,0.1,1\n")
    err = _refused(scene_dir, "file", "a valid .npz archive", "events.npz")
    assert "pickle" not in str(err)


def test_object_array_named(scene_dir):
    z = dict(np.load(scene_dir / "events.npz"))
    z["p"] = np.array([object()] * len(z["p"]), dtype=object)
    np.savez(scene_dir / "events.npz", **z)
    err = _refused(scene_dir, "p", "an array of numbers", "events.npz")
    assert "allow_pickle" not in str(err)


@pytest.mark.parametrize(
    "name, field",
    [("events.npz", "events.file"), ("trajectory.npz", "trajectory.file"), ("gt.npz", "ground_truth.file")],
)
def test_missing_file_names_its_entry(scene_dir, name, field):
    (scene_dir / name).unlink()
    err = _refused(scene_dir, field, "the file it names to exist")
    assert err.got == "no such file" and str(scene_dir / name) in err.expected


def test_one_pose_trajectory_names_the_file(scene_dir):
    tr = dict(np.load(scene_dir / "trajectory.npz"))
    np.savez(scene_dir / "trajectory.npz", timestamps=tr["timestamps"][:1], poses=tr["poses"][:1])
    _edit(scene_dir, "trajectory.count", 1)
    _refused(scene_dir, "timestamps", "at least two poses", "trajectory.npz")
