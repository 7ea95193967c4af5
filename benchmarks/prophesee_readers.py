"""Decode Prophesee RAW / DAT recordings with fastev's reader and with the other decoders that are
installed, and print one table: events, sensor size, span, decode speed, and whether each decoder's
x, y, p, t agree with the decoder fastev uses.

    python benchmarks/prophesee_readers.py REC.raw [REC2.raw ...] [--repeat 5]

fastev's own columns need the extra fastev[prophesee] (evt3 for EVT 3.0, faery for EVT 2.0 / DAT).
The other decoders are optional and only compared when importable: faery (also on EVT 3.0),
expelliarmus and evlib. Times are the median of --repeat decodes after one warm-up decode
(imports excluded); speed is events per second of that median.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from fastev.errors import run_reporting_errors
from fastev.scene.formats import ReadOptions, prophesee, read_recording


def _median_s(fn, repeat: int):
    """(the last result of fn(), the median of ``repeat`` timed calls after a warm-up call, seconds)."""
    out = fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def _faery(path: Path, size: tuple[int, int], version: str):
    import faery

    chunks = [c for c in faery.events_stream_from_file(path, dimensions_fallback=size, version_fallback=version)]
    a = np.concatenate(chunks)
    return a["t"], a["x"], a["y"], a["on"]


def _expelliarmus(path: Path, size, version: str):
    import expelliarmus

    a = expelliarmus.Wizard(encoding=version).read(path)
    return a["t"], a["x"], a["y"], a["p"]


def _evlib(path: Path, size, version: str):
    import evlib

    df = evlib.load_events(str(path), sort=False).collect()
    return df["t"].cast(int).to_numpy(), df["x"].to_numpy(), df["y"].to_numpy(), df["polarity"].to_numpy() > 0


OTHERS = {"faery": _faery, "expelliarmus": _expelliarmus, "evlib": _evlib}


def _available(name: str) -> bool:
    try:
        __import__(name)
        return True
    except ImportError:
        return False


def _agreement(ref: tuple[np.ndarray, ...], got: tuple[np.ndarray, ...]) -> str:
    """'identical', or which of t, x, y, p differ and in how many events (or the counts)."""
    if len(got[0]) != len(ref[0]):
        return f"{len(got[0]):,} events, not {len(ref[0]):,}"
    diff = [
        f"{k} in {int(np.count_nonzero(np.asarray(a).astype(np.int64) != np.asarray(b).astype(np.int64))):,}"
        for k, a, b in zip("txyp", ref, got)
        if not np.array_equal(np.asarray(a).astype(np.int64), np.asarray(b).astype(np.int64))
    ]
    return "identical" if not diff else "differs: " + ", ".join(diff)


def rows(path: Path, repeat: int) -> list[list[str]]:
    """Table rows for one recording: fastev's reader, its decoder alone, then every other decoder."""
    hdr = prophesee.read_header(path)
    is_dat = path.suffix.lower() == ".dat"
    version = "dat2" if is_dat else {"2.0": "evt2", "3.0": "evt3"}.get(hdr.version, "?")
    rec, read_s = _median_s(lambda: read_recording(path, "prophesee", ReadOptions()), repeat)
    ev = rec.events
    size = (ev.width, ev.height)
    chosen = "evt3" if version == "evt3" else "faery"
    ref, decode_s = _median_s(lambda: prophesee.decode(path, hdr, *size), repeat)
    span_ms = (int(ref[0][-1]) - int(ref[0][0])) * 1e-3
    name = f"{path.name} ({rec.extra['encoding']})"
    out = [
        [
            name,
            "fastev read",
            f"{len(ev):,}",
            f"{size[0]} x {size[1]}",
            f"{span_ms:.3f}",
            f"{1e3 * read_s:.1f}",
            f"{len(ev) / read_s / 1e6:.1f}",
            f"decoded by {chosen}",
        ],
        [
            name,
            chosen,
            f"{len(ref[0]):,}",
            "",
            f"{span_ms:.3f}",
            f"{1e3 * decode_s:.1f}",
            f"{len(ref[0]) / decode_s / 1e6:.1f}",
            "reference",
        ],
    ]
    for other, fn in OTHERS.items():
        if other == chosen or not _available(other):
            continue
        try:
            got, s = _median_s(lambda fn=fn: fn(path, size, version), repeat)
        except Exception as e:  # a decoder that fails on this file is a row of the table, not the end of it
            out.append([name, other, "-", "", "", "", "", f"error: {type(e).__name__}: {str(e)[:60]}"])
            continue
        other_span = (int(np.max(got[0])) - int(got[0][0])) * 1e-3 if len(got[0]) else 0.0
        out.append(
            [
                name,
                other,
                f"{len(got[0]):,}",
                "",
                f"{other_span:.3f}",
                f"{1e3 * s:.1f}",
                f"{len(got[0]) / s / 1e6:.1f}",
                _agreement(ref, got),
            ]
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+", type=Path, help="Prophesee .raw / .dat recordings")
    ap.add_argument("--repeat", type=int, default=5, help="timed decodes per decoder (default %(default)s)")
    args = ap.parse_args(argv)
    table = [["recording", "decoder", "events", "sensor", "span ms", "median ms", "M events/s", "x, y, p, t"]]
    for path in args.paths:
        table += rows(path, args.repeat)
    widths = [max(len(r[i]) for r in table) for i in range(len(table[0]))]
    for i, r in enumerate(table):
        print(" | ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
        if i == 0:
            print("-|-".join("-" * w for w in widths))
    return 0


if __name__ == "__main__":
    sys.exit(run_reporting_errors("prophesee_readers", main))
