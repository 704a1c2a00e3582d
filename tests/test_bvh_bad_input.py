"""Malformed BVH input (issue 7, BVH part): each case must raise GeoanimError with
a one-line message saying what is wrong, and the CLI must exit 2 with exactly
one ``geoanim: error:`` line and no traceback."""

import time

import numpy as np
import pytest

from geoanim.io.bvh import MAX_JOINTS, read_bvh, write_bvh
from geoanim.errors import GeoanimError, set_quiet

from conftest import run_cli

GOOD = (b"HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n"
        b"  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        b"  JOINT Spine\n  {\n    OFFSET 0 1 0\n    CHANNELS 3 Zrotation Xrotation Yrotation\n"
        b"    End Site\n    {\n      OFFSET 0 1 0\n    }\n  }\n}\n"
        b"MOTION\nFrames: 2\nFrame Time: 0.1\n"
        b"0 0 0 0 0 0 0 0 0\n1 2 3 4 5 6 7 8 9\n")


def _sub(old: bytes, new: bytes) -> bytes:
    assert old in GOOD
    return GOOD.replace(old, new, 1)


def _deep(depth: int) -> bytes:
    parts = [b"HIERARCHY\n"]
    for i in range(depth):
        parts.append(b"%s j%d {\nOFFSET 0 1 0\n" % (b"ROOT" if i == 0 else b"JOINT", i))
    parts.append(b"}\n" * depth)
    parts.append(b"MOTION\nFrames: 1\nFrame Time: 0.1\n\n")
    return b"".join(parts)


# (id, file bytes, a regex the message must contain)
CASES = [
    ("empty", b"", "empty file"),
    ("blank", b" \r\n\t\n", "empty file"),
    ("not-bvh", b"HIERARCHYX\nROOT a\n", "starts with HIERARCHY"),
    ("no-motion", GOOD.split(b"MOTION")[0], "MOTION"),
    ("no-root", b"HIERARCHY\nMOTION\nFrames: 0\nFrame Time: 1\n", "no ROOT"),
    ("no-frames", _sub(b"Frames: 2\n", b""), "missing 'Frames:'"),
    ("frames-text", _sub(b"Frames: 2", b"Frames: two"), "Frames: 'two' is not a whole number"),
    ("frames-float", _sub(b"Frames: 2", b"Frames: 2.5"), "not a whole number"),
    ("frames-negative", _sub(b"Frames: 2", b"Frames: -2"), "negative"),
    ("frames-no-value", _sub(b"Frames: 2", b"Frames:"), "has no value"),
    ("no-frame-time", _sub(b"Frame Time: 0.1\n", b""), "missing 'Frame Time:'"),
    ("frame-time-text", _sub(b"Frame Time: 0.1", b"Frame Time: fast"), "not a number"),
    ("frame-time-zero", _sub(b"Frame Time: 0.1", b"Frame Time: 0"), "not a positive number"),
    ("frame-time-negative", _sub(b"Frame Time: 0.1", b"Frame Time: -0.1"), "not a positive number"),
    ("frame-time-nan", _sub(b"Frame Time: 0.1", b"Frame Time: nan"), "not a positive number"),
    ("frame-time-tiny", _sub(b"Frame Time: 0.1", b"Frame Time: 1e-320"), "too small"),
    ("fewer-numbers", _sub(b"7 8 9\n", b"7 8\n"), "not a whole number of frames"),
    ("more-numbers", _sub(b"7 8 9\n", b"7 8 9 10\n"), "not a whole number of frames"),
    ("missing-line", _sub(b"1 2 3 4 5 6 7 8 9\n", b""), "Frames: 2 but the MOTION data holds 1"),
    ("extra-line", GOOD + b"1 1 1 1 1 1 1 1 1\n", "Frames: 2 but the MOTION data holds 3"),
    ("nan-value", _sub(b"1 2 3 4", b"1 2 nan 4"), "not a finite number"),
    ("inf-value", _sub(b"1 2 3 4", b"1 2 -inf 4"), "not a finite number"),
    ("text-value", _sub(b"1 2 3 4", b"1 2 x 4"), r"'x' is not a number \(line 20\)"),
    ("comma-value", _sub(b"1 2 3 4", b"1 2,5 3 4"), "'2,5' is not a number"),
    ("offset-text", _sub(b"OFFSET 0 1 0\n    CHANNELS", b"OFFSET 0 a 0\n    CHANNELS"),
     r"OFFSET of 'Spine': 'a' is not a number \(line 8\)"),
    ("offset-nan", _sub(b"OFFSET 0 0 0", b"OFFSET 0 nan 0"), "not a finite number"),
    ("offset-short", _sub(b"OFFSET 0 0 0", b"OFFSET 0 0"), "not a number"),
    ("no-offset", _sub(b"  OFFSET 0 0 0\n", b""), "has no OFFSET"),
    ("unknown-channel", _sub(b"Zrotation Xrotation Yrotation\n", b"Zrotation Xrotation Wrotation\n"),
     r"unknown channel name 'Wrotation' \(line 5\)"),
    ("scale-channel", _sub(b"Zrotation Xrotation Yrotation\n", b"Zrotation Xrotation Xscale\n"),
     "unknown channel name 'Xscale'"),
    ("channels-too-few-names", _sub(b"CHANNELS 3 Zrotation", b"CHANNELS 4 Zrotation"),
     "CHANNELS 4 lists only 3 channel names"),
    ("channels-too-many-names", _sub(b"CHANNELS 3 Zrotation", b"CHANNELS 2 Zrotation"),
     "CHANNELS 2 is followed by more channel names"),
    ("channels-count-text", _sub(b"CHANNELS 3", b"CHANNELS three"), "not an integer"),
    ("channels-count-huge", _sub(b"CHANNELS 3", b"CHANNELS 99999999"), "0 to 6 channels"),
    ("channel-repeated", _sub(b"Zrotation Xrotation Yrotation", b"Zrotation Xrotation Zrotation"),
     "channel Zrotation repeated"),
    ("duplicate-name", _sub(b"JOINT Spine", b"JOINT Hips"), "duplicate joint name 'Hips'"),
    ("missing-close", _sub(b"  }\n}\nMOTION", b"  }\nMOTION"), "not closed before MOTION"),
    ("extra-close", _sub(b"}\nMOTION", b"}\n}\nMOTION"), "unbalanced braces"),
    ("extra-open", _sub(b"  JOINT Spine\n  {\n", b"  JOINT Spine\n  {\n  {\n"), "unexpected '{'"),
    ("no-open", _sub(b"ROOT Hips\n{\n", b"ROOT Hips\n"), "expected '{' after ROOT 'Hips'"),
    ("end-site-open", _sub(b"End Site\n    {\n", b"End Site\n"), "expected '{' after End Site"),
    ("end-without-site", _sub(b"End Site", b"End Sight"), "expected 'End Site'"),
    ("end-site-junk", _sub(b"      OFFSET 0 1 0\n", b"      OFFSET 0 1 0\n CHANNELS 1 Xrotation\n"),
     "inside End Site"),
    ("junk-in-joint", _sub(b"    CHANNELS 3", b"    BANANA\n    CHANNELS 3"), "unexpected 'BANANA'"),
    ("two-channels", _sub(b"    OFFSET 0 1 0\n", b"    OFFSET 0 1 0\n    CHANNELS 0\n"), "two CHANNELS"),
    ("two-offsets", _sub(b"    OFFSET 0 1 0\n", b"    OFFSET 0 1 0\n    OFFSET 0 1 0\n"), "two OFFSETs"),
    ("unnamed-joint", _sub(b"JOINT Spine\n  {", b"JOINT {"), "JOINT without a name"),
    ("truncated-hierarchy", GOOD[:60], "unexpected end of file"),
    ("junk-after-hierarchy", _sub(b"}\nMOTION", b"}\nBANANA\nMOTION"), "expected MOTION"),
    ("data-without-channels",
     b"HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 1\nFrame Time: 1\n1 2 3\n",
     "no channels"),
    ("too-many-joints", _deep(MAX_JOINTS + 5), f"more than {MAX_JOINTS} joints"),
    ("deep-unclosed", _deep(20_000).replace(b"}\n" * 20_000, b"}\n" * 10), "joints|not closed"),
    ("huge-frames", _sub(b"Frames: 2", b"Frames: 999999999999"), "Frames: 999999999999 but"),
    ("huge-frames-one-line", b" ".join(_sub(b"Frames: 2", b"Frames: 99999999999999999999").split()),
     "but the MOTION data holds 2 frames"),
    ("name-too-long", b"HIERARCHY\nROOT " + b"a " * 1_000_000 + b"\n{", "more than 64 words"),
    ("no-channels-huge-frames",
     b"HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 999999999999\nFrame Time: 1\n",
     "too many"),
    ("many-end-sites", b"HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n" + b"End Site { OFFSET 0 0 0 }\n" * 10_001,
     "more than 10000 End Sites"),
    ("binary-garbage", b"HIERARCHY\n\x00\xff\xfe{}}}", "expected ROOT"),
    # finite but so large that forward kinematics would overflow
    ("huge-offset", _sub(b"OFFSET 0 1 0\n    CHANNELS", b"OFFSET 0 1e308 0\n    CHANNELS"),
     "joint offsets: value 1e\\+308 is out of range"),
    ("huge-end-site", _sub(b"      OFFSET 0 1 0", b"      OFFSET 0 -3e200 0"), "End Site offset: value -3e\\+200"),
    ("huge-translation", _sub(b"1 2 3 4", b"1 2e300 3 4"), "translations: value 2e\\+300 is out of range"),
]


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)
    yield
    set_quiet(False)


