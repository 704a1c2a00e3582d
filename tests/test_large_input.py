"""Large inputs and size limits.

* A generated 60-joint, 100 000-frame BVH (~150 MB of text) is read, and a container of
  it is decoded at the source rate to GLB, each in a subprocess whose peak memory
  (``ru_maxrss``) must stay under 2 GB.
* ``geoanim encode --step 4`` of that clip must stay under 2 GB too.  The encode is measured
  on its first 50 000 frames and extrapolated to 100 000 through the encode's affine memory
  in the frame count (see :func:`test_large_encode_and_decode_under_2gb`; ~1 min here,
  against ~2 min for the direct measurement, which ``benchmarks/bench_large.py --stages
  encode`` makes); the decode of its result to BVH at twice the rate is measured at the
  full clip's output size (99 999 frames x 60 joints).  ``GEOANIM_LARGE_FULL=0`` skips
  them (a 1 000-frame window of the same clip still runs the encode path).  See
  ``benchmarks/bench_large.py`` for timings.
* The error-bounded encode (the default) decodes and measures its candidate containers a
  range of frames at a time; those rows are the decoder's bit for bit
  (:func:`test_bounded_verification_decodes_the_decoders_rows`).  Its peak memory is
  measured by ``benchmarks/bench_bounded.py --memory`` (36 000 frames x 60 joints, a few
  minutes), not here.
* Small files that declare huge sizes are refused quickly, without allocating: the
  decode limit ``max_samples`` (10^7 frames x joints, ``--force`` overrides), a BVH
  without channels declaring millions of frames, a glTF whose three keys span nine
  hours, a container whose header claims 2^28 frames.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
import tracemalloc

import numpy as np
import pytest

from conftest import ROOT
from geoanim.encoder import encode as codec
from geoanim.format import container as ct
from geoanim.decode import DEFAULT_MAX_SAMPLES, decode_bytes
from geoanim.errors import GeoanimError, set_quiet

GB = 1 << 30
PEAK_BOUND = 2 * GB

#: run geoanim's CLI in this process and report its peak RSS (KiB on Linux) on stderr
_RSS_WRAPPER = (
    "import resource, sys\n"
    "from geoanim.cli import main\n"
    "rc = main(sys.argv[1:])\n"
    "sys.stderr.write('\\nPEAK_RSS_KB %d\\n' % resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    "sys.exit(rc)\n")


def run_measured(*args, timeout=600):
    """``geoanim ARGS`` in a fresh process: (returncode, stderr text, peak RSS bytes, seconds)."""
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT / "src"))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _RSS_WRAPPER, *map(str, args)],
                       capture_output=True, timeout=timeout, env=env)
    dt = time.perf_counter() - t0
    err = p.stderr.decode(errors="replace")
    kb = [int(ln.split()[1]) for ln in err.splitlines() if ln.startswith("PEAK_RSS_KB ")]
    assert kb, err
    return p.returncode, err, kb[-1] * 1024, dt


# ---------------------------------------------------------------------------
# the generated large clip
# ---------------------------------------------------------------------------

def large_bvh_header(joints: int = 60, frames: int = 100_000, fps: float = 60.0) -> bytes:
    """A body-like tree: a root (6 channels) with five chains (3 rotation channels each)."""
    rest = joints - 1
    sizes = [rest // 5 + (1 if i < rest % 5 else 0) for i in range(5)]
    dirs = [(0, 5, 0), (5, 1, 0), (-5, 1, 0), (1.5, -5, 0), (-1.5, -5, 0)]
    lines = ["HIERARCHY", "ROOT Hips", "{", "\tOFFSET 0 0 0",
             "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    k = 1
    for c, n in enumerate(sizes):
        for i in range(n):
            ind = "\t" * (i + 1)
            lines += [f"{ind}JOINT J{k}", f"{ind}{{", f"{ind}\tOFFSET %g %g %g" % dirs[c],
                      f"{ind}\tCHANNELS 3 Zrotation Xrotation Yrotation"]
            k += 1
        ind = "\t" * (n + 1)
        lines += [f"{ind}End Site", f"{ind}{{", f"{ind}\tOFFSET 0 2 0", f"{ind}}}"]
        lines += ["\t" * (i + 1) + "}" for i in range(n - 1, -1, -1)]
    lines += ["}", "MOTION", f"Frames: {frames}", f"Frame Time: {1.0 / fps:.10g}", ""]
    return "\n".join(lines).encode()


def write_large_bvh(path, joints: int = 60, frames: int = 100_000, fps: float = 60.0,
                    period: int = 5000) -> int:
    """Write the clip streaming; returns the file size.

    Every channel is a sinusoid whose period divides ``period`` frames (5 000 frames =
    83 s), so the motion is smooth everywhere and one formatted block of ``period``
    frames is written ``frames / period`` times (a few seconds for 150 MB).
    """
    C = 6 + 3 * (joints - 1)
    rng = np.random.default_rng(0)
    cycles = rng.integers(20, 120, C)             # cycles per period: 0.24 .. 1.4 Hz
    amp = rng.uniform(5.0, 40.0, C)               # degrees
    amp[:3] = (30.0, 3.0, 30.0)                   # root position, file units
    ph = rng.uniform(0.0, 2.0 * math.pi, C)
    f = np.arange(period)[:, None]
    M = amp * np.sin(2.0 * math.pi * cycles * f / period + ph)
    M[:, 1] += 90.0
    block = ("\n".join(" ".join(["%.4f"] * C) % tuple(r) for r in M.tolist()) + "\n").encode()
    with open(path, "wb") as fh:
        fh.write(large_bvh_header(joints, frames, fps))
        full, part = divmod(frames, period)
        for _ in range(full):
            fh.write(block)
        if part:
            fh.write(b"".join(block.splitlines(keepends=True)[:part]))
    return os.path.getsize(path)


_CONTAINER_SCRIPT = """
import sys
import numpy as np
from geoanim.format import container as ct
from geoanim.curves.sampling import constant_tracks
from geoanim.io.formats import read_clip
src, out, step = sys.argv[1], sys.argv[2], int(sys.argv[3])
clip = read_clip(src)
F, J = clip.frames, clip.joints
kf = np.unique(np.r_[np.arange(0, F, step), F - 1])
rc, tc = constant_tracks(clip.rotations), constant_tracks(clip.translations)
rot = clip.rotations[kf].copy()
rot[:, rc] = clip.rotations[0, rc][None]
c = ct.Contents(fps=clip.fps, frames=F, key_frames=kf, skeleton=clip.skeleton,
                animated_rotation=clip.animated_rotation,
                animated_translation=clip.animated_translation,
                animated_scale=clip.animated_scale,
                beta=np.ones(J), gamma=np.ones(J), side=np.zeros(J, dtype=np.int8),
                rotations=rot, rot_const=rc, translations=clip.translations[kf].copy(),
                trans_const=tc, bits=16, compression="zlib",
                extra={"bvh_rotation_orders": clip.extra["bvh_rotation_orders"]})
