"""`fastev batch` manifests: every problem named (file, entry, field, expected) before anything runs."""

from __future__ import annotations

import json

import pytest
import yaml

from error_support import input_error
from fastev.batch import plan_batch
from fastev.cli import main
from fastev.errors import InputError
from fastev.manifest import ManifestError, read_manifest
from fastev.pipeline import ENTRY_FILE, RESULT_FILE, entry_run_dir
from fastev.scene.hot_pixels import DEFAULT_FACTOR


def _write(tmp_path, entries, name="manifest.yaml"):
    path = tmp_path / name
    path.write_text(entries if isinstance(entries, str) else yaml.safe_dump(entries))
    return path


def test_a_valid_manifest_reads_into_entries(tiny_scene, tmp_path):
    (tmp_path / "poses.txt").write_text("0 0 0 0 0 0 0 1\n")
    (tmp_path / "rec").mkdir()
    path = _write(
        tmp_path,
        [
            {
                "name": "lego",
                "scene": str(tiny_scene),
                "presets": "mlp",
                "overrides": ["steps=300", "eval.max_views=2"],
            },
            {
                "name": "rec-1",
                "source": "rec",
                "convert": {
                    "poses": "poses.txt",
                    "width": 346,
                    "height": 260.0,
                    "aabb": [-1, -1, -1, 1, 1, 1],
                    "drop_hot_pixels": True,
                    "filter_noise_ms": 5,
                    "scene_name": "r",
                },
            },
        ],
    )
    a, b = read_manifest(path)
    assert (a.index, a.name, a.scene, a.source, a.presets) == (0, "lego", str(tiny_scene.resolve()), None, ("mlp",))
    assert a.overrides == ("train.steps=300", "eval.max_views=2")  # `fastev train`'s rule: no stage -> train
    assert b.scene is None and b.source == str(tmp_path / "rec")  # relative to the manifest's folder
    assert b.convert == {
        "poses": str(tmp_path / "poses.txt"),
        "width": 346,
        "height": 260,
        "aabb": (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0),
        "hot_pixel_factor": DEFAULT_FACTOR,
        "noise_filter_s": 0.005,
        "name": "r",
    }


@pytest.mark.parametrize(
    "entry, field, expected_has",
    [
        ({"scene": "S"}, "entries[0].name", None),
        ({"name": "a/b", "scene": "S"}, "entries[0].name", None),
        ({"name": "a", "scene": "S", "steps": 3}, "(a).steps", None),
        ({"name": "a"}, "(a).scene/source", None),
        ({"name": "a", "scene": "S", "source": "S"}, "(a).scene/source", None),
        ({"name": "a", "scene": "missing"}, "(a).scene", None),
        ({"name": "a", "source": "missing.aedat4"}, "(a).source", None),
        ({"name": "a", "scene": "S", "convert": {"width": 3}}, "(a).convert", None),
        ({"name": "a", "source": "S", "convert": {"width": 0}}, "(a).convert.width", None),
        ({"name": "a", "source": "S", "convert": {"fps": 3}}, "(a).convert.fps", None),
        ({"name": "a", "source": "S", "convert": {"format": "mp4"}}, "(a).convert.format", None),
        ({"name": "a", "source": "S", "convert": {"poses": "nope.txt"}}, "(a).convert.poses", None),
        ({"name": "a", "source": "S", "convert": {"aabb": [1, 0, 0, 0, 1, 1]}}, "(a).convert.aabb", None),
        ({"name": "a", "scene": "S", "overrides": ["train.steps=0"]}, "(a).overrides: train.steps", None),
        ({"name": "a", "scene": "S", "overrides": ["train.stepz=9"]}, "(a).overrides: train.stepz", None),
        # overrides refused two ways: a text without '=' (the form is shown), a list of other than text
        ({"name": "a", "scene": "S", "overrides": "train.steps"}, "(a).overrides", "KEY=VALUE"),
        ({"name": "a", "scene": "S", "overrides": [3]}, "(a).overrides", "a list"),
        ({"name": "a", "scene": "S", "presets": ["nopreset"]}, "(a).presets: preset", "mlp"),  # the presets to use
    ],
)
def test_a_bad_entry_is_named(tiny_scene, tmp_path, entry, field, expected_has):
    entry = {k: (str(tiny_scene) if v == "S" else v) for k, v in entry.items()}
    field = field if field.startswith("entries") else f"entries[0] {field}"
    path = _write(tmp_path, [entry])
    with input_error(field, where=str(tmp_path / "manifest.yaml")) as e:
        read_manifest(path)
    if expected_has is not None:
        assert expected_has in e.value.expected


