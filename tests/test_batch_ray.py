"""`fastev batch` on a local Ray instance (2 CPU workers): two tiny scenes, one worker killed with
SIGKILL after its first checkpoint and resumed by Ray's retry; a finished batch started again runs
nothing; a bench suite's runs as Ray tasks."""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import pytest
import yaml

from conftest import TINY_TRAIN

ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'fastev[cluster]')")

from fastev.batch import run_batch  # noqa: E402
from fastev.pipeline import ATTEMPTS_FILE, RESULT_FILE  # noqa: E402
from fastev.progress import read_progress  # noqa: E402
from fastev.runner import RayOptions  # noqa: E402

STEPS, EVERY = 12, 3  # the run that is killed: a checkpoint every EVERY steps, killed after the first


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance with 2 CPU workers for the whole file (its start costs seconds)."""
    if ray.is_initialized():
        ray.shutdown()
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def killed_batch(local_ray, tiny_scene, tmp_path_factory):
    """The 2-entry batch (a scene folder, and the same scene as a source to convert) with entry `a`'s
    worker killed once it has a checkpoint past step 0; (out folder, the killed worker's pid, the
    checkpoint step it had, the summary)."""
    tmp = tmp_path_factory.mktemp("batch")
    overrides = [*TINY_TRAIN, f"train.steps={STEPS}", f"train.checkpoint_every={EVERY}", "train.val_every=0"]
    manifest = tmp / "manifest.yaml"
    manifest.write_text(
        yaml.safe_dump(
            [
                {"name": "a", "scene": str(tiny_scene), "overrides": overrides},
                {"name": "b", "source": str(tiny_scene), "overrides": overrides},
            ]
        )
    )
    out = tmp / "out"
    done: dict = {}

    def batch() -> None:
        try:
            done["summary"] = run_batch(
                manifest, out, RayOptions(max_retries=2, poll_s=0.2), show_progress=False, progress_every_s=0.0
            )
        except BaseException as e:  # re-raised in the test's thread
            done["error"] = e

    thread = threading.Thread(target=batch, daemon=True)
    thread.start()
    run_a, killed = out / "runs" / "a", None
    deadline = time.monotonic() + 300  # a loaded 2-core machine takes minutes to start Ray's workers and train
    while killed is None and thread.is_alive() and time.monotonic() < deadline:
        doc = read_progress(run_a)
        if doc and doc.get("stage") == "train" and (doc.get("checkpoint_step") or 0) >= EVERY:
            assert doc["step"] < STEPS, "the run ended before it could be killed"
            os.kill(doc["pid"], signal.SIGKILL)
            killed = (doc["pid"], doc["checkpoint_step"])
        time.sleep(0.01)
    thread.join(timeout=300)
    if "error" in done:
        raise done["error"]
    assert killed is not None, "entry a never reached a checkpoint past step 0 while the test watched"
    assert not thread.is_alive(), "the batch did not finish"
    return out, killed[0], killed[1], done["summary"], manifest


def _attempts(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / ATTEMPTS_FILE).read_text().splitlines()]


def test_killed_worker_is_retried_and_resumes_from_its_checkpoint(killed_batch):
    out, pid, checkpoint, summary, _ = killed_batch
    rows = {r["name"]: r for r in summary["rows"]}
    assert summary["counts"] == {"done": 2, "failed": 0, "queued": 0}
    assert set(rows) == {"a", "b"} and all(r["status"] == "done" for r in rows.values())
    for r in rows.values():
        assert r["steps"] == STEPS and math.isfinite(r["psnr_db"]) and 0 < r["ssim"] <= 1
        assert r["depth_abs_rel"] is not None and r["train_time_s"] > 0 and r["device"] == "cpu"
    # a was run twice: the second attempt, another process, found the killed one's checkpoint
    first, second = _attempts(out / "runs" / "a")
    assert first["pid"] == pid and second["pid"] != pid
    assert first["checkpoint_step"] is None and second["checkpoint_step"] >= checkpoint >= EVERY
    assert rows["a"]["resumed_from_step"] == second["checkpoint_step"]
    # the trainer's log: the killed attempt's steps from 1, then the resumed one's from the checkpoint on
    log = [json.loads(line) for line in (out / "runs" / "a" / "log.jsonl").read_text().splitlines()]
    killed_steps, resumed_steps = (
        [r["step"] for r in part if "step" in r]
        for part in (log[: second["log_records"]], log[second["log_records"] :])
    )
    assert killed_steps == list(range(1, len(killed_steps) + 1)) and len(killed_steps) >= checkpoint
    assert resumed_steps == list(range(second["checkpoint_step"] + 1, STEPS + 1))
    assert len(_attempts(out / "runs" / "b")) == 1 and rows["b"]["resumed_from_step"] is None
    # b's source was converted into the batch's scenes folder; the table holds both rows
    assert (out / "scenes" / "b" / "scene.yaml").is_file() and rows["b"]["scene"] == str(out / "scenes" / "b")
    table = (out / "summary.md").read_text().splitlines()
    assert len(table) == 6 and table[2].startswith("| a |") and table[3].startswith("| b |")
    # the batch's wall clock covers both runs, the killed attempt and its retry among them
    assert summary["wall_s"] >= max(r["train_time_s"] for r in rows.values())
    assert table[5] == f"This batch ran 2 of 2 entries in {summary['wall_s']:.1f} s."
    assert f"{rows['a']['psnr_db']:.2f}" in table[2] and "| done |" in table[2]
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))


def test_finished_batch_started_again_runs_nothing(killed_batch):
    out, _, _, summary, manifest = killed_batch
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*") if p.is_file()}
    again = run_batch(manifest, out, RayOptions(max_retries=0), show_progress=False)
    after = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*") if p.is_file()}
    assert after == before  # no run folder file written, none added
    rows = {r["name"]: r for r in again["rows"]}
    assert all(r["status"] == "done" and r["this_batch"] is False for r in rows.values())
    assert {k: rows["a"][k] for k in ("psnr_db", "steps")} == {k: summary["rows"][0][k] for k in ("psnr_db", "steps")}
    assert "done (earlier batch)" in (out / "summary.md").read_text()
    assert "This batch ran 0 of 2 entries in" in (out / "summary.md").read_text()
    assert json.loads((out / "runs" / "a" / RESULT_FILE).read_text())["psnr_db"] == rows["a"]["psnr_db"]


def test_bench_suite_runs_as_ray_tasks(local_ray, tiny_scene, tmp_path):
    from fastev.bench import DONE_FILE, run_suite

    extra = [o for o in TINY_TRAIN if not o.startswith(("train.steps", "train.val_every"))]
    report = run_suite(
        "windows",
        tiny_scene,
        tmp_path,
        quick=True,
        progress=False,
        ray=RayOptions(max_retries=0),
        extra=["bench.window_sizes=[3]", "bench.steps=3", "bench.curve_every=3", *extra],
    )
    res = json.loads((tmp_path / "windows.json").read_text())
    assert list(res["runs"]) == ["priors, max window 3", "event only, max window 3"]  # the specs' order
    assert all(r["steps"] == 3 and math.isfinite(r["psnr_db"]) and r["curve"] for r in res["runs"].values())
    assert sorted(d["run_dir"] for d in json.loads((tmp_path / DONE_FILE).read_text())) == [
        "windows_event_3",
        "windows_prior_3",
    ]
    assert "| priors, max window 3 |" in report.read_text()


def test_a_failing_entry_is_named_in_its_row(local_ray, tiny_scene, tmp_path):
    # a folder that looks like a scene to the manifest check, but without its events file: the task
    # fails once (an error of the input is not retried) and its row names the file
    broken = tmp_path / "broken"
    broken.mkdir()
    meta = yaml.safe_load((tiny_scene / "scene.yaml").read_text())
    (broken / "scene.yaml").write_text(yaml.safe_dump(meta))
    manifest = tmp_path / "m.yaml"
    manifest.write_text(yaml.safe_dump([{"name": "bad", "scene": str(broken), "overrides": list(TINY_TRAIN)}]))
    summary = run_batch(manifest, tmp_path / "out", RayOptions(max_retries=3, poll_s=0.1), show_progress=False)
    (row,) = summary["rows"]
    assert summary["counts"] == {"done": 0, "failed": 1, "queued": 0}
    assert row["status"] == "failed" and row["error"].startswith("InputError: ")
    assert str(broken) in row["error"] and "events" in row["error"]
    attempts = (tmp_path / "out" / "runs" / "bad" / ATTEMPTS_FILE).read_text().splitlines()
    assert len(attempts) == 1  # an error of the input is not retried
    assert (
        "| bad |" in (tmp_path / "out" / "summary.md").read_text()
        and "failed: InputError" in (tmp_path / "out" / "summary.md").read_text()
    )