open(out, "wb").write(ct.pack(c))
import resource
sys.stderr.write("PEAK_RSS_KB %d\\n" % resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


@pytest.fixture(scope="module")
def large_bvh(tmp_path_factory):
    path = tmp_path_factory.mktemp("large") / "large60x100k.bvh"
    t0 = time.perf_counter()
    size = write_large_bvh(path)
    assert size > 100 * 10 ** 6
    assert time.perf_counter() - t0 < 60
    return path


def test_large_bvh_reads_and_decodes_under_2gb(large_bvh, tmp_path):
    """Read the whole clip and write a container of it (keys every 4 frames, SLERP
    metrics: written without the fit), then ``geoanim decode`` it at the source rate
    to GLB: 100 000 frames x 60 joints.  Each step in its own process, peak < 2 GB."""
    cont = tmp_path / "large.geoanim"
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT / "src"))
    p = subprocess.run([sys.executable, "-c", _CONTAINER_SCRIPT, str(large_bvh), str(cont), "4"],
                       capture_output=True, timeout=300, env=env)
    err = p.stderr.decode(errors="replace")
    assert p.returncode == 0, err
    peak = int(err.split("PEAK_RSS_KB")[-1].split()[0]) * 1024
    assert peak < PEAK_BOUND, f"reading {large_bvh.stat().st_size >> 20} MB of BVH peaked at {peak >> 20} MB"
    assert cont.stat().st_size < large_bvh.stat().st_size / 20
    out = tmp_path / "back.glb"
    rc, err, peak, dt = run_measured("decode", cont, "-o", out)
    assert rc == 0, err
    assert peak < PEAK_BOUND, f"decoding 6e6 samples peaked at {peak >> 20} MB"
    import json
    import struct
    with open(out, "rb") as fh:
        head = fh.read(1 << 20)
    n = struct.unpack_from("<I", head, 12)[0]
    doc = json.loads(head[20:20 + n])
    assert doc["accessors"][0]["count"] == 100_000
    assert len(doc["nodes"]) == 60


