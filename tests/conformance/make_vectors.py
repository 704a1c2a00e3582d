"""Make the version-3 conformance vectors (``docs/format.md`` §7) in this folder.

Each vector is ``NAME.geoanim`` and ``NAME.json``: the times sampled, the joint names, the
expected local rotation, translation and scale of every joint at every time (the reference
decoder, :mod:`geoanim.sampler`), and the tolerances.  ``bad/NAME.geoanim`` are files a reader
must refuse; ``bad/index.json`` says what is wrong with each.  The containers are built field by
field (not by the encoder), so that together they reach every section, track mode, metric
case and edge of the format.  Deterministic: running it again gives the same bytes.

    PYTHONPATH=src python tests/conformance/make_vectors.py [OUT_DIR]
"""

from __future__ import annotations

import json
import math
import struct
import sys
import zlib
from pathlib import Path

import numpy as np

from geoanim.clip import Skeleton
from geoanim.encoder.encode import encode_clip
from geoanim.format import v3
from geoanim.format.quantize import quantize_quaternions, unsigned_bits
from geoanim.io.formats import read_clip
from geoanim.sampler import Animation

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
TOL_ROT = 1e-6
TOL_VEC = 1e-6
G20 = 20.0
GR = math.sqrt(20.0)


def _skeleton(J, rng, forest=False):
    names = [f"j{j}" if j % 3 else f"joint {j} é" for j in range(J)]
    parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, J)])
    if forest and J > 2:
        parents[J // 2] = -1
    off = rng.normal(size=(J, 3)) * 0.3
    rr = rng.normal(size=(J, 4))
    rr /= np.linalg.norm(rr, axis=1, keepdims=True)
    return Skeleton(names=names, parents=parents, offsets=off, rest_rotations=rr,
                    rest_scales=np.ones((J, 3)))


def _frames(F, n, rng, uniform=False):
    if uniform:
        step = (F - 1) // n
        f = list(range(0, step * n, step)) + [F - 1]
        return np.array(sorted(set(f)), dtype=np.int64)
    inner = np.sort(rng.choice(np.arange(1, F - 1), size=n - 1, replace=False)) if n > 1 else []
    return np.concatenate([[0], inner, [F - 1]]).astype(np.int64)


def _rot_track(rng, key_list, n, vmax, qbits=16, zero_axis=None):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    ix, cd = quantize_quaternions(q[None], qbits)
    vstep = float(np.float32(vmax / 1000.0))
    scale = rng.choice([1000.0, 8.0, 0.0], size=(n, 1), p=[0.6, 0.3, 0.1])   # blocks of other widths
    s = np.rint(rng.uniform(-1, 1, size=(n, 3)) * scale).astype(np.int64)
    if zero_axis is not None:
        s[:, zero_axis] = 0
    return v3.RotTrack(key_list=key_list, qbits=qbits, q_index=int(ix[0]), q_codes=cd[0],
                       vstep=vstep, s=s)


def _vec_track(rng, key_list, n, scale, offset=0.0):
    step = float(np.float32(scale / 4000.0))
    u = rng.integers(0, 4000, size=(n + 1, 3)).astype(np.uint64)
    u[:, 1] = 7                         # a constant component: its width still holds 7
    bits = np.array([unsigned_bits(u[:, c].astype(np.int64)) for c in range(3)])
    base = np.float32(rng.normal(size=3) * scale + offset).astype(np.float64)
    return v3.VecTrack(key_list=key_list, bits=bits, step=step, base=base, u=u)


def synthetic(name, seed, J, F, *, metrics, side, scales=False, compression="none", forest=False,
              vmax=0.5, const_every=0, extra=None, uniform=False, fps=30.0, qbits=16):
    """A clip of ``J`` joints and ``F`` frames with random tracks: joint ``j`` takes metric
    ``metrics[j % len(metrics)]`` and side ``side(j)``; every ``const_every``-th joint has
    constant tracks."""
    rng = np.random.default_rng(seed)
    sk = _skeleton(J, rng, forest)
    lists = []
    rt, tt, st = {}, {}, {}
    rc = np.zeros(J, bool)
    rv = np.zeros((J, 4))
    rv[:, 0] = 1.0
    tc = np.zeros(J, bool)
    tv = np.zeros((J, 3))
    sc = np.zeros(J, bool)
    sv = np.ones((J, 3))
    for j in range(J):
        const = F == 1 or (const_every and j % const_every == 0)
        if const:
            rc[j] = tc[j] = sc[j] = True
            q = rng.normal(size=4)
            rv[j] = q / np.linalg.norm(q)
            tv[j] = rng.normal(size=3)
            sv[j] = rng.uniform(0.5, 2.0, size=3)
            continue
        n = int(rng.integers(1, min(F - 1, 40) + 1))
        lists.append(_frames(F, n, rng, uniform))
        rt[j] = _rot_track(rng, len(lists) - 1, len(lists[-1]) - 1, vmax, qbits,
                           zero_axis=(j % 3) if j % 4 == 1 else None)
        if j % 2 == 0:
            tt[j] = _vec_track(rng, len(lists) - 1, len(lists[-1]) - 1, 0.5)
        else:
            tc[j], tv[j] = True, rng.normal(size=3)
        if scales and j % 3 != 2:
            st[j] = _vec_track(rng, len(lists) - 1, len(lists[-1]) - 1, 0.2, offset=1.0)
        else:
            sc[j] = True
    beta = np.array([metrics[j % len(metrics)][0] for j in range(J)])
    gamma = np.array([metrics[j % len(metrics)][1] for j in range(J)])
    sides = np.array([side(j) for j in range(J)], dtype=np.int8)
    t = v3.Tracks(fps=fps, frames=F, skeleton=sk, animated_rotation=~rc, animated_translation=~tc,
                  animated_scale=~sc if scales else np.zeros(J, bool), beta=beta, gamma=gamma, side=sides,
                  key_lists=lists, rot_const=rc, rot_values=rv, rot_tracks=rt, trans_const=tc,
                  trans_values=tv, trans_tracks=tt, name=name, source_format="bvh",
                  extra=extra or {}, compression=compression)
    if scales:
        t.scale_const, t.scale_values, t.scale_tracks = sc, sv, st
    return v3.pack(t)


METRICS_ALL = [(1.0, 1.0), (G20, G20), (1 / G20, 1 / G20), (1.0, G20), (1.0, 1 / G20), (G20, 1.0),
               (1 / G20, 1.0), (GR, GR), (1.0, 1 / GR), (2.0, 2.0)]


def vectors():
    """``{name: container bytes}`` of every valid vector."""
    out = {
        "slerp_left": synthetic("slerp", 1, 4, 40, metrics=[(1.0, 1.0)], side=lambda j: 0),
        "metrics_left": synthetic("left", 2, 10, 60, metrics=METRICS_ALL, side=lambda j: 0),
        "metrics_right": synthetic("right", 3, 10, 60, metrics=METRICS_ALL, side=lambda j: 1),
        "metrics_mixed_zlib": synthetic("mixed", 4, 12, 90, metrics=METRICS_ALL, side=lambda j: j % 2,
                                        compression="zlib", const_every=5,
                                        extra={"bvh_rotation_orders": ["ZXY"] * 12}),
        "large_velocities": synthetic("fast", 5, 6, 30, metrics=METRICS_ALL[:6], side=lambda j: j % 2,
                                      vmax=3.0),
        "scales_forest": synthetic("scales", 6, 9, 50, metrics=METRICS_ALL, side=lambda j: (j // 2) % 2,
                                   scales=True, forest=True, fps=24.0),
        "uniform_keys": synthetic("uniform", 7, 5, 41, metrics=METRICS_ALL[::2], side=lambda j: 0,
                                  uniform=True, fps=120.0, qbits=31),
        "two_frames": synthetic("two", 8, 3, 2, metrics=[(G20, 1.0)], side=lambda j: 1),
        "single_frame": synthetic("one", 9, 3, 1, metrics=[(1.0, 1.0)], side=lambda j: 0),
        "low_bits": synthetic("low", 10, 5, 33, metrics=METRICS_ALL, side=lambda j: j % 2, qbits=4,
                              vmax=0.01),
    }
    clip = read_clip(str(ROOT / "samples" / "walk.bvh"))
    out["walk_default_encoder"] = encode_clip(clip, max_error="0.1%", version=3)[0]
    return out


def times_for(a: Animation, seed: int) -> list:
    """Times: every key frame of the first tracks, their midpoints, random times, and times
    outside the clip (clamped)."""
    rng = np.random.default_rng(seed)
    ts = [-1.0, 0.0, a.duration, a.duration + 2.5]
    for kl in a.tracks.key_lists[:3]:
        ts += [float(f) / a.fps for f in kl[:8]]
        ts += [float(f + 0.5) / a.fps for f in kl[:7]]
    ts += list(rng.uniform(0.0, max(a.duration, 1e-9), size=20))
    return sorted(set(float(t) for t in ts))


def expected(data: bytes, seed: int) -> dict:
    a = Animation(v3.unpack(data))
    ts = times_for(a, seed)
    r, t, s = a.sample(ts)
    return {"times": ts, "joints": a.joints, "rotations": r.tolist(), "translations": t.tolist(),
            "scales": s.tolist(),
            "tolerance": {"rotation_rad": TOL_ROT, "vector": TOL_VEC, "height": float(a.skeleton.height())}}


def _rewrap(data: bytes, payload: bytes, major=3, reserved=b"\0\0\0") -> bytes:
    body = data[:8] + struct.pack("<HH", major, 0) + b"\0" + reserved + struct.pack("<QQ", len(payload), len(payload))
    body += payload
    return body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)


def _edit_section(data: bytes, tag: bytes, fn) -> bytes:
    p = v3.payload(data)
    out, i = [], 0
    while i < len(p):
        t, fl, ln = p[i:i + 4], *struct.unpack("<IQ", p[i + 4:i + 16])
        body = p[i + 16:i + 16 + ln]
        if t == tag:
            body = fn(body)
            if body is None:
                i += 16 + ln
                continue
        out.append(t + struct.pack("<IQ", fl, len(body)) + body)
        i += 16 + ln
    return _rewrap(data, b"".join(out))


def bad_vectors(good: dict) -> dict:
    """``{name: (bytes, what is wrong)}``: files every reader refuses."""
    d = good["metrics_left"]
    bad = {
        "truncated": (d[:-10], "shorter than its header says"),
        "crc": (d[:40] + bytes([d[40] ^ 1]) + d[41:], "CRC mismatch"),
        "major2": (_rewrap(d, v3.payload(d), major=2), "another major version"),
        "reserved": (_rewrap(d, v3.payload(d), reserved=b"\0\1\0"), "reserved header bytes not 0"),
        "unknown_required": (_rewrap(d, v3.payload(d) + b"ZZZZ" + struct.pack("<IQ", 1, 1) + b"x"),
                             "an unknown required section"),
        "no_rots": (_edit_section(d, b"ROTS", lambda b: None), "ROTS missing"),
        "rots_trailing": (_edit_section(d, b"ROTS", lambda b: b + b"\0"), "ROTS body longer than its fields"),
        "asymmetric_metric": (_edit_section(d, b"METR", lambda b: struct.pack("<ddB", 2.0, 3.0, 0) + b[17:]),
                              "a metric that is not a symmetric top"),
        "bad_side": (_edit_section(d, b"METR", lambda b: b[:16] + b"\2" + b[17:]), "side 2"),
        "keys_sum": (_edit_section(d, b"KEYS", lambda b: b[:8] + struct.pack("<I", struct.unpack("<I", b[8:12])[0] + 1)
                                   + b[12:]), "a key list that does not end at the last frame"),
        "mode_byte": (_edit_section(d, b"ROTS", lambda b: b"\3" + b[1:]), "track mode 3"),
        "head_flags": (_edit_section(d, b"HEAD", lambda b: b[:16] + b"\2" + b[17:]), "unknown clip flags"),
        "scal_without_flag": (_rewrap(d, v3.payload(d) + b"SCAL" + struct.pack("<IQ", 1, 10) + b"\0" * 10),
                              "SCAL without HEAD flag bit 0"),
    }
    z = good["metrics_mixed_zlib"]
    R = struct.unpack("<Q", z[24:32])[0]
    bad["zlib_length"] = (_fix_crc(z[:24] + struct.pack("<Q", R + 1) + z[32:]), "inflated length differs from R")
    return bad


def _fix_crc(data: bytes) -> bytes:
    body = data[:-4]
    return body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)


def main(out_dir=None):
    out = Path(out_dir) if out_dir else HERE
    (out / "bad").mkdir(parents=True, exist_ok=True)
    good = vectors()
    for i, (name, data) in enumerate(sorted(good.items())):
        (out / f"{name}.geoanim").write_bytes(data)
        vec = {"file": f"{name}.geoanim", **expected(data, 100 + i)}
        (out / f"{name}.json").write_text(json.dumps(vec, indent=None, sort_keys=True) + "\n")
    index = {}
    for name, (data, what) in sorted(bad_vectors(good).items()):
        (out / "bad" / f"{name}.geoanim").write_bytes(data)
        index[f"{name}.geoanim"] = what
    (out / "bad" / "index.json").write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")
    return sorted(good), sorted(index)


if __name__ == "__main__":
    g, b = main(sys.argv[1] if len(sys.argv) > 1 else None)
    print(f"{len(g)} vectors, {len(b)} bad files")
