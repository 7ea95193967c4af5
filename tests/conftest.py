"""Shared fixtures: a tiny simulated built-in scene (no files needed), and the folder of test recordings."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# the tests use tiny tensors, where torch's intra-op threads only spin (measured up to 18x slower
# with 2 threads on the 2-core CI machine); Taichi keeps its own thread pool
torch.set_num_threads(1)

#: public meshes, textures and real recordings for the tests that need them (meshes/, textures/, events/,
#: real/): the folder FASTEV_TEST_DATA names, else shared/data beside the checkout; those tests skip without
SHARED_DATA = Path(os.environ.get("FASTEV_TEST_DATA") or Path(__file__).resolve().parents[1].parent / "shared" / "data")
NO_DATA = "absent: set FASTEV_TEST_DATA to the folder of test recordings (meshes/, events/, real/)"

TINY_SIM = ["width=32", "height=24", "views=30", "builtin.segments=16", "gt.every=10"]

# small, fast training settings for CPU tests (all losses stay on)
TINY_TRAIN = [
    "train.steps=2",
    "train.device=cpu",
    "train.progress=false",
    "train.val_every=2",
    "train.val_views=1",
    "train.log_every=1",
    "train.checkpoint_every=2",
    "train.window.max_frames=5",
    "train.window.windows_per_step=2",
    "train.sampling.rays_per_step=128",
    "train.sampling.adaptive_rays=false",
    "train.hashgrid.log2_table_size=12",
    "train.hashgrid.n_levels=4",
    "train.hashgrid.finest_resolution=64",
    "train.hashgrid.grid_resolution=16",
    "train.hashgrid.grid_warmup_steps=1",
    "train.hashgrid.grid_update_every=1",
    "train.hashgrid.step_size=0.05",
    "train.mlp.width=16",
    "train.mlp.depth=3",
    "train.mlp.skip=2",
    "train.mlp.coarse_samples=8",
    "train.mlp.fine_samples=8",
    "priors.iterations=5",
    "eval.max_views=1",
    "render.views=2",
    "render.video=false",
]


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """A 32 x 24 built-in scene with 30 views and 3 ground-truth views."""
    from fastev.config import load_config
    from fastev.sim.simulate import simulate

    out = tmp_path_factory.mktemp("scenes") / "tiny"
    cfg = load_config([], [f"simulate.{o}" for o in TINY_SIM])
    simulate(cfg["simulate"], out, progress=False)
    return out
