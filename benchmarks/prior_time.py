#!/usr/bin/env python3
"""The motion prior's time by stage: the anchors' fit, the windows' derivation, the cache write.

    python benchmarks/prior_time.py SCENE [--device auto] [--repeat N] [--count] [--cache] [--cache-dir DIR]
        [KEY=VALUE ...]

Computes the prior of SCENE's training windows as ``fastev priors SCENE --images 0`` does (the scene's
own cache is neither read nor written: the prior goes to ``--cache-dir``, a temporary folder by
default), ``--repeat`` times, and prints a Markdown table of each stage's seconds per run: "anchors
fit" (contrast maximisation of the anchor windows, ``priors.anchor_frames`` > 0), "windows derive"
(each training window's motion from the anchors, its refit where the anchors blur it, its IWE, density
and flow), "cache write" and the total. The first run includes the kernels' compilation or loading
from Warp's cache. KEY=VALUE entries override the config (``priors.batch_windows=256``).

``--count`` adds, per stage, the kernel launches (``fastev_kernels.testing.count_launches``) and the
host synchronisations the stage would make on a GPU, counted on the torch calls that need one:
values read on the host (``.item()``, ``bool()``, ``int()``, ``float()``, ``.tolist()``), copies to
the host (``.cpu()``, ``.numpy()``), shapes that depend on values (a boolean mask's indexing,
``nonzero``, ``repeat_interleave`` without ``output_size``, ``unique``) and copies to the device
(``.to(device)``, ``torch.as_tensor(..., device=...)``); counted on any device, so a CPU run counts
what a GPU would pay. On the CPU ``--count`` takes the GPU's path: one torch thread (a CPU launch split
over threads reads window bounds on the host, which a GPU launch does not), a GPU's chunks of windows
(``prior._CHUNK_PIXELS``) and the groups of a chunk in one fit (``prior._one_fit_call``). Counting slows
the run: its times are not the prior's.

``--cache`` times the cache instead: the prior is computed once (or found in ``--cache-dir``), then
``--repeat`` times written ("cache write") and loaded as a warm ``fastev train`` loads it: "read" the file,
"checks" of its content, "flow" derived from its parameters on the device, "to device" what the trainer's
data then moves there, and "load total" (all of the load).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from fastev.config import Config, load_settings
from fastev.priors import prior as prior_mod
from fastev.priors.epipolar import scene_motion
from fastev.priors.scene_prior import scene_windows
from fastev.scene import Scene
from fastev_kernels import testing

STAGES = ("anchors fit", "windows derive", "cache write")
LOAD_STAGES = ("read", "checks", "flow", "to device")
_LOAD_PARTS = {"_read_cache": "read", "_cache_problem": "checks", "_cached_flow": "flow"}


class Stages:
    """Seconds, launches and syncs per stage of one prior (the stage functions wrapped while it runs)."""

    def __init__(self, device: str, count: bool):
        self.device, self.count = device, count
        self.seconds: dict[str, float] = collections.defaultdict(float)
        self.launches: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.syncs: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)

    def _sync(self) -> None:
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()

    @contextlib.contextmanager
    def stage(self, name: str):
        self._sync()
        with contextlib.ExitStack() as stack:
            launches = stack.enter_context(testing.count_launches()) if self.count else None
            counter = stack.enter_context(testing.count_host_syncs()) if self.count else None
            start = time.perf_counter()
            yield
            self._sync()
            self.seconds[name] += time.perf_counter() - start
        if self.count:
            self.launches[name].update(launches)
            self.syncs[name].update(counter)

    def wrap(self, name: str, fn):
        def run(*args, **kwargs):
            with self.stage(name):
                return fn(*args, **kwargs)

        return run


def one_prior(scene_dir: Path, cfg: Config, device: str, cache_dir: Path, count: bool) -> Stages:
    """Compute the prior once, timing its stages ("windows derive": the total less the others)."""
    scene = Scene.load(scene_dir, load_gt=False)
    windows = scene_windows(scene, cfg.train.window)
    motion = scene_motion(scene)
    st = Stages(device, count)
    originals = prior_mod._fit_anchors, prior_mod._save
    prior_mod._fit_anchors, prior_mod._save = st.wrap("anchors fit", originals[0]), st.wrap("cache write", originals[1])
    try:
        for old in cache_dir.glob("priors/motion_*.npz"):
            old.unlink()
        with st.stage("total"):
            prior_mod.load_or_compute_prior(cache_dir, scene.events, windows, cfg.priors, device, False, motion)
    finally:
        prior_mod._fit_anchors, prior_mod._save = originals
    st.seconds["windows derive"] = st.seconds["total"] - st.seconds["anchors fit"] - st.seconds["cache write"]
    if count:
        st.launches["windows derive"] = st.launches["total"] - st.launches["anchors fit"] - st.launches["cache write"]
        st.syncs["windows derive"] = st.syncs["total"] - st.syncs["anchors fit"] - st.syncs["cache write"]
    return st


def cache_runs(scene_dir: Path, cfg: Config, device: str, cache_dir: Path, repeat: int) -> list[Stages]:
    """The prior computed once into ``cache_dir`` (unless its cache is there), then ``repeat`` times: its cache
    written, then loaded (its parts timed), as ``fastev train`` loads it."""
    scene = Scene.load(scene_dir, load_gt=False)
    windows = scene_windows(scene, cfg.train.window)
    motion = scene_motion(scene)
    args = (cache_dir, scene.events, windows, cfg.priors, device, False, motion)
    prior = prior_mod.load_or_compute_prior(*args)
    meta = prior_mod._cache_meta(scene.events, windows, cfg.priors, motion)
    path = cache_dir / "priors" / f"motion_{prior_mod.prior_cache_key(scene.events, windows, cfg.priors, motion)}.npz"
    runs = []
    originals = {name: getattr(prior_mod, name) for name in (*_LOAD_PARTS, "compute_motion_prior")}
    try:
        for _ in range(repeat):
            st = Stages(device, False)
            with st.stage("cache write"):
                prior_mod._save(path, prior, meta)
            for name, stage in _LOAD_PARTS.items():
                setattr(prior_mod, name, st.wrap(stage, originals[name]))
            prior_mod.compute_motion_prior = None  # a load that misses fails here instead of computing
            with st.stage("load total"):
                loaded = prior_mod.load_or_compute_prior(*args)
                with st.stage("to device"):  # what fastev.train.data.build_training_data does with it
                    loaded.device_flow.to(device), torch.from_numpy(loaded.valid).to(device)
            for name, fn in originals.items():
                setattr(prior_mod, name, fn)
            runs.append(st)
    finally:
        for name, fn in originals.items():
            setattr(prior_mod, name, fn)
    print(f"cache file {path}: {path.stat().st_size / 1e6:.1f} MB")
    return runs


def print_table(runs: list[Stages], names: tuple[str, ...]) -> None:
    header = "| stage | " + " | ".join(f"run {i + 1} (s)" for i in range(len(runs))) + " | median (s) |"
    print(header + "\n|---|" + "---|" * (len(runs) + 1))
    for name in names:
        secs = [r.seconds[name] for r in runs]
        print(f"| {name} | " + " | ".join(f"{s:.2f}" for s in secs) + f" | {statistics.median(secs):.2f} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene", type=Path)
    p.add_argument("--device", default="auto")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--count", action="store_true", help="count kernel launches and host syncs per stage")
    p.add_argument("--cache", action="store_true", help="time the cache's write and load instead")
    p.add_argument("--cache-dir", type=Path, default=None, help="folder for the prior's cache (default: temporary)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    a = p.parse_args(argv)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if a.device == "auto" else a.device
    if a.count and device == "cpu":
        torch.set_num_threads(1)
        if hasattr(prior_mod, "_CHUNK_PIXELS"):  # absent from the prior before the batched fit (a baseline)
            prior_mod._one_fit_call = lambda dev: True
            prior_mod._CHUNK_PIXELS["cpu"] = prior_mod._CHUNK_PIXELS["cuda"]
    cfg = load_settings(overrides=a.overrides)
    with tempfile.TemporaryDirectory() as tmp:
        cache_dir = a.cache_dir or Path(tmp)
        if a.cache:
            runs = cache_runs(a.scene, cfg, device, cache_dir, a.repeat)
        else:
            runs = [one_prior(a.scene, cfg, device, cache_dir, a.count) for _ in range(a.repeat)]
    print(f"scene {a.scene}, device {device}, torch threads {torch.get_num_threads()}")
    print_table(runs, ("cache write", *LOAD_STAGES, "load total") if a.cache else (*STAGES, "total"))
    if a.count:
        last = runs[-1]
        print("\n| stage | kernel launches | host syncs | syncs by kind |\n|---|---|---|---|")
        for name in (*STAGES, "total"):
            kinds = ", ".join(f"{k} {v}" for k, v in sorted(last.syncs[name].items()))
            print(f"| {name} | {sum(last.launches[name].values())} | {sum(last.syncs[name].values())} | {kinds} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
