"""Prophesee RAW (EVT 2.0 / EVT 3.0) and DAT recordings: files written here byte by byte from Prophesee's
format specification, the real samples (FASTEV_TEST_DATA), bad inputs, and convert -> inspect."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from conftest import SHARED_DATA
from fastev.cli import main
from fastev.errors import InputError
from fastev.scene.convert import convert
from fastev.scene.formats import MissingDependencyError, ReadOptions, detect_format, read_recording
from fastev.scene.scene import Scene

EVT2_SAMPLE = SHARED_DATA / "events" / "prophesee_evt2_sample.raw"
EVT3_SAMPLE = SHARED_DATA / "events" / "prophesee_evt3_sample.raw"
W, H = 64, 48


def _needs(module: str):
    pytest.importorskip(module, reason=f"{module} (extra fastev[prophesee]) is not installed")


def _err(fn, *args, **kw) -> InputError:
    with pytest.raises(InputError) as e:
        fn(*args, **kw)
    return e.value


# -------------------------------------------------------------------------- writers, from the specification
def _header(evt: str = "3.0", size: tuple[int, int] | None = (W, H), end: bool = True, lines=()) -> bytes:
    """A Metavision RAW header: '% key value' lines, optionally closed by '% end'."""
    out = ["% date 2024-01-01 00:00:00", f"% evt {evt}"]
    if size is not None:
        out += [
            f"% format EVT{evt.replace('.0', '')};height={size[1]};width={size[0]}",
            f"% geometry {size[0]}x{size[1]}",
        ]
    out += list(lines) + (["% end"] if end else [])
    return ("\n".join(out) + "\n").encode()


def _evt2_words(t, x, y, p, trigger_after: int | None = None) -> np.ndarray:
    """EVT 2.0: 32-bit words, type in bits 31..28. CD_OFF (0) / CD_ON (1): bits 27..22 the timestamp's
    6 low bits, 21..11 x, 10..0 y; EVT_TIME_HIGH (8): bits 27..0 the timestamp's bits 33..6, sent
    whenever they change. EXT_TRIGGER (0xA) words are not CD events."""
    t, x, y, p = (np.asarray(a, np.uint64) for a in (t, x, y, p))
    high = t >> np.uint64(6)
    new = np.r_[True, high[1:] != high[:-1]]
    cd_at = np.arange(len(t)) + np.cumsum(new)
    words = np.zeros(len(t) + int(new.sum()), np.uint64)
    words[cd_at[new] - 1] = (np.uint64(0x8) << np.uint64(28)) | (high[new] & np.uint64(0x0FFFFFFF))
    words[cd_at] = (p << np.uint64(28)) | ((t & np.uint64(63)) << np.uint64(22)) | (x << np.uint64(11)) | y
    words = words.astype("<u4")
    if trigger_after is not None:  # a rising edge on trigger channel 0, at the same time as that event
        trig = (0xA << 28) | ((int(t[trigger_after]) & 63) << 22) | 1
        words = np.insert(words, cd_at[trigger_after] + 1, np.uint32(trig))
    return words


def _evt3_words(t, x, y, p) -> np.ndarray:
    """EVT 3.0: 16-bit words, type in bits 15..12. EVT_TIME_HIGH (8) / EVT_TIME_LOW (6): the 12 high /
    low bits of a 24-bit microsecond time base (it wraps every 2^24 us); EVT_ADDR_Y (0): y in bits
    10..0; EVT_ADDR_X (2): one event, polarity bit 11, x bits 10..0; VECT_BASE_X (3): polarity and
    base x for VECT_12 (4) / VECT_8 (5), whose bits mark events at base x + bit, each advancing the
    base by 12 / 8. Events with the same (t, y, p) become vectors; TIME_HIGH repeats as a
    keep-alive, some TIME_LOW words are preceded by a later one that no event uses (the time base
    is what the last TIME_LOW says, not the largest), and an EXT_TRIGGER (0xA) and an OTHERS (0xE)
    word are thrown in."""
    words, cur_high, cur_low, cur_y, i = [], None, None, None, 0
    while i < len(t):
        ti, yi, pi = int(t[i]), int(y[i]), int(p[i])
        j = i
        while j < len(t) and (int(t[j]), int(y[j]), int(p[j])) == (ti, yi, pi):
            j += 1
        high, low = (ti >> 12) & 0xFFF, ti & 0xFFF
        if high != cur_high or i % 7 == 0:
            words.append((0x8 << 12) | high)
            cur_high, cur_low = high, None
        if low != cur_low:
            if i % 5 == 0:  # a TIME_LOW ahead of time, at once replaced: real sensors send such pairs
                words.append((0x6 << 12) | min(low + 11, 0xFFF))
            words.append((0x6 << 12) | low)
            cur_low = low
        if yi != cur_y:
            words.append(yi)
            cur_y = yi
        xs = sorted(int(v) for v in x[i:j])
        if len(xs) == 1:
            words.append((0x2 << 12) | (pi << 11) | xs[0])
        else:
            base, wide = xs[0], True
            words.append((0x3 << 12) | (pi << 11) | base)
            while base <= xs[-1]:
                n = 12 if wide else 8
                words.append(((0x4 if wide else 0x5) << 12) | sum(1 << b for b in range(n) if base + b in xs))
                base, wide = base + n, not wide
        if i == 3:
            words += [(0xA << 12) | 1, 0xE << 12]
        i = j
    return np.array(words, "<u2")


def _events(n: int, t0: int, span: int, seed: int = 0):
    """n random events plus a 20-pixel run on one row at one time (vectors in EVT 3.0), ordered by
    (t, y, p, x) so that equal (t, y, p) are neighbours."""
    g = np.random.default_rng(seed)
    t = np.r_[g.integers(t0, t0 + span, n), np.full(20, t0 + span // 2)]
    x = np.r_[g.integers(0, W, n), np.arange(30, 50)]
    y = np.r_[g.integers(0, H, n), np.full(20, 7)]
    p = np.r_[g.integers(0, 2, n), np.ones(20, int)]
    o = np.lexsort((x, p, y, t))
    return t[o].astype(np.int64), x[o], y[o], p[o]


def _write(path, header: bytes, words: np.ndarray):
    path.write_bytes(header + words.tobytes())
    return path


def _check_exact(rec, t, x, y, p, width=W, height=H):
    ev = rec.events
    assert (ev.width, ev.height) == (width, height) and len(ev) == len(t)
    assert np.array_equal(ev.x, x) and np.array_equal(ev.y, y) and np.array_equal(ev.p, 2 * p - 1)
    assert np.array_equal(ev.t, (t - t[0]).astype(np.float64) * 1e-6)
    assert rec.time_origin_s == t[0] * 1e-6


# ------------------------------------------------------------------------------------- (a) spec-written files
def test_evt2_file_written_from_the_specification_reads_back_exactly(tmp_path):
    _needs("faery")
    t, x, y, p = _events(400, 5_000_000, 200_000)
    path = _write(tmp_path / "rec.raw", _header("2.0"), _evt2_words(t, x, y, p, trigger_after=10))
    assert detect_format(path) == "prophesee"
    rec = read_recording(path)
    _check_exact(rec, t, x, y, p)
    assert rec.extra["encoding"] == "EVT 2.0" and "geometry" in rec.extra["sensor_size_from"]


def test_evt3_file_written_from_the_specification_reads_back_exactly(tmp_path):
    _needs("evt3")
    # the 24-bit time base wraps at 2^24 us inside the recording
    t, x, y, p = _events(400, (1 << 24) - 100_000, 200_000, seed=1)
    path = _write(tmp_path / "rec.raw", _header("3.0"), _evt3_words(t, x, y, p))
    rec = read_recording(path)
    _check_exact(rec, t, x, y, p)
    assert rec.extra["encoding"] == "EVT 3.0"


def test_legacy_header_gets_the_sensor_of_its_camera_plugin(tmp_path):
    _needs("faery")
    t, x, y, p = _events(50, 1000, 10_000)
    hdr = _header("2.0", size=None, end=False, lines=["% plugin_name hal_plugin_gen3_fx3", "% system_ID 21"])
    rec = read_recording(_write(tmp_path / "old.raw", hdr, _evt2_words(t, x, y, p)))
    _check_exact(rec, t, x, y, p, 640, 480)
    assert rec.extra["camera_model"] == "hal_plugin_gen3_fx3"


@pytest.mark.parametrize("event_type", [0x0C, 0x00])  # CD events (Metavision), 2D events (Gen1, N-CARS)
def test_dat_file_written_from_the_specification_reads_back_exactly(tmp_path, event_type):
    _needs("faery")
    t, x, y, p = _events(200, 70_000, 50_000, seed=2)
    # DAT: '%' header, then event type and size (8) bytes, then per event a little-endian uint32
    # timestamp (us) and a uint32 with x in bits 0..13, y in bits 14..27, polarity in bits 28..31
    body = np.zeros(len(t), [("t", "<u4"), ("w", "<u4")])
    body["t"] = t
    body["w"] = x | (y << 14) | (p << 28)
    head = f"% Date 2024-01-01 00:00:00\n% Version 2\n% Width {W}\n% Height {H}\n".encode()
    path = tmp_path / "rec.dat"
    path.write_bytes(head + bytes([event_type, 8]) + body.tobytes())
    assert detect_format(path) == "prophesee"
    _check_exact(read_recording(path), t, x, y, p)
    path.write_bytes(head + bytes([0x0E, 8]) + body.tobytes())  # trigger events only
    e = _err(read_recording, path)
    assert e.where.endswith("rec.dat") and e.field == "event type"


def test_missing_decoder_names_the_extra(tmp_path, monkeypatch):
    t, x, y, p = _events(10, 1000, 1000)
    path = _write(tmp_path / "rec.raw", _header("3.0"), _evt3_words(t, x, y, p))
    monkeypatch.setitem(sys.modules, "evt3", None)  # import evt3 now fails as if it were absent
    with pytest.raises(MissingDependencyError, match=r"fastev\[prophesee\]"):
        read_recording(path)


# ------------------------------------------------------------------------------------ (b) the real samples
@pytest.mark.shared
@pytest.mark.parametrize(
    "path, count, size, t0_us, span_us",
    [
        (EVT2_SAMPLE, 539_481, (640, 480), 1_317_888, 50_000),
        (EVT3_SAMPLE, 219_596, (1280, 720), 11_718_656, 8_801),
    ],
)
def test_real_samples_convert_to_scenes(tmp_path, path, count, size, t0_us, span_us):
    if not path.is_file():
        pytest.skip(f"{path} absent (set FASTEV_TEST_DATA to the folder of test recordings)")
    _needs("faery" if "evt2" in path.name else "evt3")
    convert(path, tmp_path / "scene", progress=False)
    sc = Scene.load(tmp_path / "scene")
    ev = sc.events
    assert len(ev) == count and (ev.width, ev.height) == size and sc.trajectory is None
    assert round(ev.t[-1] * 1e6) == span_us and sc.meta.extra["time_origin_s"] == t0_us * 1e-6
    assert sc.meta.extra["intrinsics"] == "nominal" and "plugin" in sc.meta.extra["sensor_size_from"]


# --------------------------------------------------------------------------------------------- (c) bad input
def test_truncated_files_are_refused(tmp_path):
    _needs("faery")
    _needs("evt3")
    t, x, y, p = _events(100, 1000, 20_000)
    hdr2, hdr3 = _header("2.0"), _header("3.0")
    whole2 = hdr2 + _evt2_words(t, x, y, p).tobytes()
    whole3 = hdr3 + _evt3_words(t, x, y, p).tobytes()
    # cut mid-stream, inside a word (the decoders would hand back the events before the cut)
    for name, data in (("cut2.raw", whole2[: len(hdr2) + 4 * 60 + 3]), ("cut3.raw", whole3[: len(hdr3) + 2 * 90 + 1])):
        (tmp_path / name).write_bytes(data)
        e = _err(read_recording, tmp_path / name)
        assert e.where.endswith(name) and e.field == "file" and "mid-word" in e.got
    (tmp_path / "cuthdr.raw").write_bytes(whole3[:30])
    e = _err(read_recording, tmp_path / "cuthdr.raw")
    assert e.where.endswith("cuthdr.raw") and e.field == "header"


@pytest.mark.parametrize(
    "lines, got",
    [
        (["% evt 2.1", "% format EVT21;height=48;width=64"], "2.1"),
        (["% evt 9.9"], "9.9"),
        (["% geometry 64x48"], "no '% evt'"),
    ],
)
def test_other_encodings_are_refused(tmp_path, lines, got):
    path = tmp_path / "enc.raw"
    path.write_bytes(("\n".join(lines) + "\n% end\n").encode() + bytes(64))
    assert detect_format(path) == "prophesee"
    e = _err(read_recording, path)
    assert e.where.endswith("enc.raw") and e.field == "encoding" and got in e.got


def test_header_without_size_needs_width_and_height(tmp_path):
    _needs("evt3")
    t, x, y, p = _events(50, 1000, 10_000)
    path = _write(tmp_path / "nosize.raw", _header("3.0", size=None), _evt3_words(t, x, y, p))
    e = _err(read_recording, path)
    assert e.where.endswith("nosize.raw") and e.field == "sensor size" and "--width" in e.expected
    _check_exact(read_recording(path, options=ReadOptions(width=W, height=H)), t, x, y, p)
    e = _err(read_recording, path, options=ReadOptions(width=W // 2, height=H))
    assert e.field == "x" and "--width" in e.expected


def test_empty_recordings_are_refused(tmp_path):
    _needs("evt3")
    (tmp_path / "empty.raw").write_bytes(_header("3.0"))
    e = _err(read_recording, tmp_path / "empty.raw")
    assert e.where.endswith("empty.raw") and e.field == "events"
    # time words only: a stream, but no change-detection event in it
    _write(tmp_path / "idle.raw", _header("3.0"), np.array([0x8001, 0x6005, 0x8001], "<u2"))
    e = _err(read_recording, tmp_path / "idle.raw")
    assert e.where.endswith("idle.raw") and e.field == "events" and "3 EVT 3.0 words" in e.got


def test_data_that_faery_would_read_as_header_is_refused(tmp_path):
    _needs("faery")
    # after '% end' the first word (an EVT_TIME_HIGH) starts with the bytes '%' '\n'
    words = np.array([0x80000A25, (1 << 28) | (3 << 11) | 4], "<u4")
    e = _err(read_recording, _write(tmp_path / "pct.raw", _header("2.0"), words))
    assert e.where.endswith("pct.raw") and e.field == "header"


# ------------------------------------------------------------------------------------ (d) convert -> inspect
def test_cli_convert_and_inspect_a_raw_recording(tmp_path, capsys):
    _needs("evt3")
    t, x, y, p = _events(300, 2_000_000, 100_000, seed=3)
    raw = _write(tmp_path / "rec.raw", _header("3.0"), _evt3_words(t, x, y, p))
    (tmp_path / "poses.txt").write_text(f"{t[0] * 1e-6 - 0.01} 0 0 0 0 0 0 1\n{t[-1] * 1e-6 + 0.01} 0 0 1 0 0 0 1\n")
    assert main(["convert", str(raw), str(tmp_path / "scene"), "--poses", str(tmp_path / "poses.txt"), "--quiet"]) == 0
    assert main(["convert", str(raw), str(tmp_path / "events_only"), "--quiet"]) == 0
    capsys.readouterr()
    for target, poses in ((raw, None), (tmp_path / "scene", 2), (tmp_path / "events_only", None)):
        assert main(["inspect", str(target), "--json", "--no-image"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert info["events"] == len(t) and info["resolution"] == [W, H]
        assert (info["poses"] or {}).get("count") == poses
    assert main(["inspect", str(raw)]) == 0 and not list(tmp_path.glob("*.png"))
    # a bad recording: status 2, an error naming the file, nothing written
    (tmp_path / "cut.raw").write_bytes(raw.read_bytes()[:-1])
    assert main(["convert", str(tmp_path / "cut.raw"), str(tmp_path / "bad"), "--quiet"]) == 2
    assert "cut.raw" in capsys.readouterr().err and not (tmp_path / "bad").exists()