def test_encode_window_of_the_large_clip(tmp_path):
    """The encode path (read, fit, pack, verify) on a 1 000-frame, 60-joint window."""
    src = tmp_path / "window.bvh"
    write_large_bvh(src, frames=1000)
    out = tmp_path / "window.geoanim"
    rc, err, peak, dt = run_measured("encode", src, "-o", out, timeout=900)
    assert rc == 0, err
    assert peak < PEAK_BOUND, f"encoding 1000 x 60 peaked at {peak >> 20} MB"
    back = tmp_path / "window.bvh.out.bvh"
    rc, err, peak, dt = run_measured("decode", out, "-o", back)
    assert rc == 0, err
    assert peak < PEAK_BOUND


@pytest.mark.skipif(os.environ.get("GEOANIM_LARGE_FULL") == "0",
                    reason="GEOANIM_LARGE_FULL=0: the large encode and decode (~1 min) are skipped")
def test_large_encode_and_decode_under_2gb(tmp_path):
    """``geoanim encode --step 4`` of the 60-joint clip stays under 2 GB at 100 000 frames,
    and so does the decode of its result to BVH at that output size.

    The encode runs on the clip's first 50 000 frames (the same motion: the clip repeats
    every 5 000 frames) and on a 30-frame window of it, each in a fresh process.  Its memory
    is affine in the frame count at these lengths (arrays of frames x joints; the fit, the
    validation and the report work on pieces of a fixed size or on the keys around their
    search frames): peak(F) = a + b F, where ``a`` is at least what the process holds before
    it reads any data (interpreter, imported modules), which is what the 30-frame encode
    peaks at, give or take its few kB of data.  Hence peak(100 000) = 2 peak(50 000) - a
    <= 2 peak(50 000) - peak(30), which must be < 2 GB.  (Measured on 2 cores: 50 000 frames
    950-990 MB, 30 frames 150-170 MB, so 1 730-1 830 MB; the 100 000-frame encode itself
    1 750 MB, 1 950 MB in another run: the direct peak varies as much.)  What the
    extrapolation cannot see is a stage whose memory grows faster than the frame count;
    ``benchmarks/bench_large.py --stages encode`` measures 100 000 frames directly (~2 min).

    The decode is measured directly at the full size: the 50 000-frame container decoded at
    120 fps, twice its rate, is 99 999 frames x 60 joints of BVH, the output of the
    100 000-frame clip at its rate (the memory follows the output samples: 1 640 MB either way).
    """
    half, tiny = tmp_path / "large60x50k.bvh", tmp_path / "large60x30.bvh"
    write_large_bvh(half, frames=50_000)
    write_large_bvh(tiny, frames=30)
    rc, err, base, dt = run_measured("encode", tiny, "-o", tmp_path / "tiny.geoanim", "--step", "4")
    assert rc == 0, err
    out = tmp_path / "half.geoanim"
    rc, err, peak, dt = run_measured("encode", half, "-o", out, "--step", "4", timeout=3600)
    assert rc == 0, err
    bound = 2 * peak - base
    assert bound < PEAK_BOUND, (f"encode of 50 000 frames peaked at {peak >> 20} MB ({dt:.0f} s), "
                                f"30 frames at {base >> 20} MB: 100 000 frames would take "
                                f"{bound >> 20} MB")
    back = tmp_path / "full.bvh"
    rc, err, peak, dt = run_measured("decode", out, "-o", back, "--fps", "120", timeout=3600)
    assert rc == 0, err
    assert peak < PEAK_BOUND, f"decode peaked at {peak >> 20} MB ({dt:.0f} s)"
    with open(back, "rb") as fh:
        head = fh.read(1 << 16)
    assert b"\nFrames: 99999\n" in head


# ---------------------------------------------------------------------------
# the error-bounded encode's decoding in ranges of frames (its memory)
# ---------------------------------------------------------------------------

