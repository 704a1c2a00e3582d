"""The C reader src/libgeoanim (a second implementation of docs/format.md, version 3.0).

The library is built with its Makefile in a temporary copy of src/libgeoanim.  The
tests

* compare ``geoanim-dump`` with a model of the specification written in Python
  (tests/libgeoanim_writer.py, which also writes the test containers) on a fixed
  3-joint clip and on random valid clips, with and without zlib;
* check the closed form of spec 5 as implemented in C against an integration of
  the free rigid body;
* check that the refusals of spec 2-4 are made (one message line, exit status 2);
* run the conformance vectors of tests/conformance/ when they exist;
* compare C with the Python reader (``geoanim.open(...).sample``) on containers
  of corpus clips and on mutated containers (both accept or both refuse) when that
  reader and the corpus are available;
* run the fuzz driver built with AddressSanitizer and UBSan on 10 000 mutated
  containers.

Without a C compiler (or make) the tests skip, and the fuzz test skips when the
compiler has no sanitizer runtime; with ``GEOANIM_REQUIRE_CKERNEL=1`` those are
failures too.  A failed build is always a failure.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import random
import shutil
import struct
import subprocess
import sys
import zlib

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import libgeoanim_writer as gw  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
SRC = ROOT / "src" / "libgeoanim"
CONFORMANCE = ROOT / "tests" / "conformance"
CORPUS = pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus")).resolve()
REQUIRE = os.environ.get("GEOANIM_REQUIRE_CKERNEL") == "1"


# ---------------------------------------------------------------------------
# build
# ---------------------------------------------------------------------------

def _unavailable(reason):
    if REQUIRE:
        pytest.fail(f"{reason} (GEOANIM_REQUIRE_CKERNEL=1)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """The folder of the built library: a temporary copy of src/libgeoanim after
    ``make`` (and ``make fuzz`` when the sanitizers link)."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None or shutil.which("make") is None:
        _unavailable("no C compiler (cc/gcc) or no make found: the C reader is not built")
    d = tmp_path_factory.mktemp("libgeoanim")
    for p in SRC.iterdir():
        if p.suffix in (".c", ".h") or p.name == "Makefile":
            shutil.copy(p, d / p.name)
    r = subprocess.run(["make", "-C", str(d), f"CC={cc}"], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.fail(f"make -C src/libgeoanim failed:\n{r.stdout}\n{r.stderr}")
    return d


SANFLAGS = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]


