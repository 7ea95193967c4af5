"""tools/suite_curves.py: a suite's learning curves redrawn from its JSON."""

from __future__ import annotations

import json

import cv2
import numpy as np

from tool_loader import load_tool


def _curve(psnrs):
    return [{"step": 100 * (i + 1), "time_s": 2.0 * (i + 1), "psnr_db": v} for i, v in enumerate(psnrs)]


def test_redraws_the_curves_of_a_suite_json(tmp_path):
    suite = {
        "bench": {"steps": 300},
        "runs": {
            "full (density patches)": {"curve": _curve([18.0, 21.0, 24.0])},
            "event loss only": {"curve": _curve([18.5, 19.0, 19.2])},
        },
    }
    (tmp_path / "ablation.json").write_text(json.dumps(suite))
    out = tmp_path / "curves.png"
    assert load_tool("suite_curves").main([str(tmp_path / "ablation.json"), str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (400, 640, 3)
    inside = img[40:-50, 70:-20]
    # two series in two colours (matplotlib's first two, BGR), both drawn inside the axes
    for colour in ((180, 119, 31), (14, 127, 255)):
        assert (np.abs(inside.astype(int) - colour).sum(axis=2) < 60).sum() > 20


def test_a_runs_done_list_is_read_too(tmp_path):
    done = [
        {"run_dir": "ablation_0", "steps": 600, "curve": _curve([18.0, 20.0])},
        {"run_dir": "ablation_1", "steps": 600, "curve": _curve([17.0, 22.0])},
    ]
    (tmp_path / "runs_done.json").write_text(json.dumps(done))
    out = tmp_path / "c.png"
    assert load_tool("suite_curves").main([str(tmp_path / "runs_done.json"), str(out)]) == 0
    assert out.is_file()


def test_a_file_without_curves_is_refused_by_name(tmp_path, capsys):
    (tmp_path / "x.json").write_text(json.dumps({"runs": {"full": {"psnr_db": 20.0}}}))
    out = tmp_path / "c.png"
    assert load_tool("suite_curves").main([str(tmp_path / "x.json"), str(out)]) == 2
    err = capsys.readouterr().err
    assert "x.json" in err and "runs.*.curve" in err and "['full']" in err
    assert not out.exists()  # nothing written
