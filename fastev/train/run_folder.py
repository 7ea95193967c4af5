"""A run folder's config (``RUN/config.yaml``): read and checked as the train command checks its own,
and the output folders of the commands that read a run.

``config.yaml`` holds ``scene`` (the scene folder the run trained on) and ``config`` (the full merged
config); eval, render and ``train --resume`` read it, and refuse (an InputError naming the file) one
that is not valid YAML, lacks an entry, or holds a setting out of its range.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from ..config import check_ranges, load_defaults, merge
from ..errors import InputError
from ..sphere import scene_sphere
from .scalar_log import tensorboard_writer_class

__all__ = ["check_output_folder", "check_train_config", "read_run_config", "same_path", "TRAIN_RANGES"]

# The numeric train settings a run cannot start without (config.check_ranges: key, lowest value, whether
# it is allowed, whether null is): a step count of 0, a zero learning rate or a negative weight would
# train nothing (or write untrained weights) instead of failing. (The table holds lower bounds only; a
# setting with an upper bound too, such as event.background, is checked in check_train_config.)
TRAIN_RANGES = (
    ("steps", 1, True, False),
    ("time_budget_s", 0, False, True),
    ("seed", 0, True, False),
    ("window.max_frames", 1, True, False),
    ("window.min_frames", 1, True, False),
    ("window.windows_per_step", 1, True, False),
    ("window.events_only_fps", 0, False, False),
    ("sampling.rays_per_step", 1, True, False),
    ("sampling.target_samples", 1, True, False),
    ("sampling.max_rays_per_step", 1, True, False),
    ("sampling.max_samples_per_step", 1, True, True),
    ("sampling.patch_size", 2, True, False),
    ("sampling.linear_offset", 0, True, False),
    ("losses.event.weight", 0, True, False),
    ("losses.grad.weight", 0, True, False),
    ("losses.geo.weight", 0, True, False),
    ("losses.geo.opacity_warmup_steps", 0, True, False),
    ("losses.ldist.weight", 0, True, False),
    ("hashgrid.lr", 0, False, False),
    ("mlp.lr", 0, False, False),
    ("hashgrid.step_size", 0, False, False),
    ("hashgrid.max_samples_per_ray", 1, True, False),
    ("hashgrid.render_max_samples", 1, True, False),
    ("hashgrid.render_min_transmittance", 0, True, False),
    ("mlp.coarse_samples", 1, True, False),
    ("mlp.fine_samples", 0, True, False),
    ("log_every", 1, True, False),
    ("value_checks_every", 1, True, False),
    ("val_every", 0, True, False),
    ("min_camera_travel", 0, True, False),
    ("val_views", 0, True, False),
    ("checkpoint_every", 1, True, False),
    ("keep_checkpoints", 1, True, False),
    ("divergence.max_loss", 0, False, False),
    ("divergence.max_rollbacks", 0, True, False),
    ("divergence.lr_decay_on_rollback", 0, False, False),
    # log(C), log(I^gamma + eps): null takes the scene's value (checked where the scene is read)
    ("event.contrast_threshold", 0, False, True),
    ("event.log_eps", 0, False, True),
    ("event.gamma", 0, False, True),
    ("event.pixel_threshold_lr", 0, False, False),
    ("event.pixel_threshold_reg", 0, True, False),
    ("event.pixel_threshold_after", 0, True, False),
    ("event.pixel_threshold_local_px", 1, True, True),
    ("event.refractory_slack", 1, True, False),
)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_train_config(tcfg: dict, where: str | Path = "config") -> None:
    """The checks ``fastev train`` applies to the ``train`` settings before it writes anything (ranges,
    settings that must agree, choices); an InputError naming ``where`` (the config's origin, or the
    run's config.yaml) and the setting."""
    try:
        tensorboard_writer_class(tcfg.get("tensorboard", "auto"))  # a bad setting fails here, not at step 50
        check_ranges(tcfg, "train", TRAIN_RANGES)
    except InputError as e:
        if str(where) == "config":  # the train command's own config: the message as it was
            raise
        field = e.field if e.field.startswith("train.") else f"train.{e.field}"
        raise InputError(where, field, e.expected, e.got) from None
    if not isinstance(tcfg["value_checks_every"], int):  # a step count (check_ranges took it as a number)
        raise InputError(
            where,
            "train.value_checks_every",
            "a whole number of steps >= 1 (1: check every step)",
            repr(tcfg["value_checks_every"]),
        )
    local = tcfg["event"]["pixel_threshold_local_px"]
    if local is not None and not isinstance(local, int):
        raise InputError(
            where, "train.event.pixel_threshold_local_px", "null or a whole number of pixels >= 1", repr(local)
        )
    reopen = tcfg["hashgrid"]["grid_reopen_opacity"]
    if reopen is not None and not (_number(reopen) and 0 < reopen <= 1):
        raise InputError(where, "train.hashgrid.grid_reopen_opacity", "null or an opacity in (0, 1]", repr(reopen))
    t_min = tcfg["hashgrid"]["render_min_transmittance"]
    if not t_min < 1:  # a number >= 0 (TRAIN_RANGES)
        raise InputError(where, "train.hashgrid.render_min_transmittance", "a transmittance in [0, 1)", repr(t_min))
    bg = tcfg["event"]["background"]
    if not _number(bg) or not 0 <= bg <= 1:
        raise InputError(
            where,
            "train.event.background",
            "a grey level in [0, 1] (the constant intensity behind the object; EventNeRF's 159/255 = 0.6235)",
            repr(bg),
        )
    w = tcfg["window"]
    if w["min_frames"] > w["max_frames"]:
        raise InputError(
            where,
            "train.window.min_frames",
            f"at most train.window.max_frames ({w['max_frames']})",
            repr(w["min_frames"]),
        )
    s, L = tcfg["sampling"], tcfg["losses"]
    if s["strategy"] == "eventnerf_pixels" and L["grad"]["weight"] > 0:
        raise InputError(
            where,
            "train.losses.grad.weight",
            "0 with sampling.strategy eventnerf_pixels (the gradient loss needs patches: use a patch strategy)",
            str(L["grad"]["weight"]),
        )
    cap = L["grad"]["max_flow_px"]
    if cap is not None and (not _number(cap) or not cap > 0):
        raise InputError(where, "train.losses.grad.max_flow_px", "null or a number of pixels > 0", repr(cap))
    if L["geo"]["flow"] not in ("derotated", "magnitude"):
        raise InputError(where, "train.losses.geo.flow", "derotated or magnitude", repr(L["geo"]["flow"]))
    tau = tcfg["event"]["refractory_s"]
    if tau is not None and tau != "scene" and (not _number(tau) or not tau > 0):
        raise InputError(
            where,
            "train.event.refractory_s",
            "null, scene, or the sensor's refractory period in seconds (> 0)",
            repr(tau),
        )
    _check_eventnerf_choices(tcfg, where)
    low = L["grad"]["min_flow_px"]
    if not _number(low) or not low >= 0 or (cap is not None and low >= cap):
        raise InputError(
            where,
            "train.losses.grad.min_flow_px",
            "a number of pixels >= 0" + (f" and below max_flow_px ({cap})" if cap is not None else ""),
            repr(low),
        )


def _check_eventnerf_choices(tcfg: dict, where: str | Path) -> None:
    """The settings that choose between fastev's and EventNeRF's ways of training the MLP baseline."""
    m, w = tcfg["mlp"], tcfg["window"]
    for key, value, choices in (
        ("mlp.ray_bounds", m["ray_bounds"], ("box", "sphere")),
        ("mlp.frame", m["frame"], ("world", "sphere")),
        ("window.end_frames", w["end_frames"], ("all", "after_max")),
    ):
        if value not in choices:
            raise InputError(where, f"train.{key}", " or ".join(choices), repr(value))
    if m["sphere"] is not None:  # its shape here; whether it holds the cameras where the scene is read
        scene_sphere((0, 0, 0, 1, 1, 1), [], m["sphere"], str(where))
    if m["ray_bounds"] == "sphere" and m["coarse_samples"] < 2:
        raise InputError(
            where,
            "train.mlp.coarse_samples",
            "at least 2 with ray_bounds sphere (EventNeRF's points run from near to far)",
            repr(m["coarse_samples"]),
        )
    weight = tcfg["losses"]["ldist"]["weight"]
    if weight > 0 and tcfg["arch"] != "mlp":
        raise InputError(
            where,
            "train.losses.ldist.weight",
            "0 with train.arch hashgrid (the distortion loss is the MLP baseline's, EventNeRF's)",
            repr(weight),
        )


def read_run_config(run_dir: str | Path, check: bool = True) -> tuple[str, dict]:
    """(scene path, full config) of a run folder's ``config.yaml``, the config merged over today's defaults
    (a run made before a setting existed gets that setting's default: what it ran with). ``check``: also
    the train command's checks of the ``train`` settings. Every problem is an InputError naming the file."""
    run_dir = Path(run_dir)
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise InputError(
            run_dir,
            "config.yaml",
            "a fastev run folder (made by fastev train)",
            "no such folder" if not run_dir.exists() else "no config.yaml in it",
        )
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise InputError(
            path, "yaml", "valid YAML (the run's scene and config, as fastev train writes them)", _yaml_problem(e)
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, "file", "a readable YAML file", str(e)) from None
    if not isinstance(doc, dict) or "scene" not in doc or "config" not in doc:
        got = type(doc).__name__ if not isinstance(doc, dict) else f"keys {sorted(map(str, doc))}"
        raise InputError(path, "scene/config", "the scene path and the config of the run", got)
    if not isinstance(doc["scene"], str) or not doc["scene"]:
        raise InputError(path, "scene", "the path of the scene folder the run trained on", repr(doc["scene"]))
    if not isinstance(doc["config"], dict):
        raise InputError(path, "config", "a mapping of stage -> settings", type(doc["config"]).__name__)
    cfg = merge(load_defaults(), doc["config"], str(path))
    if check:
        check_train_config(cfg["train"], path)
    return doc["scene"], cfg


def _yaml_problem(e: yaml.YAMLError) -> str:
    """One line of a YAML error: the problem and where (line, column), else its text."""
    mark, problem = getattr(e, "problem_mark", None), getattr(e, "problem", None)
    if mark is None or not problem:
        return " ".join(str(e).split())
    context = getattr(e, "context", None)
    return f"{problem} at line {mark.line + 1}, column {mark.column + 1}" + (f" ({context})" if context else "")


def same_path(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name the same file or folder (the same resolved path where one is missing)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def check_output_folder(path: str | Path, option: str = "--out") -> Path:
    """``path`` as a folder to write into, checked before any work: absent (made later) or a folder, under a
    folder one can write to; an InputError naming ``option`` otherwise."""
    path = Path(path)
    want = "a folder to write into (absent, or an existing folder)"
    if path.exists() and not path.is_dir():
        raise InputError(path, option, want, "an existing file")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(path, option, want, f"{parent} is a file")
            if not os.access(parent if not path.exists() else path, os.W_OK | os.X_OK):
                raise InputError(path, option, "a folder this user can write to", "permission denied")
            break
    return path
