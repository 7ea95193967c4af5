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

from ..config import Config, ConfigDict, load_defaults, merge
from ..errors import InputError
from ..settings.core import build
from ..settings.train import TrainSettings
from ..sphere import scene_sphere
from .scalar_log import tensorboard_writer_class

__all__ = ["check_output_folder", "check_train_config", "read_run_config", "read_run_settings", "same_path"]


def check_train_config(tcfg: dict | TrainSettings, where: str | Path = "config") -> TrainSettings:
    """The ``train`` settings, typed and checked as ``fastev train`` checks them before it writes anything
    (kinds, ranges, settings that must agree, the TensorBoard choice against what is installed); an
    InputError naming ``where`` (the config's origin, or the run's config.yaml) and the setting."""
    settings = (
        tcfg
        if isinstance(tcfg, TrainSettings)
        else build(TrainSettings, tcfg, "train", getattr(tcfg, "sources", None) or _everywhere(tcfg, where))
    )
    try:
        tensorboard_writer_class(settings.tensorboard)  # a missing package fails here, not at step 50
    except InputError as e:
        raise InputError(where, "train.tensorboard", e.expected, e.got) from None
    if settings.mlp.sphere is not None:  # its shape here; whether it holds the cameras where the scene is read
        scene_sphere((0, 0, 0, 1, 1, 1), [], settings.mlp.sphere, str(where))
    return settings


def _everywhere(tcfg: dict, where: str | Path) -> dict[str, str] | None:
    """Sources naming ``where`` for every train setting (None for the train command's own "config")."""
    return None if str(where) == "config" else {"train": str(where)}


def read_run_config(run_dir: str | Path, check: bool = True) -> tuple[str, dict]:
    """(scene path, full config) of a run folder's ``config.yaml``, the config merged over today's defaults
    (a run made before a setting existed gets that setting's default: what it ran with). ``check``: also
    every stage's checks (:class:`fastev.config.Config`; the config returned then holds the checked values).
    Every problem is an InputError naming the file."""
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
    sources: dict[str, str] = {}
    cfg = ConfigDict(merge(load_defaults(), doc["config"], str(path), sources=sources), sources)
    if check:
        settings = Config.from_dict(cfg, {stage: str(path) for stage in cfg} | sources)
        check_train_config(settings.train, path)
        cfg = settings.to_dict()
    return doc["scene"], cfg


def read_run_settings(run_dir: str | Path) -> tuple[str, Config]:
    """(scene path, typed settings) of a run folder's ``config.yaml`` (:func:`read_run_config`)."""
    scene, cfg = read_run_config(run_dir)
    return scene, Config.from_dict(cfg)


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