@pytest.fixture(scope="module")
def fuzz_binary(build):
    """geoanim-fuzz built by ``make fuzz``.  Skips when the compiler cannot link a
    program with AddressSanitizer and UBSan at all (no sanitizer runtime)."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    probe = build / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    r = subprocess.run([cc] + SANFLAGS + [str(probe), "-o", str(build / "probe")], capture_output=True, text=True)
    if r.returncode != 0:
        _unavailable(f"{cc} cannot link with {' '.join(SANFLAGS)} (no sanitizer runtime):\n{r.stderr}")
    r = subprocess.run(["make", "-C", str(build), f"CC={cc}", "fuzz"], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.fail(f"make fuzz (ASan/UBSan) failed:\n{r.stdout}\n{r.stderr}")
    return build / "geoanim-fuzz"


def dump(build, path, times):
    """``(rotations, translations, scales)`` from geoanim-dump: lists over times of
    lists over joints of tuples."""
    r = subprocess.run([str(build / "geoanim-dump"), str(path)] + [repr(float(t)) for t in times],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    rows = [line.split() for line in r.stdout.splitlines()]
    J = len(rows) // len(times)
    assert J * len(times) == len(rows)
    rot, tr, sc = [], [], []
    for m, t in enumerate(times):
        block = rows[m * J:(m + 1) * J]
        for j, row in enumerate(block):
            assert len(row) == 12
            assert float(row[0]) == float(t) and int(row[1]) == j
        rot.append([tuple(map(float, row[2:6])) for row in block])
        tr.append([tuple(map(float, row[6:9])) for row in block])
        sc.append([tuple(map(float, row[9:12])) for row in block])
    return rot, tr, sc


def refusal(build, path):
    """The message of geoanim-dump refusing ``path`` (asserts exit status 2 and one
    line ``geoanim-dump: error: PATH: message``)."""
    r = subprocess.run([str(build / "geoanim-dump"), str(path), "0"], capture_output=True, text=True)
    lines = r.stderr.splitlines()
    assert r.returncode == 2, (r.returncode, r.stdout[:200], r.stderr)
    assert r.stdout == ""
    assert len(lines) == 1, lines
    prefix = f"geoanim-dump: error: {path}: "
    assert lines[0].startswith(prefix), lines
    return lines[0][len(prefix):]


def spec_times(spec, rng, n=12):
    dur = (spec.F - 1) / spec.fps
    ts = [0.0, dur, -1.0, dur + 3.0, 1e300, -1e300, dur / 2]
    for kl in spec.lists:
        ts += [f / spec.fps for f in gw.list_frames(kl)[:6]]
    ts += [rng.uniform(-0.1, dur + 0.1) for _ in range(n)]
    return ts


def assert_matches_model(build, spec, path, times, tol=1e-12):
    rot, tr, sc = dump(build, path, times)
    model = gw.Model(spec)
    for m, t in enumerate(times):
        er, et, es = model.sample(t)
        for j in range(spec.J):
            assert gw.precise_angle(rot[m][j], er[j]) <= 1e-9, (t, j, rot[m][j], er[j])
            for a, b in zip(rot[m][j], er[j]):
                assert abs(a - b) <= tol, (t, j, rot[m][j], er[j])
            for a, b in zip(tr[m][j], et[j]):
                assert abs(a - b) <= tol * max(1.0, abs(b)), (t, j, tr[m][j], et[j])
            for a, b in zip(sc[m][j], es[j]):
                assert abs(a - b) <= tol * max(1.0, abs(b)), (t, j, sc[m][j], es[j])


# ---------------------------------------------------------------------------
# valid containers against the model
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("compression", [0, 1])
def test_three_joint_clip(build, tmp_path, compression):
    spec = gw.three_joint_spec()
    p = tmp_path / "three.geoanim"
    p.write_bytes(spec.file(compression=compression))
    times = spec_times(spec, random.Random(1), 40)
    assert_matches_model(build, spec, p, times)
    rot, tr, sc = dump(build, p, [0.0])
    # the leaf takes its rest rotation and translation (mode 2); the spine's constant translation
    assert rot[0][2] == (0.8, 0.0, 0.6, 0.0) and tr[0][2] == (0.0, 1.0, 0.0)
    assert tr[0][1] == (0.0, 1.5, 0.0)
    info = subprocess.run([str(build / "geoanim-dump"), "--info", str(p)], capture_output=True,
                          text=True, check=True).stdout.splitlines()
    assert info[:5] == ["joints 3", "frames 31", "fps 30", "duration 1", "scale 1"]
    assert info[5:7] == ["animations 1", "animation 0 "]
    assert info[7:] == ["joint 0 -1 root", "joint 1 0 spine", "joint 2 1 head"]


def test_zlib_and_none_give_the_same_bits(build, tmp_path):
    spec = gw.three_joint_spec()
    times = spec_times(spec, random.Random(2), 30)
    outs = []
    for comp in (0, 1):
        p = tmp_path / f"c{comp}.geoanim"
        p.write_bytes(spec.file(compression=comp))
        outs.append(subprocess.run([str(build / "geoanim-dump"), str(p)] + [repr(t) for t in times],
                                   capture_output=True, check=True).stdout)
    assert outs[0] == outs[1]
    # every zlib level and strategy (stored, fixed and dynamic Huffman blocks)
    payload = spec.payload()
    for level in (0, 1, 6, 9):
        for strategy in (zlib.Z_DEFAULT_STRATEGY, zlib.Z_FIXED, zlib.Z_HUFFMAN_ONLY, zlib.Z_RLE):
            c = zlib.compressobj(level, zlib.DEFLATED, 15, 9, strategy)
            stored = c.compress(payload) + c.flush()
            p = tmp_path / f"z{level}{strategy}.geoanim"
            p.write_bytes(gw.container(payload, compression=1, stored=stored))
            out = subprocess.run([str(build / "geoanim-dump"), str(p)] + [repr(t) for t in times],
                                 capture_output=True, check=True).stdout
            assert out == outs[0], (level, strategy)


def test_random_clips_match_the_model(build, tmp_path):
    rng = random.Random(20240601)
    for i in range(150):
        spec = gw.random_spec(rng)
        p = tmp_path / f"r{i}.geoanim"
        p.write_bytes(spec.file(compression=rng.randrange(2), minor=rng.choice([0, 0, 1, 65535])))
        assert_matches_model(build, spec, p, spec_times(spec, rng, 8))


def test_large_clip_and_uniform_lists(build, tmp_path):
    """65 joints, 2000 frames, uniform and non-uniform lists; zero-bit tracks."""
    rng = random.Random(5)
    spec = gw.random_spec(rng, J=65, F=2000)
    spec.lists.append(gw.KeyList(dmin=1, dbits=0, codes=[0] * 1999))
    spec.rots[3] = gw.random_rot_track(rng, spec.lists, len(spec.lists) - 1)
    spec.rots[4] = gw.random_rot_track(rng, spec.lists, len(spec.lists) - 1)
    spec.rots[4].widths = [(0, 0, 0)] * 125
    spec.rots[4].s = [(0, 0, 0)] * 1999
    spec.trans[5] = gw.random_vec_track(rng, spec.lists, len(spec.lists) - 1)
    spec.trans[5].bits = (0, 0, 0)
    spec.trans[5].u = [(0, 0, 0)] * 2000
    p = tmp_path / "large.geoanim"
    p.write_bytes(spec.file(compression=1))
    assert_matches_model(build, spec, p, spec_times(spec, rng, 20), tol=1e-10)


def test_one_frame_clip(build, tmp_path):
    spec = gw.random_spec(random.Random(9), J=3, F=1)
    p = tmp_path / "one.geoanim"
    p.write_bytes(spec.file())
    assert_matches_model(build, spec, p, [0.0, -5.0, 5.0, 1e300])


# ---------------------------------------------------------------------------
# the metric exponential against the free rigid body
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("metric", [(1.0, 1.0), (2.5, 2.5), (0.2, 0.2), (3.0, 1.0), (0.1, 1.0),
                                    (1.0, 7.0), (1.0, 0.4)])
@pytest.mark.parametrize("side", [0, 1])
def test_exponential_is_the_geodesic(build, tmp_path, metric, side):
    """C's pose inside a segment, EXP(q_0, u v_0), equals the point at time u of the
    geodesic from q_0 with velocity v_0 integrated from Euler's equations."""
    beta, gamma = metric
    rng = random.Random(hash((metric, side)) & 0xFFFF)
    q = gw.random_quat(rng)
    qbits = 31
    i, abc = gw.quantize_quat(q, qbits)
    vstep = gw.f32(1e-3)
    s = tuple(rng.randrange(-1200, 1200) for _ in range(3))
    spec = gw.ClipSpec(
        fps=10.0, F=11, names=["a"], parents=[-1], rest=[(0, 0, 0, 1, 0, 0, 0, 1, 1, 1)],
        metrics=[(beta, gamma, side)], lists=[gw.KeyList(dmin=10, dbits=0, codes=[0])],
        rots=[gw.RotKeyed(list=0, qbits=qbits, vstep=vstep, i=i, abc=abc, s=[s],
                          widths=[(12, 12, 12)])],
        trans=[(0.0, 0.0, 0.0)])
    p = tmp_path / "g.geoanim"
    p.write_bytes(spec.file())
    us = [0.0, 0.1, 0.37, 0.5, 0.81, 0.999]
    rot, _, _ = dump(build, p, [u * 1.0 for u in us])
    q0 = gw.first_key(qbits, i, abc)
    v = tuple(vstep * c for c in s)
    for m, u in enumerate(us):
        ref = gw.geodesic_rk4(beta, gamma, side, q0, v, u, steps=2000)
        assert gw.precise_angle(rot[m][0], ref) < 1e-9, (u, rot[m][0], ref)


# ---------------------------------------------------------------------------
# refusals
# ---------------------------------------------------------------------------

def _base():
    return gw.three_joint_spec()


def _with_body(spec, tag, body, flags=1):
    secs = [(t, f, body if t == tag else b) for t, f, b in spec.sections()]
    return gw.container(gw.join_payload(secs))


def _edit(**kw):
    """A file of the 3-joint spec with attributes replaced."""
    def make():
        spec = _base()
        for k, v in kw.items():
            setattr(spec, k, v)
        return spec.file()
    return make


