"""Prophesee / Metavision recordings: RAW files in EVT 2.0 or EVT 3.0, and DAT files (CD events).

The decoders are optional (extra ``prophesee``: pip install "fastev[prophesee]"): ``evt3`` decodes
EVT 3.0, ``faery`` decodes EVT 2.0 and DAT. fastev reads the text header itself (``%`` lines, up to
``% end`` where there is one) for the encoding and the sensor size, and checks what the decoders do
not: an encoding other than EVT 2.0 / 3.0, a file cut mid-word, a header cut mid-line, no events.

Timestamps are the sensor's microseconds; fastev shifts them so that the first event is t = 0 and
keeps the shift as the time origin (pose files given to convert are read in the recording's clock,
in seconds). Polarity is 0 (OFF) / 1 (ON). The sensor size is --width/--height if given, else the
header's ``% geometry WxH`` (or ``% format ...;width=W;height=H``, or ``% width`` / ``% height``),
else, for older headers that only name the camera plugin, the plugin's sensor as Metavision's own
table has it (LEGACY_PLUGIN_SIZES). RAW and DAT files carry no intrinsics; triggers are not read.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import InputError
from ..events import EventStream
from .base import Clock, MissingDependencyError, ReadOptions, Recording, sensor_size

__all__ = ["NAME", "detect", "read", "read_header", "decode", "RawHeader", "LEGACY_PLUGIN_SIZES"]

NAME = "prophesee"
INSTALL = 'pip install "fastev[prophesee]"'

#: header encoding -> (name, bytes per word)
ENCODINGS = {"2.0": ("EVT 2.0", 4), "3.0": ("EVT 3.0", 2)}
#: ``% format`` names of the EVT encodings, as the ``% evt`` line spells them
FORMAT_NAMES = {"EVT2": "2.0", "EVT2.0": "2.0", "EVT21": "2.1", "EVT2.1": "2.1", "EVT3": "3.0", "EVT3.0": "3.0"}
#: (width, height) of the cameras that headers without a geometry line name by plugin (Metavision's
#: table for such legacy RAW files)
LEGACY_PLUGIN_SIZES = {
    "hal_plugin_gen3_fx3": (640, 480),
    "hal_plugin_gen31_fx3": (640, 480),
    "hal_plugin_gen31_evk2": (640, 480),
    "hal_plugin_gen31_evk3": (640, 480),
    "hal_plugin_gen4_fx3": (1280, 720),
    "hal_plugin_gen4_evk2": (1280, 720),
    "hal_plugin_gen41_evk2": (1280, 720),
    "hal_plugin_gen41_evk3": (1280, 720),
}
HEADER_LIMIT = 1 << 16  # the most bytes of '%' header lines read (Metavision writes well under 1 KiB)


@dataclass
class RawHeader:
    """What a RAW / DAT text header says.

    keys: each key's first value (``% key value``). length: header size in bytes (where the binary
    data starts). version: the encoding as ``% evt`` spells it ("2.0", "3.0", ...) or None.
    size: (width, height) the header records, None if it records none. size_from: which line gave it.
    """

    keys: dict[str, str] = field(default_factory=dict)
    length: int = 0
    version: str | None = None
    size: tuple[int, int] | None = None
    size_from: str = ""


def detect(path: Path) -> bool:
    """A ``.raw`` or ``.dat`` file that begins with a ``%`` header line (any encoding: read() names a bad one)."""
    if not (path.is_file() and path.suffix.lower() in (".raw", ".dat")):
        return False
    with open(path, "rb") as f:
        return f.read(1) == b"%"


def _size_pair(w: str, h: str) -> tuple[int, int] | None:
    return (int(w), int(h)) if w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0 else None


def read_header(path: Path) -> RawHeader:
    """Parse the ``%`` lines at the start of ``path``; InputError for a header cut mid-line or none at all."""
    with open(path, "rb") as f:
        data = f.read(HEADER_LIMIT)
    hdr, pos = RawHeader(), 0
    while pos < len(data) and data[pos : pos + 1] == b"%":
        end = data.find(b"\n", pos)
        if end < 0:
            raise InputError(
                path,
                "header",
                "a text header of complete '%' lines followed by the event data",
                f"over {HEADER_LIMIT:,} bytes of header lines"
                if len(data) == HEADER_LIMIT
                else f"the file ends inside header line {data[pos : pos + 40]!r} (truncated inside the header)",
            )
        line = data[pos + 1 : end].decode("utf-8", "replace").strip()
        pos = end + 1
        if line == "end":  # Metavision's explicit end of header: the data may begin with a '%' byte
            break
        key, _, value = line.partition(" ")
        if key:
            hdr.keys.setdefault(key, value.strip())
    if pos == 0:
        raise InputError(path, "header", "a Prophesee recording, which starts with '%' header lines", "no header")
    hdr.length = pos
    k = hdr.keys
    fmt = k.get("format", "")
    fmt_name, *fmt_opts = [s.strip() for s in fmt.split(";")] if fmt else [""]
    versions = {v for v in (k.get("evt"), FORMAT_NAMES.get(fmt_name.upper(), fmt_name) if fmt_name else None) if v}
    if len(versions) > 1:
        raise InputError(
            path,
            "header",
            "one encoding ('% evt' and '% format' lines that agree)",
            f"'% evt {k.get('evt')}' and '% format {fmt}'",
        )
    hdr.version = versions.pop() if versions else k.get("Version")  # DAT headers say '% Version 2'
    opts = dict(o.partition("=")[::2] for o in fmt_opts)
    geometry = re.fullmatch(r"(\d+)\s*x\s*(\d+)", k.get("geometry", ""))
    for source, pair in (
        ("the header's '% geometry' line", geometry and _size_pair(geometry[1], geometry[2])),
        ("the header's '% format' line", _size_pair(opts.get("width", ""), opts.get("height", ""))),
        (
            "the header's '% width' and '% height' lines",
            _size_pair(k.get("width", k.get("Width", "")), k.get("height", k.get("Height", ""))),
        ),
        (
            f"the sensor of the camera plugin {k.get('plugin_name')} that the header names",
            LEGACY_PLUGIN_SIZES.get(k.get("plugin_name", "")),
        ),
    ):
        if pair:
            hdr.size, hdr.size_from = pair, source
            break
    return hdr


def _module(name: str, what: str):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError:
        raise MissingDependencyError(
            f"reading {what} needs the {name} package: {INSTALL} (or pip install {name})"
        ) from None


def _decode_evt3(path: Path) -> tuple[np.ndarray, ...]:
    """[N] t (us), x, y, p (0/1) of the EVT 3.0 file, as the sensor encoded them."""
    evt3 = _module("evt3", "EVT 3.0 RAW files")
    try:
        ev = evt3.decode_file(str(path))
    except (OSError, ValueError, RuntimeError) as e:
        raise InputError(path, "file", "a readable EVT 3.0 recording", str(e)) from None
    return ev.t, ev.x, ev.y, ev.p


def _faery_error(path: Path, err: Exception, width: int, height: int) -> InputError:
    msg = str(err)
    m = re.match(r"([xy]) overflow", msg)
    if m:
        axis = m[1]
        return InputError(
            path,
            axis,
            f"{'columns' if axis == 'x' else 'rows'} inside the {width} x {height} "
            "sensor (the header's size, or --width/--height)",
            msg,
        )
    return InputError(path, "file", "a readable Prophesee recording", msg)


def _faery_header_length(path: Path) -> int:
    """Where faery takes the data to start: it ends the header at the first line that does not begin
    with '%' or is not UTF-8 text, and knows no '% end' line."""
    with open(path, "rb") as f:
        data = f.read(HEADER_LIMIT)
    pos = 0
    while data[pos : pos + 1] == b"%" and (end := data.find(b"\n", pos)) >= 0:
        try:
            data[pos:end].decode("utf-8")
        except UnicodeDecodeError:
            break
        pos = end + 1
    return pos


def _decode_faery(path: Path, hdr: RawHeader, width: int, height: int, version: str) -> tuple[np.ndarray, ...]:
    """[N] t (us), x, y, p (0/1) decoded by faery (EVT 2.0 RAW or DAT), checked against the sensor size."""
    _module("faery", "EVT 2.0 RAW and DAT files")
    if _faery_header_length(path) != hdr.length:  # data after '% end' that begins like a header line
        raise InputError(
            path,
            "header",
            "event data that faery can tell from the header (its decoder ignores '% end')",
            f"the data after '% end' at byte {hdr.length} reads as one more header line",
        )
    # faery's file decoders themselves: its stream wrapper refuses DAT files of 2D events (Gen1, N-CARS)
    ext = importlib.import_module("faery.extension")
    try:
        if version.startswith("dat"):
            with ext.dat.Decoder(str(path), (width, height), version) as dec:
                if dec.event_type not in ("cd", "2d"):
                    raise InputError(
                        path, "event type", "CD or 2D events (type byte 0x0C or 0x00)", f"{dec.event_type} events"
                    )
                chunks = [c for c in dec if len(c)]
            polarity = "payload"
        else:
            with ext.evt.Decoder(str(path), (width, height), version) as dec:
                chunks = [c["events"] for c in dec if len(c.get("events", ()))]
            polarity = "on"
    except RuntimeError as e:
        raise _faery_error(path, e, width, height) from None
    if not chunks:
        return tuple(np.zeros(0, np.int64) for _ in range(4))
    a = np.concatenate(chunks)
    return a["t"], a["x"], a["y"], np.minimum(a[polarity], 1)  # a DAT payload above 1 is ON, as faery reads it


def decode(path: Path, hdr: RawHeader, width: int, height: int) -> tuple[np.ndarray, ...]:
    """[N] t (us), x, y, p (0/1) of the recording at ``path`` (header ``hdr``), as its decoder gives them
    (EVT 3.0: evt3; EVT 2.0 and DAT: faery, which refuses events outside ``width`` x ``height``)."""
    if path.suffix.lower() == ".dat":
        return _decode_faery(path, hdr, width, height, "dat1" if hdr.version in ("1", "1.0") else "dat2")
    if hdr.version == "3.0":
        return _decode_evt3(path)
    return _decode_faery(path, hdr, width, height, "evt2")


def _check_inside(path: Path, x: np.ndarray, y: np.ndarray, width: int, height: int, size_from: str) -> None:
    """x: [N], y: [N] pixel coordinates; an InputError naming where the size came from if one is outside."""
    for axis, a, lim in (("x", x, width), ("y", y, height)):
        if len(a) and int(a.max()) >= lim:
            i = int(np.argmax(a >= lim))
            raise InputError(
                path,
                axis,
                f"{'columns' if axis == 'x' else 'rows'} inside the {width} x {height} "
                f"sensor ({size_from}); pass the true size with --width/--height",
                f"{axis}[{i}] = {int(a[i])}",
            )


def read(path: Path, opts: ReadOptions) -> Recording:
    if not path.is_file():
        raise InputError(path, "file", "an existing Prophesee .raw or .dat file", "no such file")
    hdr = read_header(path)
    is_dat = path.suffix.lower() == ".dat"
    if is_dat:
        # DAT: 2 bytes (event type, event size) after the header, then 8-byte events
        word, name = 8, "DAT"
        data_start = hdr.length + 2
    else:
        if hdr.version not in ENCODINGS:
            said = (
                f"'% evt {hdr.keys['evt']}'"
                if "evt" in hdr.keys
                else (f"'% format {hdr.keys['format']}'" if "format" in hdr.keys else "no '% evt' or '% format' line")
            )
            raise InputError(
                path,
                "encoding",
                "EVT 2.0 or EVT 3.0 ('% evt 2.0' / '% evt 3.0' in the header; "
                "fastev reads no other Prophesee encoding)",
                said,
            )
        name, word = ENCODINGS[hdr.version]
        data_start = hdr.length
    n_bytes = path.stat().st_size - data_start
    if n_bytes <= 0:
        raise InputError(
            path,
            "events",
            "event data after the header",
            f"nothing after the {hdr.length}-byte header (an empty recording, or a file cut at its header)",
        )
    if n_bytes % word:
        raise InputError(
            path,
            "file",
            f"whole {8 * word}-bit {name} words after the header (a complete recording)",
            f"{n_bytes:,} data bytes, {n_bytes % word} past the last whole word: the file was cut mid-word (truncated)",
        )
    rule = "its header has no '% geometry' line and names no camera whose sensor size fastev knows"
    width, height = sensor_size(opts, path, hdr.size, rule=rule)
    size_from = "--width/--height" if opts.width is not None else hdr.size_from
    t, x, y, p = decode(path, hdr, width, height)
    if len(t) == 0:
        raise InputError(
            path, "events", "at least one CD (change detection) event", f"none in {n_bytes // word:,} {name} words"
        )
    _check_inside(path, x, y, width, height, size_from)
    t = np.asarray(t).astype(np.int64)
    clock = Clock(scale=1e-6, origin=int(t[0]), unit="us")
    events = EventStream.from_arrays(
        x,
        y,
        clock.seconds(t),
        np.asarray(p).astype(np.int8),
        width=width,
        height=height,
        source=str(path),
        polarity="binary",
        sort=opts.sort,
    )
    extra = {"time_unit": "us", "encoding": name, "sensor_size_from": size_from}
    if hdr.keys.get("plugin_name"):
        extra["camera_model"] = hdr.keys["plugin_name"]
    return Recording(events=events, time_origin_s=clock.origin_s, name=path.stem, extra=extra)