@pytest.mark.parametrize("data,pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_raises(data, pattern):
    with pytest.raises(GeoanimError, match=pattern) as e:
        read_bvh(data, "bad.bvh")
    msg = str(e.value)
    assert "\n" not in msg and "bad.bvh" in msg and len(msg) < 300


def test_good_base_reads():
    """The cases above are one edit away from a file that reads."""
    clip = read_bvh(GOOD, "good.bvh")
    assert clip.frames == 2 and clip.joints == 2


def test_huge_single_line_fails_fast():
    # 50 MB of one token on one line after HIERARCHY: refused without quadratic work
    data = b"HIERARCHY " + b"A" * 50_000_000
    t = time.perf_counter()
    with pytest.raises(GeoanimError, match="expected ROOT"):
        read_bvh(data, "huge.bvh")
    assert time.perf_counter() - t < 10
    # 50 MB of numbers on one line whose count does not fit the channels: refused
    head = b" ".join(GOOD.split(b"MOTION")[0].split()) + b" MOTION Frames: 5000000 Frame Time: 0.1 "
    data = head + b"1.234567 " * 5_600_000 + b"1"
    assert len(data) > 50_000_000
    t = time.perf_counter()
    with pytest.raises(GeoanimError, match="not a whole number of frames"):
        read_bvh(data, "huge.bvh")
    assert time.perf_counter() - t < 10


def test_huge_declared_frames_do_not_allocate():
    data = _sub(b"Frames: 2", b"Frames: 1000000000000")
    with pytest.raises(GeoanimError, match="holds 2 frames"):
        read_bvh(data, "big.bvh")


def test_random_mutations_never_escape():
    """Deterministic fuzz: 2000 random edits (deletions, insertions of BVH-ish
    bytes, truncations, duplicated spans) of a good file either read (and then
    write and read back) or raise GeoanimError with a one-line message."""
    rng = np.random.default_rng(7)
    alphabet = b"{} \n\t\r0123456789.-+eEnaiXYZpositionrtROOTJOINTEndSite:MOTIONFrames"
    read = refused = 0
    for _ in range(2000):
        d = bytearray(GOOD)
        for _ in range(int(rng.integers(1, 4))):
            if not d:
                break
            op, k = int(rng.integers(0, 4)), int(rng.integers(0, len(d)))
            if op == 0:
                del d[k]
            elif op == 1:
                d[k:k] = alphabet[int(rng.integers(0, len(alphabet)))].to_bytes(1, "little")
            elif op == 2:
                del d[k:]
            else:
                m = int(rng.integers(0, len(d)))
                d[k:k] = d[m:m + int(rng.integers(1, 20))]
        try:
            clip = read_bvh(bytes(d), "f.bvh")
        except GeoanimError as e:
            assert "\n" not in str(e)
            refused += 1
            continue
        back = read_bvh(write_bvh(clip), "g.bvh")
        assert back.frames == clip.frames and back.joints == clip.joints
        read += 1
    assert read > 20 and refused > 1000


CLI_CASES = ["empty", "no-motion", "frames-text", "frame-time-zero", "fewer-numbers", "nan-value",
             "unknown-channel", "channels-too-few-names", "duplicate-name", "missing-close",
             "too-many-joints", "huge-frames"]


def test_bad_input_cli(tmp_path):
    """Through ``geoanim info``: one run with every case (one error line each),
    then single runs for the exit status and the one-line rule."""
    paths = []
    by_id = {c[0]: c[1] for c in CASES}
    for cid in CLI_CASES:
        p = tmp_path / f"{cid}.bvh"
        p.write_bytes(by_id[cid])
        paths.append(p)
    r = run_cli("info", *paths)
    err = r.stderr.decode(errors="replace")
    assert r.returncode == 2, err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == len(paths), err
    for p, line in zip(paths, lines):
        assert line.startswith(f"geoanim: error: {p}: "), line
    for p in paths[:3]:
        r = run_cli("info", p)
        err = r.stderr.decode(errors="replace")
        assert r.returncode == 2
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].startswith("geoanim: error: "), err
        assert "Traceback" not in err