def _edit_spec(fn):
    def make():
        spec = _base()
        fn(spec)
        return spec.file()
    return make


def _edit_secs(fn, compression=0):
    def make():
        secs = fn(list(_base().sections()))
        return gw.container(gw.join_payload(secs), compression=compression)
    return make


def _edit_body(tag, fn):
    def make():
        secs = [(t, f, fn(bytearray(b)) if t == tag else b) for t, f, b in _base().sections()]
        return gw.container(gw.join_payload(secs))
    return make


def _edit_file(fn, compression=0):
    def make():
        return bytes(fn(bytearray(_base().file(compression=compression))))
    return make


def _fix_crc(b):
    b[-4:] = struct.pack("<I", zlib.crc32(bytes(b[:-4])))
    return b


def _set(spec, attr, j, value):
    getattr(spec, attr)[j] = value


def _rot_set(j, **kw):
    def fn(spec):
        for k, v in kw.items():
            setattr(spec.rots[j], k, v)
    return _edit_spec(fn)


def _vec_set(attr, j, **kw):
    def fn(spec):
        for k, v in kw.items():
            setattr(getattr(spec, attr)[j], k, v)
    return _edit_spec(fn)


def _payload_file(payload, **kw):
    return lambda: gw.container(payload, **kw)


_P = _base().payload()


def _const_rot_padding():
    """A constant rotation of qbits 5 (17 bits) with bit 23 of its bit string set."""
    spec = _base()
    spec.rots[2] = gw.RotConst(5, 0, (1, 2, 3))
    secs = []
    for t, f, b in spec.sections():
        if t == b"ROTS":
            b = bytearray(b)
            b[3 + 3] |= 0x80        # modes (3 bytes), qbits (1 byte), then 3 bytes of bits
            b = bytes(b)
        secs.append((t, f, b))
    return gw.container(gw.join_payload(secs))

