"""The command line: priors, train (--arch, overrides anywhere), eval, render, and error exits."""

import json

from conftest import TINY_TRAIN
from fastev.cli import main


def _no_nan(name):
    raise AssertionError(f"{name} in JSON output")


def test_priors_summary_of_a_prior_without_valid_windows_is_strict_json(tiny_scene, capsys):
    """No window has enough events: the gains are "not measured", printed as null, never NaN."""
    assert (
        main(
            [
                "priors",
                str(tiny_scene),
                "--quiet",
                "--images",
                "0",
                "priors.iterations=3",
                "priors.min_events=100000000",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out, parse_constant=_no_nan)
    assert out["valid"] == 0 and out["median_gain"] is None


def test_bad_option_values_exit_2_naming_the_option(tiny_scene, tmp_path, capsys):
    import pytest

    with pytest.raises(SystemExit) as e:
        main(["priors", str(tiny_scene), "--images", "-1"])
    assert e.value.code == 2 and "argument --images: expected an integer >= 0, got -1" in capsys.readouterr().err
    assert main(["inspect", str(tiny_scene), "--image", str(tmp_path / "events.jpgx")]) == 2
    assert "field file name: expected an image file name OpenCV can write" in capsys.readouterr().err
    for steps in ("-1", "0", "1.5"):  # the demo checks before it simulates anything
        with pytest.raises(SystemExit):
            main(["demo", "--out", str(tmp_path / "demo"), "--steps", steps])
        assert "argument --steps: expected an integer >= 1" in capsys.readouterr().err
    (tmp_path / "events.png").mkdir()  # a folder in the way
    assert main(["inspect", str(tiny_scene), "--image", str(tmp_path / "events.png")]) == 2
    assert "a folder of that name is in the way" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["events.png"]  # nothing left behind


def test_priors_train_eval_render_commands(tiny_scene, tmp_path, capsys):
    assert main(["priors", str(tiny_scene), "--quiet", "--images", "1", "priors.iterations=3"]) == 0
    out = json.loads(capsys.readouterr().out, parse_constant=_no_nan)  # strict JSON: no NaN
    assert out["windows"] > 0 and out["images"]
    run = tmp_path / "run"
    assert main(["train", str(tiny_scene), *TINY_TRAIN, "--out", str(run), "--arch", "mlp", "train.progress=true"]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["arch"] == "mlp" and summary["steps"] == 2
    # progress in a log: plain lines, the last with the step count, the losses and the ray rate
    last = [ln for ln in err.splitlines() if ln.startswith("train: ")][-1]
    assert last.startswith("train: 2/2 step [") and "loss " in last and "event " in last and "k rays/s" in last
    assert "\r" not in err
    assert main(["eval", str(run), "eval.max_views=1"]) == 0
    out, err = capsys.readouterr()
    assert "psnr_db" in out and [ln for ln in err.splitlines() if ln.startswith("eval: ")][-1].startswith(
        "eval: 1/1 view"
    )
    assert main(["render", str(run), "--quiet", "render.views=2", "render.video=false"]) == 0
    assert len(list((run / "render").glob("frame_*.png"))) == 2


def test_bad_input_exits_2_with_a_message(tmp_path, capsys):
    assert main(["train", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "scene.yaml" in err and "error" in err
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "r"), "train.no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err


def test_tools_report_bad_input_in_one_line(tmp_path):
    """The scripts under tools/ end as the fastev command does on bad input: one line naming the
    file and field, status 2, no traceback."""
    import subprocess
    import sys
    from pathlib import Path

    tool = Path(__file__).resolve().parents[1] / "tools" / "validate_prior.py"
    res = subprocess.run(
        [sys.executable, str(tool), str(tmp_path / "missing")], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("validate_prior.py:")]
    assert len(lines) == 1 and "missing: field scene.yaml: expected a fastev scene folder" in lines[0]
    assert "Traceback" not in res.stderr
