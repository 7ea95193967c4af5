"""Checkpoints: written atomically, the newest kept, loaded for --resume and rollback.

A checkpoint is refused where it is read (an InputError naming the file) when it is not a fastev
checkpoint, when a weight is NaN or infinite, or when its tensors do not fit the model the run's
config builds; the trainer never writes one holding a non-finite weight.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from ..errors import InputError, TrainingError
from ..io_utils import atomic_path
from ..model.fused_adam import FusedAdam

__all__ = [
    "save_checkpoint",
    "latest_checkpoint",
    "load_checkpoint",
    "list_checkpoints",
    "first_non_finite",
    "load_model_state",
    "load_optimizer_states",
    "check_resumable",
]

_NAME = re.compile(r"step_(\d{7})\.pt$")


def list_checkpoints(run_dir: Path) -> list[Path]:
    d = Path(run_dir) / "checkpoints"
    return sorted(p for p in d.glob("step_*.pt") if _NAME.search(p.name)) if d.is_dir() else []


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


def first_non_finite(tensors: dict) -> str | None:
    """The name of the first floating tensor of ``tensors`` (a state dict) holding NaN or inf, else None."""
    for name, t in tensors.items():
        if (
            isinstance(t, torch.Tensor)
            and (t.is_floating_point() or t.is_complex())
            and not bool(torch.isfinite(t).all())
        ):
            return str(name)
    return None


def _describe_non_finite(t: torch.Tensor) -> str:
    n_nan, n_inf = int(torch.isnan(t).sum()), int(torch.isinf(t).sum())
    return f"{n_nan} NaN and {n_inf} infinite of {t.numel()} values"


def save_checkpoint(run_dir: Path, step: int, state: dict, keep: int) -> Path:
    """Write ``run_dir/checkpoints/step_<7-digit step>.pt`` atomically; delete all but the newest ``keep``.
    A model state holding NaN or inf is a TrainingError and writes nothing."""
    path = Path(run_dir) / "checkpoints" / f"step_{step:07d}.pt"
    bad = first_non_finite(state.get("model", {}))
    if bad is not None:
        raise TrainingError(
            f"refusing to write {path}: weight {bad} is not finite ({_describe_non_finite(state['model'][bad])})"
        )
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    for old in list_checkpoints(run_dir)[: -max(1, keep)]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    """A checkpoint's entries; an InputError naming ``path`` when it is unreadable, lacks an entry or
    holds a non-finite weight (the first such tensor named)."""
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # torch raises many types for a damaged file
        raise InputError(path, "checkpoint", "a readable fastev checkpoint", f"{type(e).__name__}: {e}") from None
    if not isinstance(state, dict):
        raise InputError(
            path, "checkpoint", "a fastev checkpoint (a mapping of step, model, config, ...)", type(state).__name__
        )
    for key in ("step", "model", "config"):
        if key not in state:
            raise InputError(path, key, "a fastev checkpoint entry", "missing")
    model = state["model"]
    if not isinstance(model, dict) or not all(isinstance(v, torch.Tensor) for v in model.values()):
        raise InputError(path, "model", "a state dict of tensors", type(model).__name__)
    step = state["step"]
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise InputError(path, "step", "a step count >= 0", repr(step))
    bad = first_non_finite(model)
    if bad is not None:
        raise InputError(path, f"model.{bad}", "finite weights (no NaN or inf)", _describe_non_finite(model[bad]))
    return state


def _first(items: list[str], n: int = 3) -> str:
    return ", ".join(items[:n]) + (f" (and {len(items) - n} more)" if len(items) > n else "")


def _leaves(d, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _settings_that_differ(saved: object, cfg: dict | None) -> list[str]:
    """Where the checkpoint's own config and ``cfg`` differ in train.arch or the field's section
    (train.hashgrid.* / train.mlp.*, which holds the sizes that shape the weights)."""
    if not isinstance(saved, dict) or not isinstance(saved.get("train"), dict) or not cfg:
        return []
    a, b = saved["train"], cfg["train"]
    out = []
    if a.get("arch") != b.get("arch"):
        out.append(f"train.arch {a.get('arch')} (config {b.get('arch')})")
    part = b.get("arch")
    if part in ("hashgrid", "mlp") and a.get("arch") == part:
        la, lb = _leaves(a.get(part) or {}), _leaves(b.get(part) or {})
        out += [f"train.{part}.{k} {la[k]!r} (config {lb[k]!r})" for k in lb if k in la and la[k] != lb[k]]
    return out


_FIXED_BUFFERS = ("encoding.resolutions", ".aabb")  # state-dict entries set by the config / scene alone


def load_model_state(model: torch.nn.Module, state: dict, path: Path, cfg: dict | None = None) -> None:
    """Load a checkpoint's ``model`` entry into ``model`` (built from ``cfg``); an InputError naming ``path``
    when its tensors do not fit (missing, unexpected and mismatched keys, the first few, and the train
    settings where the checkpoint's own config differs from ``cfg``)."""
    have, want = state["model"], model.state_dict()
    missing = [k for k in want if k not in have]
    unexpected = [k for k in have if k not in want]
    shapes = [
        f"{k} {list(have[k].shape)} (the config builds {list(want[k].shape)})"
        for k in want
        if k in have and have[k].shape != want[k].shape
    ]
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing key(s): {_first(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected key(s): {_first(unexpected)}")
    if shapes:
        parts.append(f"{len(shapes)} mismatched shape(s): {_first(shapes)}")
    # buffers the config and the scene fix, not training (the levels' resolutions, the scene box): a
    # config edited after training would otherwise load the checkpoint's values and say nothing
    fixed = [
        f"{k} {have[k].tolist()} (the config builds {want[k].tolist()})"
        for k in want
        if k.endswith(_FIXED_BUFFERS)
        and k in have
        and have[k].shape == want[k].shape
        and not torch.equal(have[k].to(want[k].device, want[k].dtype), want[k])
    ]
    if fixed:
        parts.append(f"{len(fixed)} setting buffer(s) that differ: {_first(fixed)}")
    if parts:
        differ = _settings_that_differ(state.get("config"), cfg)
        if differ:
            parts.append(f"the checkpoint was trained with {_first(differ)}")
        raise InputError(
            path,
            "model",
            "weights that fit the model the run's config builds (the same train.arch, "
            "train.hashgrid / train.mlp sizes and train.event.pixel_thresholds as the checkpoint was "
            "trained with)",
            "; ".join(parts),
        )
    try:
        model.load_state_dict(have)
    except RuntimeError as e:  # anything the comparison above did not foresee
        raise InputError(
            path, "model", "weights that fit the model the run's config builds", str(e).splitlines()[0]
        ) from None


def check_resumable(state: dict, path: Path, steps: int, budget_s: float | None) -> None:
    """An InputError naming checkpoint ``path`` when resuming it would train nothing: its step is already
    ``train.steps`` (``steps``) or beyond, or its training time already ``train.time_budget_s``."""
    done = int(state["step"])
    if done >= steps:
        raise InputError(
            path,
            "train.steps",
            f"more than the {done} steps this checkpoint has done "
            f"(a resumed run trains from step {done} up to train.steps)",
            f"train.steps={steps}: nothing to train",
        )
    spent = float(state.get("elapsed", 0.0))
    if budget_s is not None and spent >= float(budget_s):
        raise InputError(
            path,
            "train.time_budget_s",
            f"more than the {spent:.1f} s this checkpoint "
            "has trained (the budget counts the run's whole training time; null: none)",
            f"train.time_budget_s={budget_s}: nothing to train",
        )


def load_optimizer_states(optimizers: list[FusedAdam], state: dict, path: Path, arch: str) -> None:
    """Load a checkpoint's ``optimizers`` entry into ``optimizers``; an InputError naming ``path`` when
    their number or parameter groups differ (another ``train.arch`` or config)."""
    saved = state.get("optimizers")
    if not isinstance(saved, list) or len(saved) != len(optimizers):
        raise InputError(
            path,
            "optimizers",
            f"{len(optimizers)} optimiser state(s), as train.arch {arch} with this config trains",
            repr(type(saved).__name__ if not isinstance(saved, list) else len(saved)),
        )
    for opt, s in zip(optimizers, saved):
        try:
            opt.load_state_dict(s)
        except (ValueError, KeyError, TypeError) as e:  # parameter groups of another config
            raise InputError(
                path,
                "optimizers",
                "optimiser states that fit this config's parameters "
                "(same train.arch, field sizes, train.event.learn_threshold and pixel_thresholds)",
                str(e),
            ) from None