BAD = {
    # spec 2
    "short file": _edit_file(lambda b: b[:35]),
    "empty file": lambda: b"",
    "bad magic": _edit_file(lambda b: _fix_crc(b.__setitem__(0, 0x48) or b)),
    "major 4": lambda: gw.container(_P, major=4),
    "major 0": lambda: gw.container(_P, major=0),
    "trailing byte": _edit_file(lambda b: b + b"\0"),
    "truncated by one byte": _edit_file(lambda b: b[:-1]),
    "S too large": _edit_file(lambda b: _fix_crc(b.__setitem__(slice(16, 24), struct.pack("<Q", 2**64 - 1)) or b)),
    "CRC": lambda: gw.container(_P, crc=zlib.crc32(b"x")),
    "reserved byte": lambda: gw.container(_P, reserved=b"\0\1\0"),
    "compression 2": lambda: gw.container(_P, compression=2, stored=_P),
    "compression 255": lambda: gw.container(_P, compression=255, stored=_P),
    "R != S without compression": lambda: gw.container(_P, R=len(_P) + 1),
    "R above 2^30": lambda: gw.container(_P, compression=1, R=2**30 + 1),
    "zlib: R too large": lambda: gw.container(_P, compression=1, R=len(_P) + 1),
    "zlib: R too small": lambda: gw.container(_P, compression=1, R=len(_P) - 1),
    "zlib: trailing byte after the stream": lambda: gw.container(_P, compression=1, stored=zlib.compress(_P) + b"\0"),
    "zlib: Adler-32": lambda: gw.container(_P, compression=1, stored=zlib.compress(_P)[:-1] + bytes([zlib.compress(_P)[-1] ^ 1])),
    "zlib: truncated stream": lambda: gw.container(_P, compression=1, stored=zlib.compress(_P)[:-5], R=len(_P)),
    "zlib: no Adler-32": lambda: gw.container(_P, compression=1, stored=zlib.compress(_P)[:-4]),
    "zlib: preset dictionary": lambda: gw.container(_P, compression=1, stored=b"\x78\xbb" + zlib.compress(_P)[2:]),
    "zlib: raw deflate": lambda: gw.container(_P, compression=1, stored=zlib.compress(_P)[2:-4]),
    "zlib: gzip wrapper": lambda: gw.container(_P, compression=1, stored=__import__("gzip").compress(_P)),
    "zlib: block type 3": lambda: gw.container(_P, compression=1, stored=b"\x78\x01\x07" + b"\0" * 8),
    "zlib: stored LEN != ~NLEN": lambda: gw.container(b"abc", compression=1, stored=b"\x78\x01\x01\x03\x00\xfc\xfe" + b"abc" + struct.pack(">I", zlib.adler32(b"abc"))),
    "zlib: distance before the start": lambda: gw.container(b"aaaa", compression=1, stored=b"\x78\x01" + bytes([0x63, 0x00, 0x02, 0x00]) + struct.pack(">I", zlib.adler32(b"aaaa"))),
    # spec 3: sections
    "empty payload": _payload_file(b""),
    "section header overruns": _payload_file(_P + b"\0" * 10),
    "section body overruns": _payload_file(_P + gw.section(b"ZZZZ", b"", False)[:8] + struct.pack("<Q", 1)),
    "duplicate XTRA": _edit_secs(lambda s: s + [(b"XTRA", 0, b"{}")]),
    "duplicate HEAD": _edit_secs(lambda s: s + [s[0]]),
    "duplicate unknown optional": _edit_secs(lambda s: s + [(b"ZZZZ", 0, b""), (b"ZZZZ", 0, b"x")]),
    "unknown required": _edit_secs(lambda s: s + [(b"ZZZZ", 1, b"")]),
    "HEAD not required": _edit_secs(lambda s: [(t, 0 if t == b"HEAD" else f, b) for t, f, b in s]),
    "TRAN not required": _edit_secs(lambda s: [(t, 0 if t == b"TRAN" else f, b) for t, f, b in s]),
    "XTRA required": _edit_secs(lambda s: [(t, 1 if t == b"XTRA" else f, b) for t, f, b in s]),
    "flag bit 1": _edit_secs(lambda s: [(t, 3 if t == b"KEYS" else f, b) for t, f, b in s]),
    "flag bit 31 of an unknown required section": _edit_secs(lambda s: s + [(b"ZZZZ", 1 | 1 << 31, b"")]),
    "flag bit 1 of XTRA": _edit_secs(lambda s: [(t, 2 if t == b"XTRA" else f, b) for t, f, b in s]),
    # XTRA: a UTF-8 JSON object (RFC 8259)
    **{f"XTRA {name}": _edit_secs(lambda s, body=body: [(t, f, body if t == b"XTRA" else b) for t, f, b in s])
       for name, body in [("empty", b""), ("array", b"[]"), ("number", b"1"), ("string", b'"x"'),
                          ("two values", b"{}{}"), ("trailing comma", b'{"a":1,}'),
                          ("unquoted key", b"{a:1}"), ("single quotes", b"{'a':1}"),
                          ("NaN", b'{"a":NaN}'), ("Infinity", b'{"a":-Infinity}'),
                          ("bad escape", b'{"a":"\\x"}'), ("short \\u", b'{"a":"\\u12"}'),
                          ("raw control character", b'{"a":"\x01"}'), ("leading zero", b'{"a":01}'),
                          ("bare minus", b'{"a":-}'), ("dot without digits", b'{"a":1.}'),
                          ("unclosed", b'{"a":[1,2}'), ("BOM", b"\xef\xbb\xbf{}"),
                          ("invalid UTF-8", b'{"a":"\xff"}'), ("surrogate bytes", b'{"a":"\xed\xa0\x80"}'),
                          ("tru", b'{"a":tru}')]},
    **{f"no {tag.decode()}": _edit_secs(lambda s, tag=tag: [x for x in s if x[0] != tag])
       for tag in (b"HEAD", b"SKEL", b"METR", b"KEYS", b"ROTS", b"TRAN", b"SCAL")},
    "SCAL without flag": _edit_body(b"HEAD", lambda b: b.__setitem__(16, 0) or b),
    "non-ASCII tag": _edit_secs(lambda s: s + [(b"Z\xffZZ", 0, b"")]),
    # HEAD
    "fps 0": _edit(fps=0.0),
    "fps negative": _edit(fps=-30.0),
    "fps inf": _edit(fps=math.inf),
    "fps nan": _edit(fps=math.nan),
    "F 0": _edit_body(b"HEAD", lambda b: b.__setitem__(slice(8, 12), struct.pack("<I", 0)) or b),
    "F above 2^28": _edit_body(b"HEAD", lambda b: b.__setitem__(slice(8, 12), struct.pack("<I", 2**28 + 1)) or b),
    "F wrong": _edit(F=30),
    "J 0": _edit_body(b"HEAD", lambda b: b.__setitem__(slice(12, 16), struct.pack("<I", 0)) or b),
    "J 65537": _edit_body(b"HEAD", lambda b: b.__setitem__(slice(12, 16), struct.pack("<I", 65537)) or b),
    "J too large": _edit_body(b"HEAD", lambda b: b.__setitem__(slice(12, 16), struct.pack("<I", 4)) or b),
    "J too small": _edit_body(b"HEAD", lambda b: b.__setitem__(slice(12, 16), struct.pack("<I", 2)) or b),
    "HEAD flag bit 1": _edit_body(b"HEAD", lambda b: b.__setitem__(16, 3) or b),
    "source 5": _edit(source=5),
    "invalid UTF-8 animation name": _edit(anim_name=b"a\xffb"),
    "surrogate in the animation name": _edit(anim_name=b"\xed\xa0\x80"),
    "overlong UTF-8": _edit(anim_name=b"\xc0\xaf"),
    "HEAD trailing byte": _edit_body(b"HEAD", lambda b: b + b"\0"),
    "HEAD name overruns": _edit_body(b"HEAD", lambda b: b.__setitem__(slice(18, 22), struct.pack("<I", 100)) or b),
    # SKEL
    "skeleton flag bit 2": _edit(skel_flags=5),
    "duplicate names": _edit(names=["root", "spine", "root"]),
    "parent = j": _edit(parents=[-1, 1, 1]),
    "parent after j": _edit(parents=[-1, 2, 1]),
    "parent -2": _edit(parents=[-1, 0, -2]),
    "root parent 0": _edit(parents=[0, 0, 1]),
    "decimals 10": _edit_body(b"SKEL", lambda b: b.__setitem__(1, 10) or b),
    "decimals 254": _edit_body(b"SKEL", lambda b: b.__setitem__(1, 254) or b),
    "BVH channel code 6": _edit_spec(lambda s: s.channels.__setitem__(1, [6])),
    "BVH channel code 254": _edit_spec(lambda s: s.channels.__setitem__(1, [3, 254])),
    "rest nan": _edit_spec(lambda s: _set(s, "rest", 1, (0, math.nan, 0, 1, 0, 0, 0, 1, 1, 1))),
    "rest scale inf": _edit_spec(lambda s: _set(s, "rest", 1, (0, 1, 0, 1, 0, 0, 0, 1, math.inf, 1))),
    "rest rotation norm 0.5": _edit_spec(lambda s: _set(s, "rest", 1, (0, 1, 0, 0.5, 0, 0, 0, 1, 1, 1))),
    "rest rotation norm 2": _edit_spec(lambda s: _set(s, "rest", 1, (0, 1, 0, 0, 0, 2, 0, 1, 1, 1))),
    "rest rotation zero": _edit_spec(lambda s: _set(s, "rest", 1, (0, 1, 0, 0, 0, 0, 0, 1, 1, 1))),
    "End Site nan": _edit_spec(lambda s: s.end_sites.__setitem__(2, (0, math.nan, 0))),
    "invalid UTF-8 joint name": _edit(names=["root", b"sp\x80ine", "head"]),
    "invalid UTF-8 channel name": _edit_spec(lambda s: s.channels.__setitem__(1, [b"Z\xffrotation"])),
    "SKEL trailing byte": _edit_body(b"SKEL", lambda b: b + b"\0"),
    "SKEL truncated": _edit_body(b"SKEL", lambda b: b[:-1]),
    # METR
    "beta 0": _edit_spec(lambda s: _set(s, "metrics", 1, (0.0, 1.0, 0))),
    "beta below 1e-6": _edit_spec(lambda s: _set(s, "metrics", 1, (0.99e-6, 1.0, 0))),
    "gamma above 1e6": _edit_spec(lambda s: _set(s, "metrics", 2, (1.0, 1.01e6, 0))),
    "beta nan": _edit_spec(lambda s: _set(s, "metrics", 0, (math.nan, math.nan, 0))),
    "beta inf": _edit_spec(lambda s: _set(s, "metrics", 0, (math.inf, math.inf, 0))),
    "not a symmetric top": _edit_spec(lambda s: _set(s, "metrics", 1, (2.0, 3.0, 0))),
    "nearly symmetric": _edit_spec(lambda s: _set(s, "metrics", 1, (2.0, 1.0000000000000002, 0))),
    "side 2": _edit_spec(lambda s: _set(s, "metrics", 1, (1.0, 1.0, 2))),
    "METR trailing byte": _edit_body(b"METR", lambda b: b + b"\0"),
    "METR short": _edit_body(b"METR", lambda b: b[:-1]),
    # KEYS
    "L above 3J": _edit_body(b"KEYS", lambda b: b.__setitem__(slice(0, 4), struct.pack("<I", 10)) or b),
    "L count overruns": _edit_body(b"KEYS", lambda b: b.__setitem__(slice(0, 4), struct.pack("<I", 3)) or b),
    "L with F == 1": lambda: gw.ClipSpec(fps=30.0, F=1, names=["a"], parents=[-1], rest=[(0, 0, 0, 1, 0, 0, 0, 1, 1, 1)],
                                        metrics=[(1.0, 1.0, 0)], lists=[gw.KeyList(1, 0, [0])],
                                        rots=[(1.0, 0, 0, 0)], trans=[(0.0, 0, 0)]).file(),
    "n = 0": _edit_spec(lambda s: _set(s, "lists", 0, gw.KeyList(30, 0, []))),
    "n above F - 1": _edit_body(b"KEYS", lambda b: b.__setitem__(slice(4, 8), struct.pack("<I", 31)) or b),
    "dmin 0": _edit_spec(lambda s: _set(s, "lists", 1, gw.KeyList(0, 4, [2, 5, 3, 4, 4, 2, 3, 4, 3]))),
    "dbits 29": _edit_spec(lambda s: _set(s, "lists", 1, gw.KeyList(2, 29, [0, 3, 1, 2, 2, 0, 1, 2, 1]))),
    "list ends early": _edit_spec(lambda s: _set(s, "lists", 1, gw.KeyList(2, 4, [0, 3, 1, 2, 2, 0, 1, 2, 0]))),
    "list passes F - 1": _edit_spec(lambda s: _set(s, "lists", 1, gw.KeyList(2, 4, [0, 3, 1, 2, 2, 0, 1, 2, 2]))),
    "uniform list ends early": _edit_spec(lambda s: _set(s, "lists", 0, gw.KeyList(4, 0, [0] * 6))),
    "huge codes overflow": _edit_spec(lambda s: _set(s, "lists", 1, gw.KeyList(2**32 - 1, 28, [2**28 - 1] * 9))),
    "nonzero padding in KEYS": _edit_body(b"KEYS", lambda b: b.__setitem__(len(b) - 1, b[-1] | 0x80) or b),
    "KEYS trailing byte": _edit_body(b"KEYS", lambda b: b + b"\0"),
    # ROTS
    "rotation mode 3": _edit_body(b"ROTS", lambda b: b.__setitem__(2, 3) or b),
    "rotation mode 2 with its fields": _edit_body(b"ROTS", lambda b: b.__setitem__(0, 2) or b),
    "constant rotation qbits 3": _edit_spec(lambda s: _set(s, "rots", 2, gw.RotConst(3, 0, (1, 2, 3)))),
    "constant rotation qbits 32": _edit_spec(lambda s: _set(s, "rots", 2, gw.RotConst(32, 0, (1, 2, 3)))),
    "constant rotation padding": _const_rot_padding,
    "rotation list >= L": _rot_set(0, list=2),
    "qbits 3": _rot_set(0, qbits=3, abc=(1, 2, 3)),
    "qbits 32": _rot_set(0, qbits=32),
    "velocity fields cut short": _edit_body(b"ROTS", lambda b: b[:-2]),
    "vstep 0": _rot_set(0, vstep=0.0),
    "vstep negative": _rot_set(0, vstep=-0.001),
    "vstep inf": _rot_set(0, vstep=math.inf),
    "vstep nan": _rot_set(0, vstep=math.nan),
    "ROTS truncated": _edit_body(b"ROTS", lambda b: b[:-1]),
    "ROTS trailing byte": _edit_body(b"ROTS", lambda b: b + b"\0"),
    # TRAN / SCAL
    "translation mode 3": _edit_body(b"TRAN", lambda b: b.__setitem__(1, 3) or b),
    "translation mode 2 with its fields": _edit_body(b"TRAN", lambda b: b.__setitem__(1, 2) or b),
    "constant translation inf": _edit_spec(lambda s: _set(s, "trans", 1, (0, math.inf, 0))),
    "translation list >= L": _vec_set("trans", 0, list=5),
    "translation bits 33": _vec_set("trans", 0, bits=(33, 0, 0), u=[(0, 0, 0)] * 7),
    "translation step 0": _vec_set("trans", 0, step=0.0),
    "translation step nan": _vec_set("trans", 0, step=math.nan),
    "translation base inf": _vec_set("trans", 0, base=(0.0, math.inf, 0.0)),
    "TRAN truncated": _edit_body(b"TRAN", lambda b: b[:-1]),
    "TRAN trailing byte": _edit_body(b"TRAN", lambda b: b + b"\0"),
    "scale mode 3": _edit_body(b"SCAL", lambda b: b.__setitem__(0, 3) or b),
    "scale list >= L": _vec_set("scales", 2, list=2),
    "scale bits 40": _vec_set("scales", 2, bits=(40, 0, 0), u=[(0, 0, 0)] * 10),
    "SCAL trailing byte": _edit_body(b"SCAL", lambda b: b + b"\0"),
}