@pytest.mark.parametrize(
    "text, field", [("", "top level"), ("{name: a}", "top level"), ("[]", "top level"), ("- name: [", "yaml")]
)
def test_a_manifest_that_is_not_a_list_is_named(tmp_path, text, field):
    with input_error(field, where=str(tmp_path / "manifest.yaml")):
        read_manifest(_write(tmp_path, text))


def test_every_bad_entry_is_named_at_once_and_nothing_is_written(tiny_scene, tmp_path):
    s = str(tiny_scene)
    path = _write(
        tmp_path,
        [
            {"name": "ok", "scene": s},
            {"name": "x", "scene": s, "overrides": ["train.seed=-1"]},
            {"name": "ok", "scene": s},
            "not a mapping",
        ],
    )
    with pytest.raises(ManifestError) as err:
        read_manifest(path)
    fields = [e.field for e in err.value.errors]
    assert fields == ["entries[1] (x).overrides: train.seed", "entries[2] (ok).name", "entries[3]"]
    assert "entries[0]" in err.value.errors[1].expected  # the entry that has the name
    assert str(err.value).endswith("(3 problems)")  # the count the user reads under the list
    out = tmp_path / "out"
    assert main(["batch", str(path), "--out", str(out), "--quiet"]) == 2  # the CLI: named, before Ray is asked
    assert not out.exists()


def test_a_run_folder_of_other_settings_is_refused(tiny_scene, tmp_path):
    out = tmp_path / "out"
    path = _write(
        tmp_path,
        [
            {"name": "a", "scene": str(tiny_scene), "overrides": ["train.steps=5"]},
            {"name": "b", "scene": str(tiny_scene)},
        ],
    )
    entries, finished = plan_batch(path, out)
    assert finished == {}
    run_a, run_b = entry_run_dir(out, "a"), entry_run_dir(out, "b")
    for run, e in ((run_a, entries[0]), (run_b, entries[1])):
        run.mkdir(parents=True)
        (run / ENTRY_FILE).write_text(json.dumps(e.settings()))
    (run_b / RESULT_FILE).write_text(json.dumps({"name": "b", "psnr_db": 20.0}))
    _, finished = plan_batch(path, out)  # the same settings: b is finished, a is resumed
    assert finished == {"b": {"name": "b", "psnr_db": 20.0}}
    changed = _write(tmp_path, [{"name": "a", "scene": str(tiny_scene), "overrides": ["train.steps=9"]}], "new.yaml")
    with input_error("entries[0] (a)", where=str(changed)) as e:
        plan_batch(changed, out)
    assert isinstance(e.value, ManifestError) and "overrides" in e.value.got  # what changed


def test_manifest_errors_survive_pickling():
    # a task's error reaches the driver pickled (Ray): its parts, not just its text
    import pickle

    err = pickle.loads(
        pickle.dumps(
            ManifestError(
                [
                    InputError("m.yaml", "entries[0].name", "a name", "3"),
                    InputError("m.yaml", "entries[1]", "a mapping"),
                ]
            )
        )
    )
    assert [(e.where, e.field, e.expected, e.got) for e in err.errors] == [
        ("m.yaml", "entries[0].name", "a name", "3"),
        ("m.yaml", "entries[1]", "a mapping", None),
    ]
    assert str(err).endswith("(2 problems)")