def test_bounded_verification_decodes_the_decoders_rows(tmp_path):
    """The error-bounded encode decodes and measures its candidate containers a range of
    frames at a time (``encoder.rows.ContainerRows``; never the whole decoded clip): the rows
    equal ``decode_bytes``'s bit for bit (per-clip and per-bone keys, the stored and the
    SLERP metric, any range length), and so do the per-frame errors and the summaries; the
    version-3 stage's ranges (``bounded3.DecodedFrames``) give ``Animation.to_clip``'s figures."""
    from geoanim.encoder import keyselect as ks
    from geoanim.encoder.bounded3 import DecodedFrames, encode_bounded_v3
    from geoanim.encoder.rows import ContainerRows
    from geoanim.decode import decode_contents
    from geoanim.format import v3
    from geoanim import metrics
    from geoanim.sampler import Animation
    src = tmp_path / "w.bvh"
    write_large_bvh(src, frames=400)
    from geoanim.io.formats import read_clip
    clip = read_clip(str(src))
    set_quiet(True)
    try:
        for per_bone in (False, True):
            data, rep = ks.encode_bounded(clip, "2%", bits=32, symmetric=True, per_bone=per_bone)
            c = ct.unpack(data)
            assert (c.key_mask is not None) == (rep["bounded"]["key_times"] == "per-bone")
            for metric in (None, (1.0, 1.0, 0)):
                dec = decode_contents(c, metric=metric, interp="geodesic")
                for step in (1, 37, clip.frames):
                    rows = ContainerRows(c, metric=metric)
                    got = [rows(a, min(clip.frames, a + step)) for a in range(0, clip.frames, step)]
                    assert np.array_equal(np.concatenate([g[0] for g in got]), dec.rotations)
                    assert np.array_equal(np.concatenate([g[1] for g in got]), dec.translations)
            src_m = metrics.Source(clip, rep["shell"])
            dec = decode_bytes(data)
            assert np.array_equal(metrics.frame_errors_of(src_m, ContainerRows(c), "vv"),
                                  metrics.frame_errors(src_m, dec, "vv"))
            assert (metrics.transform_error_summary(clip, ContainerRows(c), rep["shell"]) ==
                    metrics.clip_transform_error(clip, dec, rep["shell"]))
        data, rep = encode_bounded_v3(clip, "2%")
        t = v3.unpack(data)
        dec = Animation(t).to_clip()
        assert (metrics.transform_error_summary(clip, DecodedFrames(t), rep["shell"]) ==
                metrics.clip_transform_error(clip, dec, rep["shell"]))
    finally:
        set_quiet(False)


# ---------------------------------------------------------------------------
# small files declaring huge sizes
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_container():
    from test_properties import small_clip
    set_quiet(True)
    try:
        return codec.encode_clip(small_clip(), step=2)[0]      # 9 frames, 3 joints, 30 fps
    finally:
        set_quiet(False)