def _padding_cases():
    """Nonzero padding of a rotation and of a vector bit string: a 1-joint clip
    whose track bit strings end in a partial byte."""
    def clip(rot_pad=False, vec_pad=False):
        lists = [gw.KeyList(dmin=1, dbits=0, codes=[0])]
        rot = gw.RotKeyed(list=0, qbits=4, vstep=gw.f32(0.01), i=0, abc=(7, 7, 8), s=[(0, 0, 0)],
                          widths=[(1, 0, 0)])
        vec = gw.VecKeyed(list=0, bits=(1, 1, 1), step=gw.f32(0.5), base=(0.0, 0.0, 0.0),
                          u=[(1, 0, 1), (0, 1, 1)])
        spec = gw.ClipSpec(fps=30.0, F=2, names=["a"], parents=[-1],
                           rest=[(0, 0, 0, 1, 0, 0, 0, 1, 1, 1)], metrics=[(1.0, 1.0, 0)],
                           lists=lists, rots=[rot], trans=[vec])
        secs = spec.sections()
        out = []
        for t, f, b in secs:
            b = bytearray(b)
            # ROTS: 2 + 12 + 15 + 1 = 30 bits; TRAN: 6 bits
            if t == b"ROTS" and rot_pad:
                b[-1] |= 0x80
            if t == b"TRAN" and vec_pad:
                b[-1] |= 0x80
            out.append((t, f, bytes(b)))
        return gw.container(gw.join_payload(out))
    return {"padding ok": clip, "nonzero padding in ROTS": lambda: clip(rot_pad=True),
            "nonzero padding in TRAN": lambda: clip(vec_pad=True)}


