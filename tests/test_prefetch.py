"""The next step's pixels drawn on a worker thread (``fastev.train.prefetch``): the same training bit for bit."""

from __future__ import annotations

import threading
import time

import pytest
import torch

from conftest import TINY_TRAIN
from fastev.config import load_config
from fastev.train.prefetch import BatchPrefetcher
from fastev.train.trainer import Trainer


def _train(scene, folder, prefetch: bool, steps: int = 4):
    """(trainer after ``steps`` steps, the name of the thread that drew each step's batch, by step)."""
    over = [*TINY_TRAIN, f"train.steps={steps}", "train.val_every=0", f"train.sampling.prefetch={prefetch}"]
    cfg = load_config([], over)
    trainer = Trainer(scene, cfg, folder)
    drawn_by: dict[int, str] = {}
    draw = trainer._draw_batch

    def watched(step, n_pixels):
        drawn_by[step] = threading.current_thread().name
        return draw(step, n_pixels)

    trainer._draw_batch = watched
    trainer.prefetch._draw = watched
    trainer.run()
    return trainer, drawn_by


def test_prefetched_batches_train_the_same_weights_bit_for_bit(tiny_scene, tmp_path):
    ahead, ahead_threads = _train(tiny_scene, tmp_path / "ahead", prefetch=True)
    inline, inline_threads = _train(tiny_scene, tmp_path / "inline", prefetch=False)
    # the worker drew every step but the first (nothing prepared it), plus the one after the last
    assert ahead_threads[0] == threading.main_thread().name
    assert all(ahead_threads[s].startswith("fastev-sampler") for s in range(1, 5))
    assert set(inline_threads.values()) == {threading.main_thread().name} and sorted(inline_threads) == [0, 1, 2, 3]
    assert ahead.rays.rays_per_step == inline.rays.rays_per_step  # the adapted ray count followed the same steps
    a, b = ahead.model.state_dict(), inline.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert ahead.last_scalars == inline.last_scalars


def _fake_draws():
    calls: list[tuple[int, int, str]] = []
    active = {"now": 0, "most": 0}

    def draw(step, n):
        active["now"] += 1
        active["most"] = max(active["most"], active["now"])
        time.sleep(0.01)
        calls.append((step, n, threading.current_thread().name))
        active["now"] -= 1
        return ("batch", step, n)

    return draw, calls, active


def test_a_prepared_batch_is_returned_and_anything_else_is_drawn_in_the_callers_thread():
    draw, calls, active = _fake_draws()
    pre = BatchPrefetcher(draw, enabled=True)
    pre.prepare(1, 64)
    assert pre.batch(1, 64) == ("batch", 1, 64)
    assert calls[-1][2].startswith("fastev-sampler")
    pre.prepare(2, 64)
    assert pre.batch(2, 128) == ("batch", 2, 128)  # another pixel count: the draw ahead is dropped
    assert calls[-1][2] == threading.current_thread().name
    pre.prepare(3, 64)
    assert pre.batch(1, 64) == ("batch", 1, 64)  # a rollback's step
    pre.prepare(4, 64)
    pre.prepare(5, 64)  # a second prepare waits for the first: never two draws at once
    assert pre.batch(5, 64) == ("batch", 5, 64)
    assert active["most"] == 1
    pre.prepare(6, 64)
    pre.drop()
    assert pre.batch(6, 64) == ("batch", 6, 64) and calls[-1][2] == threading.current_thread().name


def test_without_the_worker_every_batch_is_drawn_when_asked():
    draw, calls, _ = _fake_draws()
    pre = BatchPrefetcher(draw, enabled=False)
    pre.prepare(1, 8)
    assert calls == [] and not pre.enabled
    assert pre.batch(1, 8) == ("batch", 1, 8) and len(calls) == 1


def test_a_draw_that_fails_on_the_worker_raises_in_the_step_that_takes_it():
    def draw(step, n):
        raise ValueError(f"bad draw {step}")

    pre = BatchPrefetcher(draw, enabled=True)
    pre.prepare(7, 8)
    with pytest.raises(ValueError, match="bad draw 7"):
        pre.batch(7, 8)