def _quick_and_small(fn, *args, **kwargs):
    """``fn`` raises GeoanimError within 2 s having allocated < 50 MB; returns the message."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(GeoanimError) as ei:
            fn(*args, **kwargs)
        dt = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert dt < 2.0, dt
    assert peak < 50 * 2 ** 20, peak
    assert "\n" not in str(ei.value)
    return str(ei.value)


def test_decode_limit_refuses_huge_frame_rates(small_container):
    msg = _quick_and_small(decode_bytes, small_container, "s.geoanim", fps=1e9)
    assert "--force" in msg and "s.geoanim" in msg
    # the bound is max_samples = frames x joints
    c = ct.unpack(small_container)
    n_frames = (c.frames - 1) * 300 / c.fps + 1                 # 81 frames at 300 fps
    _quick_and_small(decode_bytes, small_container, "s.geoanim", fps=300,
                     max_samples=int(n_frames * c.joints) - 1)
    # --force proceeds
    clip = decode_bytes(small_container, "s.geoanim", fps=300,
                              max_samples=int(n_frames * c.joints) - 1, force=True)
    assert clip.frames == round(n_frames) and np.all(np.isfinite(clip.rotations))
    assert decode_bytes(small_container, fps=300, max_samples=int(n_frames * c.joints)).frames == 81


def test_default_decode_limit_is_ten_million_samples(small_container):
    """The default bound (10^7 frames x joints, ~2-3 GB of decode memory) refuses a rate
    just above it, at once and without allocating; explicitly raising the bound lifts it."""
    assert DEFAULT_MAX_SAMPLES == 10 ** 7
    c = ct.unpack(small_container)
    dur = (c.frames - 1) / c.fps
    fps = (10 ** 7 / c.joints) / dur * 1.001                   # ~1.001e7 samples
    msg = _quick_and_small(decode_bytes, small_container, "s.geoanim", fps=fps)
    assert "10000000 samples" in msg and "--force" in msg
    # the same rate is not refused by a higher bound (refused instead by a lower one)
    _quick_and_small(decode_bytes, small_container, "s.geoanim", fps=fps / 10,
                     max_samples=10 ** 5)


def test_decode_limit_through_the_cli(small_container, tmp_path):
    src = tmp_path / "s.geoanim"
    src.write_bytes(small_container)
    out = tmp_path / "out.bvh"
    rc, err, peak, dt = run_measured("decode", src, "-o", out, "--fps", "1e9", timeout=60)
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("PEAK_RSS_KB")]
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"geoanim: error: {src}: ") and "--force" in lines[0]
    assert not out.exists()
    assert peak < 500 * 2 ** 20 and dt < 30
    rc, err, peak, dt = run_measured("decode", src, "-o", out, "--fps", "120", "--force", timeout=60)
    assert rc == 0, err
    assert b"Frames: 33\n" in out.read_bytes()


def test_container_claiming_huge_frame_count(small_container):
    """A valid container edited to claim 2^28 frames (keys and lengths consistent,
    checksum recomputed): refused by the decode limit, not allocated."""
    import struct
    import zlib
    _, _, payload = ct.peek(small_container)
    secs = ct.read_sections(payload)
    head = bytearray(secs["HEAD"][1])
    F = 1 << 28
    struct.pack_into("<I", head, 8, F)
    keys = np.frombuffer(secs["KEYS"][1], "<u4").copy()
    keys[-1] = F - 1
    parts = []
    for name, (flags, body) in secs.items():
        body = bytes(head) if name == "HEAD" else keys.tobytes() if name == "KEYS" else body
        parts.append(ct.section(name.encode(), body, bool(flags & 1)))
    p = b"".join(parts)
    body = ct.MAGIC + struct.pack("<HHB3xQQ", 1, 0, 0, len(p), len(p)) + p
    data = body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)
    assert ct.unpack(data).frames == F                          # a well-formed container...
    msg = _quick_and_small(decode_bytes, data, "big.geoanim")
    assert "--force" in msg                                     # ...refused by the limit


def test_bvh_without_channels_declaring_millions_of_frames():
    from geoanim.io.bvh import read_bvh
    data = b"HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 10000000\nFrame Time: 0.01\n"
    msg = _quick_and_small(read_bvh, data, "nochan.bvh")
    assert "too many" in msg


def test_gltf_with_far_apart_keys():
    """Three keys spanning 9 hours on 60 nodes would resample to 1e6 frames x 60 joints."""
    import base64
    import json
    from geoanim.io.gltf import read_gltf
    times = np.array([0.0, 1.0 / 30, 33333.0], dtype="<f4").tobytes()
    rot = np.array([[0, 0, 0, 1], [0, 0.1, 0, 0.995], [0, 0, 0.7071068, 0.7071068]], dtype="<f4").tobytes()
    blob = times + rot
    n = 60
    doc = {"asset": {"version": "2.0"},
           "nodes": [dict(name=f"n{i}", **({"children": [i + 1]} if i + 1 < n else {})) for i in range(n)],
           "buffers": [{"byteLength": len(blob),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
           "bufferViews": [{"buffer": 0, "byteLength": 12}, {"buffer": 0, "byteOffset": 12, "byteLength": 48}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "SCALAR",
                          "min": [0.0], "max": [33333.0]},
                         {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC4"}],
           "animations": [{"samplers": [{"input": 0, "output": 1}],
                           "channels": [{"sampler": 0, "target": {"node": i, "path": "rotation"}}
                                        for i in range(n)]}]}
    data = json.dumps(doc).encode()
    assert len(data) < 10_000
    msg = _quick_and_small(read_gltf, data, "long.gltf")
    assert "over the limit" in msg
    # a lower rate makes it readable
    clip = read_gltf(data, "long.gltf", fps=0.01)
    assert clip.joints == n and clip.frames == 335