_PAD = _padding_cases()
BAD.update({k: v for k, v in _PAD.items() if k != "padding ok"})


@pytest.mark.parametrize("name", sorted(BAD))
def test_refused(build, tmp_path, name):
    p = tmp_path / "bad.geoanim"
    p.write_bytes(BAD[name]())
    msg = refusal(build, p)
    assert msg and "\n" not in msg


def test_padding_ok_is_accepted(build, tmp_path):
    p = tmp_path / "pad.geoanim"
    p.write_bytes(_PAD["padding ok"]())
    rot, tr, _ = dump(build, p, [0.0, 1 / 30])
    assert tr[0][0] == (0.5, 0.0, 0.5) and tr[1][0] == (0.0, 0.5, 0.5)


@pytest.mark.parametrize("major,minor", [(1, 0), (1, 2)])
def test_older_versions_are_named(build, tmp_path, major, minor):
    p = tmp_path / "old.geoanim"
    p.write_bytes(gw.container(b"\0" * 40, major=major, minor=minor))
    assert refusal(build, p) == f"version {major}.{minor} containers are read by the Python geoanim only"


def test_accepted_variants(build, tmp_path):
    """Later minor versions, unknown optional sections (other flag bits of an unknown
    optional section are not looked at), any section order, a name with U+0000,
    forests, XTRA with any JSON object."""
    spec = _base()
    spec.extra_sections = [(b"NEW1", 0, b"\x01\x02"), (b"ab\x00c", 0, b""), (b"NEW2", 1 << 31, b"")]
    spec.xtra = {"zzz": [1, -2.5e-3, {"q": None, "t": True, "f": False}], "\u00e9": "\u4e2d\\\"",
                 "bvh_rotation_orders": None}
    spec.order = [b"TRAN", b"NEW1", b"SCAL", b"ROTS", b"KEYS", b"METR", b"SKEL", b"HEAD", b"XTRA"]
    spec.names = ["root", "sp\u0000ine", "h\u00e9ad"]
    spec.parents = [-1, -1, 1]
    p = tmp_path / "v.geoanim"
    p.write_bytes(spec.file(compression=1, minor=9))
    assert_matches_model(build, spec, p, spec_times(spec, random.Random(4)))
    for body in (b" {} ", b'{"a":"\\u00e9\\ud800\\/\\b"}', b'{"a":[[],{},0,-0.0e+1,1E5]}', b"\t{\r\n}\n"):
        secs = [(t, f, body if t == b"XTRA" else b) for t, f, b in spec.sections()]
        p.write_bytes(gw.container(gw.join_payload(secs)))
        dump(build, p, [0.0])


