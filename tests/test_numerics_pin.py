"""A short seeded run's final losses and weights, pinned: a refactor of the trainer must not change them."""

from __future__ import annotations

import pytest
import torch

from conftest import TINY_TRAIN
from fastev.config import load_config
from fastev.train.trainer import Trainer

RUNS = {
    "hashgrid": ["train.arch=hashgrid", "train.hashgrid.grid_reopen_opacity=0.5", "train.event.pixel_thresholds=true"],
    "mlp": ["train.arch=mlp", "train.losses.ldist.weight=0.0001", "train.event.learn_threshold=true"],
}


def _checksum(state: dict) -> float:
    """A weighted sum of every floating entry of a state dict (float64; position-weighted, so a swap shows)."""
    total = 0.0
    for k in sorted(state):
        t = state[k]
        if isinstance(t, torch.Tensor) and t.is_floating_point():
            w = torch.linspace(1.0, 2.0, t.numel(), dtype=torch.float64)
            total += float((t.detach().double().flatten() * w).sum())
    return total


@pytest.mark.parametrize("name", sorted(RUNS))
def test_three_seeded_steps_give_the_pinned_losses_and_weights(tiny_scene, tmp_path, name):
    cfg = load_config([], [*TINY_TRAIN, "train.steps=3", "train.val_every=0", *RUNS[name]])
    trainer = Trainer(tiny_scene, cfg, tmp_path / name)
    trainer.run()
    got = {"total": trainer.last_scalars["total"], "weights": _checksum(trainer.model.state_dict())}
    assert got == pytest.approx(PINNED[name], rel=1e-5)


PINNED = {
    "hashgrid": {"total": 0.23941269516944885, "weights": 103.0377273361554},
    "mlp": {"total": 0.5037281513214111, "weights": 18.07679499953864},
}


def test_the_prior_cache_key_of_the_default_settings_is_pinned():
    # a change of the key recomputes every user's cached priors: only with a bump of prior._FORMAT
    import numpy as np

    from fastev.priors.prior import _FORMAT, prior_cache_key, settings_from_config
    from fastev.priors.windows import make_windows
    from fastev.scene.events import EventStream

    ev = EventStream.from_arrays([1, 2, 3], [0, 1, 2], [0.1, 0.5, 0.7], [1, -1, 1], width=4, height=3)
    windows = make_windows(np.array([0.0, 0.5, 1.0]), 2)
    keys = [prior_cache_key(ev, windows, settings_from_config(c)) for c in ({}, {"model": "homography", "lr": 0.25})]
    assert _FORMAT in PINNED_KEYS, f"cache format {_FORMAT} has no pinned keys yet: add them with the format's bump"
    assert keys == PINNED_KEYS[_FORMAT]


PINNED_KEYS = {7: ["fbc557e1ae6941a8", "4bbade55e7268a39"]}  # by prior._FORMAT (7: the uncompressed cache)
