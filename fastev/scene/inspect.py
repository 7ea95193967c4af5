"""Facts about a scene folder (or a recording file), a printable summary, and an image of its accumulated events."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io_utils import write_image
from .convert import read_scene
from .events import EventStream
from .hot_pixels import find_hot_pixels
from .refractory import pixel_gap_facts, recorded_refractory
from .scene import Scene

__all__ = ["inspect_scene", "format_summary", "event_image", "IMAGE_NAME"]

IMAGE_NAME = "inspect.png"
#: the event count (per polarity) that saturates a pixel in the image is this percentile of the
#: non-zero counts, so that a few hot pixels do not leave the rest of the image black
SATURATION_PERCENTILE = 99.0


def event_image(events: EventStream) -> np.ndarray:
    """[H, W, 3] uint8 BGR image of the whole stream: red = positive events, blue = negative, black = none.

    Each channel is the pixel's event count of that polarity, scaled so that SATURATION_PERCENTILE of
    the non-zero counts maps to full brightness.
    """
    hw = events.width * events.height
    idx = events.y.astype(np.int64) * events.width + events.x.astype(np.int64)
    pos = np.bincount(idx[events.p > 0], minlength=hw).reshape(events.height, events.width)
    neg = np.bincount(idx[events.p < 0], minlength=hw).reshape(events.height, events.width)
    both = np.concatenate([pos[pos > 0], neg[neg > 0]])
    scale = max(1.0, float(np.percentile(both, SATURATION_PERCENTILE))) if len(both) else 1.0
    img = np.zeros((events.height, events.width, 3), np.uint8)
    img[..., 2] = np.round(255 * np.minimum(1.0, pos / scale))
    img[..., 0] = np.round(255 * np.minimum(1.0, neg / scale))
    return img


def _trajectory_facts(scene: Scene) -> dict | None:
    tr = scene.trajectory
    if tr is None:
        return None
    c = tr.centres
    span = tr.t_end - tr.t_start
    ev = scene.events
    return {
        "count": len(tr),
        "t_start_s": tr.t_start,
        "t_end_s": tr.t_end,
        "span_s": span,
        "rate_hz": (len(tr) - 1) / span if span > 0 else None,
        "path_length_m": float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()),
        "centre_min_m": c.min(axis=0).tolist(),
        "centre_max_m": c.max(axis=0).tolist(),
        "covers_events": bool(len(ev) == 0 or tr.covers(ev.t_start, ev.t_end)),
    }


def inspect_scene(
    path: str | Path, image: str | Path | bool = True, *, width: int | None = None, height: int | None = None
) -> dict:
    """Load the scene folder ``path`` (or read the recording file ``path`` as ``fastev convert`` would,
    writing nothing) and describe it (plain types, JSON-ready).

    ``image``: True writes the event image to ``path/inspect.png`` (for a scene folder; a recording
    file gets none), a path writes it there, False writes none. ``width``, ``height``: sensor size in
    pixels for a recording that does not record it. Times in seconds, rates per second, positions in
    metres (world frame).
    """
    path = Path(path)
    if path.is_file():
        scene = read_scene(path, width=width, height=height, progress=False)
        image = False if image is True else image
    else:
        if width is not None or height is not None:
            raise InputError(
                path,
                "width/height",
                "a recording file (a scene folder records its sensor size)",
                f"--width {width} --height {height} for a folder",
            )
        scene = Scene.load(path)
    ev, cam, meta = scene.events, scene.camera, scene.meta
    counts = ev.counts()
    info = {
        "path": str(path),
        "name": meta.name,
        "source": meta.source,
        "events": len(ev),
        "t_start_s": ev.t_start,
        "t_end_s": ev.t_end,
        "duration_s": ev.duration,
        "event_rate_hz": len(ev) / ev.duration if ev.duration > 0 else None,
        "resolution": [ev.width, ev.height],
        "sensor_size": meta.extra.get("sensor_size", "recording"),
        "positive_fraction": ev.polarity_balance() if len(ev) else None,
        "active_pixel_fraction": float(np.mean(counts > 0)),
        "max_events_per_pixel": int(counts.max()),
        "hot_pixels": find_hot_pixels(ev).to_dict(),
        "hot_pixels_dropped": meta.extra.get("hot_pixels_dropped"),
        "noise_filter": meta.extra.get("noise_filter"),
        "pixel_gaps": pixel_gap_facts(ev),
        "refractory_period_s": recorded_refractory(meta.extra)[0],
        "camera": cam.to_dict(),
        "intrinsics": meta.extra.get("intrinsics", "recording"),
        "color": meta.color,
        "contrast_threshold": meta.contrast_threshold,
        "aabb": list(meta.aabb),
        "poses": _trajectory_facts(scene),
        "ground_truth": None
        if scene.gt is None
        else {
            "views": len(scene.gt),
            "fields": [k for k in ("intensity", "depth", "mask", "flow") if getattr(scene.gt, k) is not None],
        },
        "image": None,
    }
    if image is not False:
        out = path / IMAGE_NAME if image is True else Path(image)
        write_image(out, event_image(ev))
        info["image"] = str(out)
    return info


def _fmt(v, unit: str = "", digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}{unit}"
    return f"{v}{unit}"


def _hot_line(info: dict) -> str:
    h, dropped = info["hot_pixels"], info.get("hot_pixels_dropped")
    line = (
        (
            f"{h['pixels']:,} ({100 * h['event_share']:.1f}% of the events; worst x, y, events: "
            + "; ".join(f"{x}, {y}, {c:,}" for x, y, c in h["worst"][:3])
            + ")"
        )
        if h["pixels"]
        else "none"
    )
    if h["pixels"] and not dropped:
        line += "  -- fastev convert --drop-hot-pixels drops them"
    if dropped:
        line += f"  ({dropped['pixels']:,} dropped at conversion, {100 * dropped['event_share']:.1f}% of the events)"
    return line


def _gap_line(info: dict) -> str:
    g, tau = info.get("pixel_gaps"), info.get("refractory_period_s")
    line = (
        "-"
        if g is None
        else (
            f"shortest {1e3 * g['min_s']:.4g} ms between two events of one pixel, 0.1 % of "
            f"{g['pairs']:,} under {1e3 * g['q0001_s']:.4g} ms"
        )
    )
    if isinstance(tau, (int, float)) and not isinstance(tau, bool) and tau > 0:  # as scene.yaml holds it
        line += f"  (refractory period recorded: {1e3 * float(tau):.4g} ms; train.event.refractory_s=scene uses it)"
    elif tau is not None and tau != 0:
        line += f"  (refractory period recorded as {tau!r}, not a number of seconds)"
    return line


def format_summary(info: dict) -> str:
    """A few aligned lines of text for a person, from ``inspect_scene``'s dict."""
    cam = info["camera"]
    lines = [
        ("scene", f"{info['name']}  ({info['path']})"),
        ("source", info["source"] or "-"),
        ("events", f"{info['events']:,}"),
        ("duration", f"{_fmt(info['duration_s'], ' s')}  [{info['t_start_s']:.6f}, {info['t_end_s']:.6f}] s"),
        ("event rate", "-" if info["event_rate_hz"] is None else f"{info['event_rate_hz']:,.0f} events/s"),
        (
            "resolution",
            f"{info['resolution'][0]} x {info['resolution'][1]}"
            + ("" if info.get("sensor_size", "recording") == "recording" else f"  ({info['sensor_size']})"),
        ),
        (
            "polarity",
            "-"
            if info["positive_fraction"] is None
            else f"{100 * info['positive_fraction']:.1f}% positive, "
            f"{100 * (1 - info['positive_fraction']):.1f}% negative",
        ),
        (
            "active pixels",
            f"{100 * info['active_pixel_fraction']:.1f}%  (max {info['max_events_per_pixel']:,} events at one pixel)",
        ),
        ("hot pixels", _hot_line(info)),
        (
            "noise filter",
            "none"
            if not info.get("noise_filter")
            else f"{info['noise_filter']['dropped']:,} of {info['noise_filter']['events_in']:,} events dropped "
            f"at conversion (no neighbour within {1e3 * info['noise_filter']['dt_s']:g} ms)",
        ),
        ("pixel gaps", _gap_line(info)),
        (
            "camera",
            f"fx {cam['fx']:.2f} fy {cam['fy']:.2f} cx {cam['cx']:.2f} cy {cam['cy']:.2f}"
            + ("  distortion " + " ".join(f"{d:.4g}" for d in cam["distortion"]) if any(cam["distortion"]) else "")
            + f"  ({info['intrinsics']})",
        ),
        ("colour", info["color"]),
        (
            "contrast thr.",
            _fmt(info["contrast_threshold"])
            if info["contrast_threshold"] is not None
            else "unknown (the trainer's config decides)",
        ),
        ("bounds", "aabb " + " ".join(f"{v:g}" for v in info["aabb"]) + " m"),
    ]
    p = info["poses"]
    if p is None:
        lines.append(("poses", "none (events-only scene: training needs --poses)"))
    else:
        lines.append(
            (
                "poses",
                f"{p['count']:,} over {_fmt(p['span_s'], ' s')} [{p['t_start_s']:.6f}, "
                f"{p['t_end_s']:.6f}] s, {_fmt(p['rate_hz'], ' Hz')}"
                + ("" if p["covers_events"] else "  -- DOES NOT COVER THE EVENTS"),
            )
        )
        lines.append(
            (
                "camera path",
                f"{p['path_length_m']:.4g} m; centres in "
                f"[{', '.join(f'{v:.3g}' for v in p['centre_min_m'])}] .. "
                f"[{', '.join(f'{v:.3g}' for v in p['centre_max_m'])}] m",
            )
        )
    g = info["ground_truth"]
    lines.append(("ground truth", "none" if g is None else f"{g['views']} views ({', '.join(g['fields']) or 'poses'})"))
    if info["image"]:
        lines.append(("event image", info["image"]))
    width = max(len(k) for k, _ in lines)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in lines)