def test_usage_and_unreadable(build, tmp_path):
    exe = str(build / "geoanim-dump")
    assert subprocess.run([exe], capture_output=True).returncode == 2
    r = subprocess.run([exe, str(tmp_path / "missing.geoanim"), "0"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("geoanim-dump: error: ")
    assert len(r.stderr.splitlines()) == 1
    p = tmp_path / "x.geoanim"
    p.write_bytes(_base().file())
    r = subprocess.run([exe, str(p), "zero"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1


# ---------------------------------------------------------------------------
# conformance vectors
# ---------------------------------------------------------------------------

def _conformance_vectors():
    return sorted(CONFORMANCE.glob("*.json")) if CONFORMANCE.is_dir() else []


def _conformance_bad():
    d = CONFORMANCE / "bad"
    return sorted(d.glob("*.geoanim")) if d.is_dir() else []


def check_against(build, path, times, rotations, translations, scales, rot_tol, vec_tol, names=None):
    """geoanim-dump of ``path`` against expected T x J arrays (nested lists)."""
    rot, tr, sc = dump(build, path, times)
    worst_r = worst_v = 0.0
    for m in range(len(times)):
        for j in range(len(rot[m])):
            worst_r = max(worst_r, gw.precise_angle(rot[m][j], rotations[m][j]))
            for a, b in zip(tr[m][j], translations[m][j]):
                worst_v = max(worst_v, abs(a - b))
            for a, b in zip(sc[m][j], scales[m][j]):
                worst_v = max(worst_v, abs(a - b))
    assert worst_r <= rot_tol, (path.name, worst_r)
    assert worst_v <= vec_tol, (path.name, worst_v)
    if names is not None:
        info = subprocess.run([str(build / "geoanim-dump"), "--info", str(path)], capture_output=True,
                              text=True, check=True).stdout.splitlines()
        assert info[5] == "animations 1" and info[6] == "animation 0 "
        got = [line.split(" ", 3)[3] if line.count(" ") >= 3 else "" for line in info[7:]]
        assert got == list(names)
    return worst_r, worst_v


@pytest.mark.skipif(not _conformance_vectors(), reason="no conformance vectors in tests/conformance/ yet")
@pytest.mark.parametrize("vec", _conformance_vectors(), ids=lambda p: p.stem)
def test_conformance_vector(build, vec):
    d = json.loads(vec.read_text())
    path = vec.parent / d.get("file", vec.stem + ".geoanim")
    tol = d["tolerance"]
    H = float(tol.get("height", 1.0))
    check_against(build, path, d["times"], d["rotations"], d["translations"], d["scales"],
                  float(tol["rotation_rad"]), float(tol["vector"]) * max(1.0, H), d.get("joints"))


@pytest.mark.skipif(not _conformance_bad(), reason="no tests/conformance/bad/*.geoanim yet")
@pytest.mark.parametrize("bad", _conformance_bad(), ids=lambda p: p.stem)
def test_conformance_bad(build, bad):
    refusal(build, bad)


# ---------------------------------------------------------------------------
# fuzzing with AddressSanitizer and UBSan
# ---------------------------------------------------------------------------

def fuzz_seeds(folder: pathlib.Path):
    """Seed containers: the 3-joint clip (none and zlib), random clips, and the
    conformance vectors when present."""
    rng = random.Random(77)
    out = []
    specs = [gw.three_joint_spec()] + [gw.random_spec(rng) for _ in range(6)]
    for i, spec in enumerate(specs):
        for comp in (0, 1):
            p = folder / f"seed{i}_{comp}.geoanim"
            p.write_bytes(spec.file(compression=comp))
            out.append(p)
    out += sorted(CONFORMANCE.glob("*.geoanim")) if CONFORMANCE.is_dir() else []
    p = folder / "seed_wrapper.geoanim"         # several animations: the version-2.0 wrapper
    p.write_bytes(wrapper(_three_entries()))
    out.append(p)
    return out


def test_fuzz_asan_ubsan(fuzz_binary, tmp_path):
    seeds = fuzz_seeds(tmp_path)
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=1",
               UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")
    r = subprocess.run([str(fuzz_binary), "-n", "10000", "-s", "1"] + [str(p) for p in seeds],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    assert "runtime error" not in r.stderr and "Sanitizer" not in r.stderr, r.stderr[-4000:]
    summary = r.stdout.strip().splitlines()[-1]
    assert summary.startswith("geoanim-fuzz: 10000 containers") and summary.endswith(" 0 findings"), summary
    opened = int(summary.split(": ")[2].split(" opened")[0])
    assert 100 < opened < 9900, summary      # both paths are exercised


# ---------------------------------------------------------------------------
# against the Python reader
# ---------------------------------------------------------------------------

def python_reader():
    """``geoanim.open`` when it exists and reads version 3 (else None)."""
    sys.path.insert(0, str(ROOT / "src"))
    try:
        import geoanim
    except Exception:
        return None
    opener = getattr(geoanim, "open", None)
    try:
        import geoanim.sampler  # noqa: F401
    except Exception:
        return None
    return opener


def _py_pose(anim, times):
    """(T x J x 4, T x J x 3, T x J x 3) nested lists from the Python reader."""
    import numpy as np
    s = anim.sample(np.asarray(times, dtype=float))
    if isinstance(s, tuple):
        rot, tr, sc = s[:3]
    else:
        rot, tr = s.rotations, s.translations
        sc = getattr(s, "scales", None)
        if sc is None:
            sc = np.ones(np.shape(tr))
    return np.asarray(rot).tolist(), np.asarray(tr).tolist(), np.asarray(sc).tolist()


def test_refusal_parity_with_python(fuzz_binary, tmp_path):
    opener = python_reader()
    if opener is None:
        pytest.skip("the Python reader of version 3 (geoanim.open / geoanim.sampler) is not available")
    seeds = fuzz_seeds(tmp_path)
    out = tmp_path / "mut"
    out.mkdir()
    r = subprocess.run([str(fuzz_binary), "-n", "1000", "-s", "2", "-w", str(out)] + [str(p) for p in seeds],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    verdicts = dict(line.split(" ", 1) for line in r.stdout.splitlines()[:-1])
    assert len(verdicts) == 1000
    mismatches = []
    for name, verdict in sorted(verdicts.items()):
        data = (out / f"{name}.geoanim").read_bytes()
        try:
            opener(data, 0)          # the fuzzer opens animation 0 (the file itself, or an entry)
            py_ok = True
            py_msg = ""
        except Exception as e:   # the reader's refusal
            py_ok = False
            py_msg = f"{type(e).__name__}: {e}"
        c_ok = verdict == "ok"
        if c_ok != py_ok:
            mismatches.append((name, verdict, py_msg))
    print(f"refusal parity: {len(verdicts)} mutated containers, "
          f"{sum(v == 'ok' for v in verdicts.values())} opened by C")
    assert not mismatches, mismatches[:20]


def _corpus_clips():
    d = CORPUS / "bvh"
    if not d.is_dir():
        return []
    want = ["games-105/walk60.bvh", "animated-drawings/cmu1_jumping_jacks.bvh", "animated-drawings/fair1_dab.bvh",
            "bvh-python/test_freebvh.bvh"]
    return [d / w for w in want if (d / w).is_file()]


def test_corpus_against_python(build, tmp_path):
    clips = _corpus_clips()
    if not clips:
        pytest.skip(f"no corpus BVH clips at {CORPUS / 'bvh'} (set GEOANIM_CORPUS; default ../shared/corpus)")
    opener = python_reader()
    if opener is None:
        pytest.skip("the Python reader of version 3 (geoanim.open / geoanim.sampler) is not available")
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    rng = random.Random(11)
    for clip in clips:
        out = tmp_path / (clip.stem + ".geoanim")
        r = subprocess.run([sys.executable, "-m", "geoanim", "encode", str(clip), "-o", str(out)],
                           capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stderr
        data = out.read_bytes()
        if struct.unpack_from("<H", data, 8)[0] != 3:
            pytest.skip("python -m geoanim encode does not write version 3 yet")
        anim = opener(str(out))
        info = subprocess.run([str(build / "geoanim-dump"), "--info", str(out)], capture_output=True,
                              text=True, check=True).stdout.splitlines()
        dur = float(info[3].split()[1])
        times = [rng.uniform(0, dur) for _ in range(50)]
        rot, tr, sc = _py_pose(anim, times)
        H = float(anim.skeleton.height())
        wr, wv = check_against(build, out, times, rot, tr, sc, 1e-6, 1e-6 * max(1.0, H),
                               names=anim.joints)
        print(f"{clip.name}: {len(anim.joints)} joints, {anim.frames} frames, H {H:.4g}: "
              f"worst rotation angle {wr:.3g} rad, worst vector difference {wv:.3g}")


def test_targeted_refusals_match_python():
    """Every container of BAD is refused by the Python reader too (XTRA with NaN or
    Infinity included: RFC 8259 has neither)."""
    opener = python_reader()
    if opener is None:
        pytest.skip("the Python reader of version 3 (geoanim.open / geoanim.sampler) is not available")
    accepted = []
    for name, make in sorted(BAD.items()):
        try:
            opener(make())
        except Exception:
            continue
        accepted.append(name)
    assert accepted == []


def test_random_clips_against_python(build, tmp_path):
    """C and the Python reader on random valid clips (the edge cases of the writer:
    0-bit lists and tracks, metrics at 1e-6 and 1e6, 31- and 32-bit fields)."""
    opener = python_reader()
    if opener is None:
        pytest.skip("the Python reader of version 3 (geoanim.open / geoanim.sampler) is not available")
    rng = random.Random(4242)
    worst = 0.0
    for i in range(60):
        spec = gw.random_spec(rng)
        p = tmp_path / f"r{i}.geoanim"
        p.write_bytes(spec.file(compression=rng.randrange(2)))
        times = [t for t in spec_times(spec, rng, 8) if abs(t) < 1e299]
        rot, tr, sc = _py_pose(opener(p.read_bytes()), times)
        wr, _ = check_against(build, p, times, rot, tr, sc, 1e-12, math.inf)
        worst = max(worst, wr)
        # vectors: relative to their magnitude (a step times a 32-bit code can be large)
        _, ctr, csc = dump(build, p, times)
        for m in range(len(times)):
            for j in range(spec.J):
                for a, b in zip(ctr[m][j] + csc[m][j], list(tr[m][j]) + list(sc[m][j])):
                    assert abs(a - b) <= 1e-12 * max(1.0, abs(b)), (i, times[m], j)
    print(f"60 random clips: worst rotation angle C vs Python {worst:.3g} rad")


# ---------------------------------------------------------------------------
# several animations: the version-2.0 wrapper (docs/format-v1.md section 5)
# ---------------------------------------------------------------------------

def wrapper_body(entries, n=None, tail=b"", extra=0):
    """The payload of a version-2.0 file of ``[(name bytes, entry bytes)]``, written here from
    the spec (``extra`` added to the last entry's announced length)."""
    body = struct.pack("<I", len(entries) if n is None else n)
    for i, (name, data) in enumerate(entries):
        size = len(data) + (extra if i == len(entries) - 1 else 0)
        body += struct.pack("<H", len(name)) + name + struct.pack("<Q", size) + data
    return body + tail


def wrapper(entries, n=None, tail=b"", **frame):
    return gw.container(wrapper_body(entries, n, tail), major=2, minor=0, **frame)


def _three_entries():
    a, b, c = _base(), _base(), _base()
    b.names = ["r", "s", "t"]
    c.parents = [-1, -1, 1]
    return [("walk".encode(), a.file()), (b"", b.file(compression=1)), ("h\u00e9".encode(), c.file(minor=4))]


def test_several_animations_each_as_its_own_file(build, tmp_path):
    """Every entry of a version-2.0 file samples exactly as the entry written alone, by the C
    reader (--animation K) and by geoanim.open (index or name); --info names it."""
    entries = _three_entries()
    p = tmp_path / "three.geoanim"
    p.write_bytes(wrapper(entries))
    opener = python_reader()
    times = [0.0, 0.37, 0.5, 1.0, 7.0]
    exe = str(build / "geoanim-dump")
    for k, (name, data) in enumerate(entries):
        alone = tmp_path / f"e{k}.geoanim"
        alone.write_bytes(data)
        a = subprocess.run([exe, "--animation", str(k), str(p)] + [repr(t) for t in times],
                           capture_output=True, text=True)
        b = subprocess.run([exe, str(alone)] + [repr(t) for t in times], capture_output=True, text=True)
        assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
        assert a.stdout == b.stdout and a.stdout
        info = subprocess.run([exe, "--info", "--animation", str(k), str(p)], capture_output=True,
                              text=True, check=True).stdout.splitlines()
        assert info[5:7] == ["animations 3", f"animation {k} {name.decode()}"]
        if opener is not None:
            import numpy as np
            want = opener(data).sample(np.array(times))
            for key in ([k, name.decode()] if name else [k]):
                got = opener(p.read_bytes(), key).sample(np.array(times))
                assert all(np.array_equal(x, y) for x, y in zip(got, want))
    # the default is the first animation; an index past the end is refused by both readers
    a = subprocess.run([exe, str(p), "0.5"], capture_output=True, text=True)
    b = subprocess.run([exe, "--animation", "0", str(p), "0.5"], capture_output=True, text=True)
    assert a.stdout == b.stdout and a.returncode == 0
    r = subprocess.run([exe, "--animation", "3", str(p), "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "the file holds 3 animations (0 to 2)" in r.stderr
    if opener is not None:
        with pytest.raises(Exception, match="the file holds 3"):
            opener(p.read_bytes(), 3)
        with pytest.raises(Exception, match="the file holds 3 animations"):
            opener(p.read_bytes())
        with pytest.raises(Exception, match="no animation named"):
            opener(p.read_bytes(), "run")


def _bad_wrappers():
    e = _three_entries()
    one = e[0][1]
    v1 = gw.container(b"\0" * 40, major=1, minor=2)
    return {
        "one animation": wrapper(e[:1]),
        "no animation": wrapper([]),
        "count above the entries": wrapper(e, n=4),
        "count below the entries": wrapper(e, n=2),
        "bytes after the last entry": wrapper(e, tail=b"\0"),
        "name not UTF-8": wrapper([(b"\xff", one), (b"b", one)]),
        "entry longer than the file": gw.container(wrapper_body(e, extra=1), major=2),
        "name longer than the file": gw.container(struct.pack("<IH", 2, 9) + b"abc", major=2),
        "compression 1": gw.container(wrapper_body(e), compression=1, major=2, stored=wrapper_body(e)),
        "R differs from S": wrapper(e, R=10),
        "wrong CRC": wrapper(e, crc=0),
        "minor version 1": gw.container(wrapper(e)[32:-4], major=2, minor=1),
        "a version-1 entry": wrapper([(b"a", v1), (b"b", one)]),
        "a version-2 entry": wrapper([(b"a", wrapper(e)), (b"b", one)]),
        "a broken entry": wrapper([(b"a", one[:-1] + bytes([one[-1] ^ 1])), (b"b", one)]),
    }


@pytest.mark.parametrize("name", sorted(_bad_wrappers()))
def test_bad_wrappers_are_refused_by_both_readers(build, tmp_path, name):
    data = _bad_wrappers()[name]
    p = tmp_path / "bad.geoanim"
    p.write_bytes(data)
    msg = refusal(build, p)
    assert msg
    opener = python_reader()
    if opener is not None:
        with pytest.raises(Exception):
            opener(data, 0)
