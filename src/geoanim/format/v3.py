"""Version 3.0 of the ``.geoanim`` container: bytes <-> :class:`Tracks` (``docs/format.md``).

:func:`pack` serialises and :func:`unpack` parses and validates; neither interprets the
tracks (the keys a decoder reconstructs from them, and the pose at a time, are
:mod:`geoanim.sampler`).  Every count is checked against the bytes left before anything is
allocated; a malformed file raises :class:`~geoanim.errors.FormatError`.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import FormatError, GeoanimError
from ..clip import Skeleton
from .container import Reader, check_finite, framed_payload, framed_version, read_sections, section, \
    str_bytes, xtra_body
from .contents import FLAG_REQUIRED, MAGIC, MAX_FRAMES, MAX_JOINTS, METRIC_RANGE, SOURCE_CODES
from .quantize import BLOCK, bit_lengths, block_widths, dequantize_quaternions, get_fields, put_fields, \
    quantize_quaternions, words_bytes, words_of

VERSION3 = (3, 0)

KNOWN3 = ("HEAD", "SKEL", "METR", "KEYS", "ROTS", "TRAN", "SCAL", "XTRA")

REQUIRED3 = {"HEAD": True, "SKEL": True, "METR": True, "KEYS": True, "ROTS": True, "TRAN": True,
             "SCAL": True, "XTRA": False}

DBITS_MAX = 28
MAX_SEGMENTS = 1 << 24
"""Most segments the key lists of one container hold together."""
QBITS = (4, 31)
WIDTH_BITS = 5
TBITS_MAX = 32


@dataclass
class RotTrack:
    """A keyed rotation track: key list index, the first key's smallest-three fields, the
    per-segment velocity codes ``s (n, 3)`` (int64) and their quantum.  ``vbits`` (blocks, 3):
    the field widths of each block of :data:`~geoanim.format.quantize.BLOCK` segments (the
    fewest that hold the codes; :func:`pack` computes them, :func:`unpack` returns them)."""
    key_list: int
    qbits: int
    q_index: int
    q_codes: np.ndarray          # (3,) uint64
    vstep: float                 # an exact float32 value
    s: np.ndarray                # (n, 3) int64
    vbits: np.ndarray | None = None


@dataclass
class VecTrack:
    """A keyed translation or scale track: key values ``base + step * u``."""
    key_list: int
    bits: np.ndarray             # (3,) int
    step: float                  # float32 value
    base: np.ndarray             # (3,) float32 values
    u: np.ndarray                # (n + 1, 3) uint64


@dataclass
class Tracks:
    """Everything a version-3 container holds, as stored.

    ``key_lists``: list of (n + 1,) int64 key frames (first 0, last F - 1).
    ``rot_const`` (J,) bool, ``rot_values`` (J, 4): the constant rotations (rows of keyed
    joints unused); ``rot_tracks``: {joint: RotTrack}.  The same for translations and (when
    ``scale_const`` is not None) scales, with :class:`VecTrack`.  ``rot_rest`` /
    ``trans_rest`` / ``scale_rest`` (J,) bool or None: constant tracks stored as "the
    skeleton's rest value" (mode 2, no bytes; the value must be that rest value).
    ``rot_qbits`` (J,) int: the first-key width of each constant rotation stored by value
    (mode 0, smallest-three; :func:`unpack` returns the dequantized value)."""
    fps: float
    frames: int
    skeleton: object
    animated_rotation: np.ndarray
    animated_translation: np.ndarray
    animated_scale: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray
    side: np.ndarray
    key_lists: list
    rot_const: np.ndarray
    rot_values: np.ndarray
    rot_tracks: dict
    trans_const: np.ndarray
    trans_values: np.ndarray
    trans_tracks: dict
    scale_const: np.ndarray | None = None
    scale_values: np.ndarray | None = None
    scale_tracks: dict = field(default_factory=dict)
    rot_rest: np.ndarray | None = None
    trans_rest: np.ndarray | None = None
    scale_rest: np.ndarray | None = None
    rot_qbits: np.ndarray | None = None
    name: str = ""
    source_format: str = ""
    extra: dict = field(default_factory=dict)
    compression: str = "auto"
    stored_compression: str = ""

    @property
    def joints(self) -> int:
        return int(self.skeleton.joints)


CHANNEL_CODES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
"""BVH channel names stored as one byte (their index); any other name is byte 255 and a str16."""


DECIMALS_F64 = 255
"""SKEL ``decimals`` byte of offsets stored as float64."""


def offset_decimals(values: np.ndarray) -> int:
    """The fewest decimals ``e`` (0..9) with ``round(v · 10^e) / 10^e == v`` exactly for every
    value and ``|n| < 2^31``, or :data:`DECIMALS_F64`."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    for e in range(10):
        n = np.rint(v * 10.0 ** e)
        if np.all(np.abs(n) < 2.0 ** 31) and np.array_equal(n / 10.0 ** e, v):
            return e
    return DECIMALS_F64


def _offsets_bytes(v, e) -> bytes:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if e == DECIMALS_F64:
        return v.astype("<f8").tobytes()
    return np.rint(v * 10.0 ** e).astype("<i4").tobytes()


def _read_offsets(r, e, n=3) -> np.ndarray:
    if e == DECIMALS_F64:
        v = r.f64(n)
    else:
        v = np.frombuffer(r.take(4 * n), dtype="<i4").astype(np.float64) / 10.0 ** e
    check_finite(v, "SKEL")
    return v


def skeleton_v3(t) -> bytes:
    """The version-3 SKEL body (``docs/format.md`` §3.2)."""
    sk = t.skeleton
    allv = [np.asarray(sk.offsets, float).reshape(-1)] + [np.asarray(e, float).reshape(-1) for e in
                                                          (sk.end_sites or []) if e is not None]
    dec = offset_decimals(np.concatenate(allv))
    out = [struct.pack("<BB", (1 if sk.bvh_channels is not None else 0) | (2 if sk.gltf_nodes is not None else 0),
                       dec)]
    rest_r = np.asarray(sk.rest_rotations, float).reshape(-1, 4)
    rest_s = np.asarray(sk.rest_scales, float).reshape(-1, 3)
    idents = np.all(rest_r == [1.0, 0.0, 0.0, 0.0], axis=1).tolist()     # array_equal, every joint
    units = np.all(rest_s == [1.0, 1.0, 1.0], axis=1).tolist()
    for j in range(sk.joints):
        end = sk.end_sites[j] if sk.end_sites is not None else None
        node = sk.gltf_nodes[j] if sk.gltf_nodes is not None else None
        chans = sk.bvh_channels[j] if sk.bvh_channels is not None else None
        rr, rs = rest_r[j], rest_s[j]
        ident, unit = idents[j], units[j]
        f = ((1 if t.animated_rotation[j] else 0) | (2 if t.animated_translation[j] else 0)
             | (4 if t.animated_scale[j] else 0) | (8 if end is not None else 0)
             | (16 if node is not None else 0) | (32 if chans is not None else 0)
             | (64 if ident else 0) | (128 if unit else 0))
        out += [str_bytes(sk.names[j]), struct.pack("<iB", int(sk.parents[j]), f),
                _offsets_bytes(sk.offsets[j], dec)]
        if not ident:
            out.append(rr.astype("<f8").tobytes())
        if not unit:
            out.append(rs.astype("<f8").tobytes())
        if end is not None:
            out.append(_offsets_bytes(end, dec))
        if node is not None:
            out.append(struct.pack("<I", int(node)))
        if chans is not None:
            if len(chans) > 255:
                raise GeoanimError(f"joint {sk.names[j]!r} has more than 255 BVH channels")
            out.append(struct.pack("<B", len(chans)))
            for ch in chans:
                out.append(struct.pack("<B", CHANNEL_CODES.index(ch)) if ch in CHANNEL_CODES
                           else b"\xff" + str_bytes(str(ch)))
    return b"".join(out)


def read_skeleton_v3(body: bytes, J: int):
    """``(Skeleton, animated (3, J) bool)`` from a version-3 SKEL body."""
    r = Reader(body, "SKEL")
    sflags, dec = r.unpack("BB")
    if sflags & ~3:
        raise FormatError(f"unknown skeleton flags {sflags:#x}")
    if dec > 9 and dec != DECIMALS_F64:
        raise FormatError(f"SKEL: decimals {dec} is not 0..9 or 255")
    names, parents, off, rot, scl, ends, nodes, chans = [], [], [], [], [], [], [], []
    anim = np.zeros((3, J), dtype=bool)
    for j in range(J):
        names.append(r.string())
        p, f = r.unpack("iB")
        if not (-1 <= p < j):
            raise FormatError(f"joint {j}: parent {p} is not before it")
        parents.append(p)
        off.append(_read_offsets(r, dec))
        if f & 64:
            rot.append(np.array([1.0, 0.0, 0.0, 0.0]))
        else:
            q = r.f64(4)
            check_finite(q, "SKEL")
            n = float(np.linalg.norm(q))
            if not (0.5 < n < 2.0):
                raise FormatError(f"joint {j}: rest rotation is not a unit quaternion")
            rot.append(q / n)
        if f & 128:
            scl.append(np.ones(3))
        else:
            v = r.f64(3)
            check_finite(v, "SKEL")
            scl.append(v)
        anim[:, j] = [bool(f & 1), bool(f & 2), bool(f & 4)]
        ends.append(_read_offsets(r, dec) if f & 8 else None)
        nodes.append(r.u32() if f & 16 else None)
        if f & 32:
            cl = []
            for _ in range(r.u8()):
                code = r.u8()
                if code < len(CHANNEL_CODES):
                    cl.append(CHANNEL_CODES[code])
                elif code == 255:
                    cl.append(r.string())
                else:
                    raise FormatError(f"joint {j}: unknown channel code {code}")
            chans.append(tuple(cl))
        else:
            chans.append(None)
    r.done()
    if len(set(names)) != J:
        raise FormatError("duplicate joint names")
    try:
        sk = Skeleton(names=names, parents=np.array(parents, dtype=np.int64), offsets=np.array(off),
                      rest_rotations=np.array(rot), rest_scales=np.array(scl), end_sites=ends,
                      bvh_channels=chans if sflags & 1 else None, gltf_nodes=nodes if sflags & 2 else None)
    except GeoanimError as e:
        raise FormatError(e.message) from None
    return sk, anim


def is_v3(data: bytes) -> bool:
    """True when ``data`` starts like a version-3 container (magic and major version 3)."""
    return len(data) >= 10 and bytes(data[:8]) == MAGIC and struct.unpack("<H", bytes(data[8:10]))[0] == 3


# ---------------------------------------------------------------------------
# pack
# ---------------------------------------------------------------------------

def _keys_body(lists: list) -> bytes:
    """The KEYS body (§3.4): the count, then each key list's ``n``, ``dmin``, ``dbits`` and its
    codes (all lists' codes packed together)."""
    L = len(lists)
    if not L:
        return struct.pack("<I", 0)
    d = [np.diff(np.asarray(k, dtype=np.int64)) for k in lists]
    n = np.array([len(x) for x in d], dtype=np.int64)
    d = np.concatenate(d)
    first = np.cumsum(n) - n
    dmin = np.minimum.reduceat(d, first)
    c = d - np.repeat(dmin, n)
    dbits = bit_lengths(np.maximum.reduceat(c, first))
    if np.any(dbits > DBITS_MAX):
        raise GeoanimError("key spacing too large for the container")
    heads = [struct.pack("<IIB", int(a), int(b), int(w)) for a, b, w in zip(n, dmin, dbits)]
    lbytes = 9 + (n * dbits + 7) // 8
    lstart = 4 + np.cumsum(lbytes) - lbytes
    words = np.zeros((4 + int(lbytes.sum())) // 8 + 2, dtype=np.uint64)
    put_fields(words, 8 * (lstart[:, None] + np.arange(9)), np.frombuffer(b"".join(heads), dtype=np.uint8), 8)
    fw = np.repeat(dbits, n)
    put_fields(words, np.repeat(8 * (lstart + 9), n) + (np.arange(len(c)) - np.repeat(first, n)) * fw, c, fw)
    return struct.pack("<I", L) + words_bytes(words, 4 + int(lbytes.sum()))[4:]


SEGMENT_CHUNK = 1 << 12
"""Segments whose velocity fields are (un)packed in one pass: the temporaries stay small
(under 100 kB, reused from one pass to the next)."""


_HALF = np.array([1] + [1 << (w - 1) for w in range(1, 64)], dtype=np.int64)
"""``2^(w - 1)`` for a signed field of ``w`` bits (1 for ``w = 0``, whose value is 0)."""


def _block_fields(W: np.ndarray, cnt: np.ndarray, start: np.ndarray):
    """``(pos, widths)`` of the velocity fields of blocks of widths ``W (nb, 3)`` holding
    ``cnt (nb,)`` segments whose fields start at bit ``start (nb,)``: flat bit positions and
    widths in (block, segment, component) order."""
    fw = np.repeat(W, cnt, axis=0).reshape(-1)
    pos = np.cumsum(fw)
    pos -= fw
    pos += np.repeat(start - pos[3 * (np.cumsum(cnt) - cnt)], 3 * cnt)
    return pos, fw


def _rot_tracks_bytes(tracks: list) -> bytes:
    """The keyed rotation tracks ``tracks``, in order: each its 9 bytes (list, qbits, vstep)
    and its bit string padded to a byte (§3.5), all packed together."""
    T = len(tracks)
    if not T:
        return b""
    heads = np.frombuffer(b"".join(struct.pack("<IBf", t.key_list, t.qbits, t.vstep) for t in tracks),
                          dtype=np.uint8).reshape(T, 9)
    qk = np.array([int(t.qbits) for t in tracks], dtype=np.int64)
    S = [np.asarray(t.s, dtype=np.int64).reshape(-1, 3) for t in tracks]
    n = np.array([len(x) for x in S], dtype=np.int64)
    s = np.concatenate(S)
    nb = (n + BLOCK - 1) // BLOCK
    NB = int(nb.sum())
    boff = np.cumsum(nb) - nb                       # each track's first block
    bt = np.repeat(np.arange(T), nb)                # each block's track
    bk = np.arange(NB) - boff[bt]                   # its index in the track
    bfirst = (np.cumsum(n) - n)[bt] + BLOCK * bk    # its first segment (row of s)
    cnt = np.minimum(BLOCK, n[bt] - BLOCK * bk)
    W = block_widths(s, bfirst)
    wsum = W.sum(axis=1)
    cb = np.concatenate([[0], np.cumsum(WIDTH_BITS * 3 + cnt * wsum)])
    tbytes = (72 + 2 + 3 * qk + cb[boff + nb] - cb[boff] + 7) // 8
    tstart = 8 * (np.cumsum(tbytes) - tbytes)      # each track's first bit
    bpos = (tstart + 74 + 3 * qk - cb[boff])[bt] + cb[:-1]   # each block's width fields
    size = int(tbytes.sum())
    words = np.zeros(size // 8 + 2, dtype=np.uint64)
    hv = np.concatenate([heads, np.array([[int(t.q_index)] for t in tracks], dtype=np.uint64),
                         np.array([np.asarray(t.q_codes, dtype=np.uint64).reshape(3) for t in tracks])], axis=1)
    hw = np.concatenate([np.full((T, 9), 8), np.full((T, 1), 2), np.repeat(qk[:, None], 3, axis=1)], axis=1)
    put_fields(words, tstart[:, None] + (np.cumsum(hw, axis=1) - hw), hv, hw)
    put_fields(words, bpos[:, None] + WIDTH_BITS * np.arange(3), W, WIDTH_BITS)
    for b0 in range(0, NB, SEGMENT_CHUNK // BLOCK):
        b1 = min(NB, b0 + SEGMENT_CHUNK // BLOCK)
        pos, fw = _block_fields(W[b0:b1], cnt[b0:b1], bpos[b0:b1] + 3 * WIDTH_BITS)
        put_fields(words, pos, s[bfirst[b0]:bfirst[b1 - 1] + cnt[b1 - 1]].view(np.uint64), fw)
    return words_bytes(words, size)


def _vec_tracks_bytes(tracks: list) -> bytes:
    """The keyed vector tracks ``tracks``, in order: each its 23 bytes (list, bits, step, base)
    and its bit string padded to a byte (§3.6), all packed together."""
    T = len(tracks)
    if not T:
        return b""
    b = np.array([np.asarray(t.bits, dtype=np.int64).reshape(3) for t in tracks])
    heads = np.frombuffer(b"".join(struct.pack("<I3Bf3f", t.key_list, *[int(x) for x in bt], t.step,
                                               *[float(x) for x in t.base]) for t, bt in zip(tracks, b)),
                          dtype=np.uint8).reshape(T, 23)
    U = [np.asarray(t.u, dtype=np.uint64).reshape(-1, 3) for t in tracks]
    n1 = np.array([len(x) for x in U], dtype=np.int64)
    bsum = b.sum(axis=1)
    tbytes = 23 + (n1 * bsum + 7) // 8
    tstart = 8 * (np.cumsum(tbytes) - tbytes)
    size = int(tbytes.sum())
    words = np.zeros(size // 8 + 2, dtype=np.uint64)
    put_fields(words, tstart[:, None] + 8 * np.arange(23), heads, 8)
    rt = np.repeat(np.arange(T), n1)
    k = np.arange(len(rt)) - (np.cumsum(n1) - n1)[rt]
    pos = (tstart[rt] + 8 * 23 + k * bsum[rt])[:, None] + (np.cumsum(b, axis=1) - b)[rt]
    put_fields(words, pos, np.concatenate(U), b[rt])
    return words_bytes(words, size)


def _modes(const, rest) -> np.ndarray:
    """Track mode bytes: 0 constant, 1 keyed, 2 rest value."""
    const = np.asarray(const, dtype=bool)
    rest = np.zeros_like(const) if rest is None else np.asarray(rest, dtype=bool) & const
    return np.where(~const, 1, np.where(rest, 2, 0)).astype(np.uint8)


def _rot_body(t: Tracks) -> bytes:
    m = _modes(t.rot_const, t.rot_rest)
    out = [m.tobytes()]
    js = np.nonzero(m == 0)[0]
    if len(js):
        qbs = [31 if t.rot_qbits is None else int(t.rot_qbits[j]) for j in js]
        values = np.array([np.asarray(t.rot_values[j], dtype=float) for j in js]).reshape(-1, 4)
        ix, cd = quantize_quaternions(values, np.array(qbs))      # each with its bits
        for i, qb in enumerate(qbs):         # fields (2, qb, qb, qb) LSB first, as pack_fields
            n = int(ix[i]) | int(cd[i, 0]) << 2 | int(cd[i, 1]) << (2 + qb) | int(cd[i, 2]) << (2 + 2 * qb)
            out.append(struct.pack("<B", qb) + n.to_bytes((2 + 3 * qb + 7) // 8, "little"))
    out.append(_rot_tracks_bytes([t.rot_tracks[int(j)] for j in np.nonzero(m == 1)[0]]))
    return b"".join(out)


def _vec_body(const, values, tracks, rest=None) -> bytes:
    m = _modes(const, rest)
    return b"".join([m.tobytes(), np.asarray(values[m == 0], dtype="<f8").tobytes(),
                     _vec_tracks_bytes([tracks[int(j)] for j in np.nonzero(m == 1)[0]])])


def _check(t: Tracks):
    J = t.joints
    b, g = np.asarray(t.beta, float), np.asarray(t.gamma, float)
    lo, hi = METRIC_RANGE
    if not (np.all(b >= lo) and np.all(b <= hi) and np.all(g >= lo) and np.all(g <= hi)):
        raise GeoanimError(f"metric parameters must be between {lo:g} and {hi:g}")
    if not np.all((b == g) | (g == 1.0) | (b == 1.0)):
        raise GeoanimError("version 3 stores only symmetric-top metrics (beta == gamma, beta == 1 or gamma == 1)")
    if not (1 <= J <= MAX_JOINTS and 1 <= t.frames <= MAX_FRAMES):
        raise GeoanimError(f"bad counts: {t.frames} frames, {J} joints")
    if t.key_lists:                 # every list at once: from 0 to F - 1, rising strictly
        n = np.array([len(k) for k in t.key_lists], dtype=np.int64)
        k = np.concatenate([np.asarray(x).reshape(-1) for x in t.key_lists])
        end = np.cumsum(n) - 1
        rise = np.diff(k) > 0
        rise[end[:-1]] = True          # (the step from one list to the next)
        if n.min() < 2 or np.any(k[end - n + 1] != 0) or np.any(k[end] != t.frames - 1) or not rise.all():
            raise GeoanimError("a key list must rise strictly from frame 0 to the last frame")
    s = [np.asarray(tr.s).reshape(-1) for tr in t.rot_tracks.values()]
    s = np.concatenate(s) if s else np.zeros(0, dtype=np.int64)
    if s.size and (s.min() < -(1 << 30) or s.max() > (1 << 30) - 1):
        raise GeoanimError("a velocity code does not fit 31 bits (-2^30 .. 2^30 - 1)")


def pack(t: Tracks) -> bytes:
    """Serialise ``t`` (``docs/format.md``).  Deterministic.  Compression ``auto`` keeps the
    smaller of none and zlib (ties: none); sets ``t.stored_compression``."""
    _check(t)
    J = t.joints
    head = (struct.pack("<dIIBB", float(t.fps), int(t.frames), J, 1 if t.scale_const is not None else 0,
                        SOURCE_CODES.get(t.source_format, 0)) + str_bytes(t.name, "I"))
    rec = np.zeros(J, dtype=np.dtype([("b", "<f8"), ("g", "<f8"), ("s", "u1")]))
    rec["b"], rec["g"], rec["s"] = t.beta, t.gamma, t.side
    keys = _keys_body(t.key_lists)
    rots = _rot_body(t)
    parts = [section(b"HEAD", head), section(b"SKEL", skeleton_v3(t)), section(b"METR", rec.tobytes()),
             section(b"KEYS", keys), section(b"ROTS", rots),
             section(b"TRAN", _vec_body(t.trans_const, t.trans_values, t.trans_tracks, t.trans_rest))]
    if t.scale_const is not None:
        parts.append(section(b"SCAL", _vec_body(t.scale_const, t.scale_values, t.scale_tracks, t.scale_rest)))
    if t.extra:
        parts.append(section(b"XTRA", xtra_body(t), required=False))
    payload = b"".join(parts)
    cands = {}
    if t.compression in ("auto", "none"):
        cands[0] = payload
    if t.compression in ("auto", "zlib"):
        cands[1] = zlib.compress(payload, 9)
    if not cands:
        raise GeoanimError(f"unknown compression {t.compression!r} for version 3 (none, zlib)")
    method = min(cands, key=lambda m: (len(cands[m]), m))
    t.stored_compression = ("none", "zlib")[method]
    body = MAGIC + struct.pack("<HHB3xQQ", VERSION3[0], VERSION3[1], method, len(cands[method]),
                               len(payload)) + cands[method]
    return body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)


def reread(t: Tracks, like: Tracks) -> Tracks:
    """``unpack(pack(t))`` for an encoder that measures many candidates of one clip: ``like``
    is ``unpack(pack(u))`` of Tracks ``u`` with the same frame rate, frame count, skeleton,
    animated flags, name, source format and writer hints as ``t`` (which are taken from it);
    the sections that differ (METR, KEYS, ROTS, TRAN, SCAL) are written and read back, with the
    checks of :func:`pack` and the readers of :func:`unpack`.  ``stored_compression`` is
    ``"none"`` (the values do not depend on the compression)."""
    _check(t)
    J, F = t.joints, t.frames
    if like.joints != J or like.frames != F or (like.scale_const is None) != (t.scale_const is None):
        raise GeoanimError("reread: the tracks do not match the clip of 'like'")
    beta = np.asarray(t.beta, dtype="<f8").astype(float)
    gamma = np.asarray(t.gamma, dtype="<f8").astype(float)
    side = np.asarray(t.side).astype(np.uint8).astype(np.int8)
    key_lists = _read_keys(_keys_body(t.key_lists), F, J)
    sk = like.skeleton
    rc, rv, rt, rr, rq = _read_rots(_rot_body(t), J, key_lists, sk)
    tc, tv, tt, tr = _read_vecs(_vec_body(t.trans_const, t.trans_values, t.trans_tracks, t.trans_rest), J,
                                key_lists, "TRAN", sk.offsets)
    sc = sv = sr = None
    st = {}
    if t.scale_const is not None:
        sc, sv, st, sr = _read_vecs(_vec_body(t.scale_const, t.scale_values, t.scale_tracks, t.scale_rest), J,
                                    key_lists, "SCAL", sk.rest_scales)
    return replace(like, beta=beta, gamma=gamma, side=side, key_lists=key_lists, rot_const=rc, rot_values=rv,
                   rot_tracks=rt, trans_const=tc, trans_values=tv, trans_tracks=tt, scale_const=sc,
                   scale_values=sv, scale_tracks=st, rot_rest=rr, trans_rest=tr, scale_rest=sr, rot_qbits=rq,
                   stored_compression="none")


def as_read(t: Tracks, like: Tracks) -> Tracks:
    """What :func:`reread` returns (``unpack(pack(t))``), computed from the values of ``t``
    without writing them: for an encoder measuring many candidates it built itself (so the
    bytes would hold exactly these values; the reader's checks of untrusted input are not
    repeated, :func:`pack` runs its own checks on the file written).  ``like`` as for
    :func:`reread`.  Against the values of ``t``, a reader gets: the track modes of the flags;
    constant rotations stored by value dequantized from their smallest-three fields, tracks
    in a rest mode and keyed tracks' constant rows at ``like``'s rest values; float32 steps,
    bases and velocity quanta as Python floats; each rotation track's block widths."""
    _check(t)
    J = t.joints
    if like.joints != J or like.frames != t.frames or (like.scale_const is None) != (t.scale_const is None):
        raise GeoanimError("as_read: the tracks do not match the clip of 'like'")
    sk = like.skeleton
    m = _modes(t.rot_const, t.rot_rest)
    rv = np.asarray(sk.rest_rotations, dtype=np.float64).copy()
    rq = np.zeros(J, dtype=np.int64)
    js = np.nonzero(m == 0)[0]
    if len(js):
        rq[js] = 31 if t.rot_qbits is None else np.asarray(t.rot_qbits)[js]
        values = np.array([np.asarray(t.rot_values[j], dtype=float) for j in js]).reshape(-1, 4)
        rv[js] = dequantize_quaternions(*quantize_quaternions(values, rq[js]), rq[js])
    rt = {}
    jr = np.nonzero(m == 1)[0].tolist()
    S = [np.asarray(t.rot_tracks[j].s, dtype=np.int64).reshape(-1, 3) for j in jr]
    for j, sj in zip(jr, S):
        n = len(t.key_lists[t.rot_tracks[j].key_list]) - 1
        if len(sj) != n:
            raise GeoanimError(f"joint {j}: {len(sj)} velocity codes for a key list of {n} segments")
    if jr:                        # every track's block widths in one pass (each block its own)
        n = np.array([len(sj) for sj in S], dtype=np.int64)
        nb = (n + BLOCK - 1) // BLOCK
        first = np.cumsum(n) - n
        bk = np.arange(int(nb.sum())) - np.repeat(np.cumsum(nb) - nb, nb)
        W = block_widths(np.concatenate(S), np.repeat(first, nb) + BLOCK * bk)
        W = np.split(W, np.cumsum(nb)[:-1])
    for i, j in enumerate(jr):
        x = t.rot_tracks[j]
        rt[j] = RotTrack(key_list=int(x.key_list), qbits=int(x.qbits), q_index=int(x.q_index),
                         q_codes=np.asarray(x.q_codes, dtype=np.uint64).reshape(3).copy(),
                         vstep=float(np.float32(x.vstep)), s=S[i], vbits=W[i])
    tc, tv, tt, tr = _vectors_as_read(t.trans_const, t.trans_values, t.trans_tracks, t.trans_rest, sk.offsets,
                                      t.key_lists)
    sc = sv = sr = None
    st = {}
    if t.scale_const is not None:
        sc, sv, st, sr = _vectors_as_read(t.scale_const, t.scale_values, t.scale_tracks, t.scale_rest,
                                          sk.rest_scales, t.key_lists)
    return replace(like, beta=np.asarray(t.beta, dtype="<f8").astype(float),
                   gamma=np.asarray(t.gamma, dtype="<f8").astype(float),
                   side=np.asarray(t.side).astype(np.uint8).astype(np.int8),
                   key_lists=[np.asarray(k, dtype=np.int64).copy() for k in t.key_lists],
                   rot_const=m != 1, rot_values=rv, rot_tracks=rt, trans_const=tc, trans_values=tv,
                   trans_tracks=tt, scale_const=sc, scale_values=sv, scale_tracks=st, rot_rest=m == 2,
                   trans_rest=tr, scale_rest=sr, rot_qbits=rq, stored_compression="none")


def _vectors_as_read(const, values, tracks, rest, rest_values, key_lists):
    """:func:`_read_vecs` of :func:`_vec_body` of these values (see :func:`as_read`)."""
    m = _modes(const, rest)
    out = np.asarray(rest_values, dtype=np.float64).copy()
    out[m == 0] = np.asarray(values, dtype="<f8")[m == 0]
    vt = {}
    for j in np.nonzero(m == 1)[0].tolist():
        x = tracks[j]
        u = np.asarray(x.u, dtype=np.uint64).reshape(-1, 3)
        if len(u) != len(key_lists[x.key_list]):
            raise GeoanimError(f"joint {j}: {len(u)} vector codes for a key list of {len(key_lists[x.key_list])} keys")
        vt[j] = VecTrack(key_list=int(x.key_list), bits=np.asarray(x.bits, dtype=np.int64).reshape(3).copy(),
                         step=float(np.float32(x.step)),
                         base=np.array([float(np.float32(b)) for b in np.asarray(x.base).reshape(3)]),
                         u=u)
    return m != 1, out, vt, m == 2


# ---------------------------------------------------------------------------
# unpack
# ---------------------------------------------------------------------------

def unpack(data: bytes, path: str | None = None) -> Tracks:
    """Parse and validate a version-3 container (``docs/format.md`` §2-§4)."""
    try:
        with np.errstate(all="ignore"):
            return _unpack(bytes(data))
    except GeoanimError as e:
        raise e.with_path(path) if path else e


def payload(data: bytes) -> bytes:
    """The checked, decompressed payload of a version-3 container (§2)."""
    major, minor = framed_version(data)
    if major != 3:
        raise FormatError(f"unsupported .geoanim major version {major}.{minor} (expected 3.x)")
    return framed_payload(data, (0, 1), reserved_zero=True)[1]


def _unpack(data: bytes) -> Tracks:
    secs = read_sections(payload(data))
    for name, (flags, _) in secs.items():
        if name in REQUIRED3:
            if bool(flags & FLAG_REQUIRED) != REQUIRED3[name] or flags & ~FLAG_REQUIRED:
                raise FormatError(f"section {name} has wrong flags {flags:#x}")
        elif flags & FLAG_REQUIRED:
            raise FormatError(f"unknown required section {name!r} (written by a newer geoanim)")
    for name in ("HEAD", "SKEL", "METR", "KEYS", "ROTS", "TRAN"):
        if name not in secs:
            raise FormatError(f"missing section {name}")
    r = Reader(secs["HEAD"][1], "HEAD")
    fps, F, J, flags, source = r.unpack("dIIBB")
    name = r.string("I")
    r.done()
    if not (math.isfinite(fps) and fps > 0):
        raise FormatError(f"frame rate {fps!r} is not finite and positive")
    if not (1 <= F <= MAX_FRAMES and 1 <= J <= MAX_JOINTS):
        raise FormatError(f"bad counts: {F} frames, {J} joints")
    if flags & ~1:
        raise FormatError(f"unknown clip flags {flags:#x}")
    names = {v: k for k, v in SOURCE_CODES.items()}
    if source not in names:
        raise FormatError(f"unknown source format {source}")
    if bool(flags & 1) != ("SCAL" in secs):
        raise FormatError("SCAL must be present exactly when the clip has scales")
    skeleton, anim = read_skeleton_v3(secs["SKEL"][1], J)
    mb = secs["METR"][1]
    if len(mb) != 17 * J:
        raise FormatError(f"METR has {len(mb)} bytes, expected {17 * J}")
    rec = np.frombuffer(mb, dtype=np.dtype([("b", "<f8"), ("g", "<f8"), ("s", "u1")]))
    beta, gamma, side = rec["b"].astype(float), rec["g"].astype(float), rec["s"].astype(np.int8)
    lo, hi = METRIC_RANGE
    if not (np.all(np.isfinite(beta)) and np.all(np.isfinite(gamma)) and np.all(beta >= lo) and np.all(beta <= hi)
            and np.all(gamma >= lo) and np.all(gamma <= hi)):
        raise FormatError(f"METR: metric parameters outside [{lo:g}, {hi:g}]")
    if not np.all((beta == gamma) | (gamma == 1.0) | (beta == 1.0)):
        raise FormatError("METR: a metric is not a symmetric top")
    if np.any(rec["s"] > 1):
        raise FormatError("METR: side is not 0 or 1")
    key_lists = _read_keys(secs["KEYS"][1], F, J)
    rc, rv, rt, rr, rq = _read_rots(secs["ROTS"][1], J, key_lists, skeleton)
    tc, tv, tt, tr = _read_vecs(secs["TRAN"][1], J, key_lists, "TRAN", skeleton.offsets)
    sc = sv = sr = None
    st = {}
    if "SCAL" in secs:
        sc, sv, st, sr = _read_vecs(secs["SCAL"][1], J, key_lists, "SCAL", skeleton.rest_scales)
    extra = {}
    if "XTRA" in secs:
        try:
            extra = json.loads(secs["XTRA"][1].decode("utf-8"), parse_constant=_no_constant)
        except (UnicodeDecodeError, ValueError):
            raise FormatError("XTRA is not valid JSON (RFC 8259)") from None
        if not isinstance(extra, dict):
            raise FormatError("XTRA is not a JSON object")
    return Tracks(fps=float(fps), frames=int(F), skeleton=skeleton, animated_rotation=anim[0],
                  animated_translation=anim[1], animated_scale=anim[2], beta=beta, gamma=gamma, side=side,
                  key_lists=key_lists, rot_const=rc, rot_values=rv, rot_tracks=rt, trans_const=tc,
                  trans_values=tv, trans_tracks=tt, scale_const=sc, scale_values=sv, scale_tracks=st,
                  rot_rest=rr, trans_rest=tr, scale_rest=sr, rot_qbits=rq,
                  name=name, source_format=names[source], extra=extra,
                  stored_compression=("none", "zlib")[data[12]])


def _no_constant(name):
    raise ValueError(f"{name} is not JSON")


KEYS_CHUNK = 1 << 12
"""Segments of the key lists decoded in one pass (a longer list is decoded alone)."""


def _read_keys(body: bytes, F: int, J: int) -> list:
    r = Reader(body, "KEYS")
    L = r.u32()
    if L > 3 * J:
        raise FormatError(f"KEYS: {L} key lists for {J} joints")
    if F == 1 and L:
        raise FormatError("KEYS: a one-frame clip has no key lists")
    heads = []
    total = 0
    try:
        for i in range(L):
            n, dmin, dbits = r.unpack("IIB")
            total += n
            if total > MAX_SEGMENTS:
                raise FormatError(f"KEYS: more than {MAX_SEGMENTS} segments in all")
            if not (1 <= n <= F - 1) or dmin < 1 or dbits > DBITS_MAX:
                raise FormatError(f"KEYS: list {i} has bad fields (n {n}, dmin {dmin}, dbits {dbits})")
            start = r.pos
            buf = r.take((n * dbits + 7) // 8)
            if n * dbits & 7 and buf[-1] >> (n * dbits & 7):
                raise FormatError(f"KEYS list {i} has nonzero padding bits")
            heads.append((n, dmin, dbits, 8 * start))
        r.done()
    except FormatError as e:
        # the lists before the refusal are checked first (each list is checked as it is read)
        _key_frames(body, heads, F)
        raise e
    return _key_frames(body, heads, F)


def _key_frames(body: bytes, heads: list, F: int) -> list:
    """The key frames of the key lists ``heads`` ((n, dmin, dbits, first bit) each) of the KEYS
    body ``body``; refuses the first that does not end at frame ``F - 1``."""
    out = []
    words = words_of(body) if heads else None
    i = 0
    while i < len(heads):
        e, m = i + 1, heads[i][0]
        while e < len(heads) and m + heads[e][0] <= KEYS_CHUNK:
            m += heads[e][0]
            e += 1
        n, dmin, dbits, start = (np.array(x, dtype=np.int64) for x in zip(*heads[i:e]))
        first = np.cumsum(n) - n
        fw = np.repeat(dbits, n)
        k = np.arange(int(n.sum())) - np.repeat(first, n)
        c = get_fields(words, np.repeat(start, n) + k * fw, fw).astype(np.int64) + np.repeat(dmin, n)
        cs = np.cumsum(c)
        for a, m in zip(first.tolist(), n.tolist()):
            f = np.empty(m + 1, dtype=np.int64)
            f[0] = 0
            f[1:] = cs[a:a + m] - (cs[a - 1] if a else 0)
            if f[-1] != F - 1:
                raise FormatError(f"KEYS: list {i} ends at frame {f[-1]}, not {F - 1}")
            out.append(f)
            i += 1
    return out


def _list_of(r: Reader, lists: list) -> int:
    k = r.u32()
    if k >= len(lists):
        raise FormatError(f"{r.what}: key list {k} does not exist ({len(lists)} lists)")
    return k


def _read_modes(r: Reader, J: int) -> np.ndarray:
    m = np.frombuffer(r.take(J), dtype=np.uint8).astype(np.int64)
    if np.any(m > 2):
        raise FormatError(f"{r.what}: track mode is not 0, 1 or 2")
    return m


def _read_rots(body: bytes, J: int, lists: list, skeleton):
    r = Reader(body, "ROTS")
    m = _read_modes(r, J)
    keyed = m == 1
    const = ~keyed
    values = np.asarray(skeleton.rest_rotations, dtype=np.float64).copy()
    qbits = np.zeros(J, dtype=np.int64)
    cj, cf = [], []
    for j in np.nonzero(m == 0)[0]:
        qb = r.u8()
        if not (QBITS[0] <= qb <= QBITS[1]):
            raise FormatError(f"ROTS: joint {j}: constant width {qb} outside {QBITS[0]}..{QBITS[1]}")
        x = int.from_bytes(r.take((2 + 3 * qb + 7) // 8), "little")
        if x >> (2 + 3 * qb):
            raise FormatError(f"ROTS joint {j} has nonzero padding bits")
        mask = (1 << qb) - 1
        cj.append(j)
        cf.append((x & 3, x >> 2 & mask, x >> 2 + qb & mask, x >> 2 + 2 * qb & mask))
        qbits[j] = qb
    if cj:                                   # each value from its own fields and bits
        f = np.array(cf, dtype=np.uint64)
        values[cj] = dequantize_quaternions(f[:, 0], f[:, 1:], qbits[cj])
    tracks = _read_rot_tracks(r, body, np.nonzero(keyed)[0], lists)
    r.done()
    return const, values, tracks, m == 2, qbits


_WIDTH_SUM = [(h & 31) + (h >> 5 & 31) + (h >> 10 & 31) for h in range(1 << 3 * WIDTH_BITS)]
"""Sum of the three 5-bit widths packed in each 15-bit block head."""


def _read_rot_tracks(r: Reader, body: bytes, joints, lists: list) -> dict:
    """The keyed rotation tracks of ``joints`` read from ``r`` (over ``body``) on, in order:
    {joint: RotTrack}.  Each block's widths are read in turn (they set where the next block
    starts); then every velocity field of every track in one pass."""
    L = 8 * len(body)
    heads, bpos, bw = [], [], []
    for j in joints:
        k = _list_of(r, lists)
        qk, vstep = r.unpack("Bf")
        if not (QBITS[0] <= qk <= QBITS[1]):
            raise FormatError(f"ROTS: joint {j}: first-key width {qk} outside {QBITS[0]}..{QBITS[1]}")
        if not (math.isfinite(vstep) and vstep > 0):
            raise FormatError(f"ROTS: joint {j}: velocity quantum {vstep!r} is not finite and positive")
        n = len(lists[k]) - 1
        what = f"ROTS joint {j}"
        pos = 8 * r.pos
        need = 2 + 3 * qk
        if pos + need > L:
            raise FormatError(f"{what}: needs {need} more bits, only {L - pos} left")
        x = int.from_bytes(body[r.pos:r.pos + 13], "little")
        mask = (1 << qk) - 1
        heads.append((int(j), k, qk, float(vstep), n, x & 3,
                      (x >> 2 & mask, x >> 2 + qk & mask, x >> 2 + 2 * qk & mask)))
        pos += need
        last = n - BLOCK * ((n - 1) // BLOCK)   # segments in the last block
        for b0 in range(0, n, BLOCK):
            q = pos >> 3
            h = int.from_bytes(body[q:q + 3], "little") >> (pos & 7) & 0x7FFF
            need = (BLOCK if b0 + BLOCK < n else last) * _WIDTH_SUM[h]
            if pos + 3 * WIDTH_BITS + need > L:
                if pos + 3 * WIDTH_BITS > L:
                    raise FormatError(f"{what}: needs {3 * WIDTH_BITS} more bits, only {L - pos} left")
                raise FormatError(f"{what}: needs {need} more bits, only {L - pos - 3 * WIDTH_BITS} left")
            pos += 3 * WIDTH_BITS
            bpos.append(pos)
            bw.append(h)
            pos += need
        if pos & 7 and body[pos >> 3] >> (pos & 7):
            raise FormatError(f"{what} has nonzero padding bits")
        r.take((pos + 7) // 8 - r.pos)
    if not heads:
        return {}
    bpos = np.array(bpos, dtype=np.int64)
    h = np.array(bw, dtype=np.int64)
    W = np.stack([h & 31, h >> 5 & 31, h >> 10 & 31], axis=1)
    NB = len(h)
    n = np.array([x[4] for x in heads], dtype=np.int64)
    nb = (n + BLOCK - 1) // BLOCK
    cnt = np.full(NB, BLOCK, dtype=np.int64)
    cnt[np.cumsum(nb) - 1] = n - BLOCK * (nb - 1)
    s = np.empty((int(n.sum()), 3), dtype=np.int64)
    words = words_of(body)
    s0 = 0
    for b0 in range(0, NB, SEGMENT_CHUNK // BLOCK):
        b1 = min(NB, b0 + SEGMENT_CHUNK // BLOCK)
        pos, fw = _block_fields(W[b0:b1], cnt[b0:b1], bpos[b0:b1])
        u = get_fields(words, pos, fw).view(np.int64)
        half = _HALF[fw]
        u -= np.where(u >= half, half << 1, 0)
        s.reshape(-1)[s0:s0 + len(u)] = u
        s0 += len(u)
    tracks = {}
    seg = blk = 0
    for j, k, qk, vstep, n, qi, qc in heads:
        nb = (n + BLOCK - 1) // BLOCK
        tracks[j] = RotTrack(key_list=k, qbits=int(qk), q_index=int(qi), q_codes=np.array(qc, dtype=np.uint64),
                             vstep=vstep, s=s[seg:seg + n], vbits=W[blk:blk + nb])
        seg += n
        blk += nb
    return tracks


def _read_vecs(body: bytes, J: int, lists: list, what: str, rest_values):
    r = Reader(body, what)
    m = _read_modes(r, J)
    keyed = m == 1
    const = ~keyed
    C = int(np.sum(m == 0))
    cv = r.f64(3 * C).reshape(C, 3)
    check_finite(cv, what)
    values = np.asarray(rest_values, dtype=np.float64).copy()
    values[m == 0] = cv
    heads = []
    for j in np.nonzero(keyed)[0]:
        k = _list_of(r, lists)
        bx, by, bz, step, b0, b1, b2 = r.unpack("3Bf3f")
        if max(bx, by, bz) > TBITS_MAX:
            raise FormatError(f"{what}: joint {j}: bad bit widths")
        if not (math.isfinite(step) and step > 0 and all(math.isfinite(x) for x in (b0, b1, b2))):
            raise FormatError(f"{what}: joint {j}: step or base is not finite (step > 0)")
        n1 = len(lists[k])
        nbits = n1 * (bx + by + bz)
        start = r.pos
        buf = r.take((nbits + 7) // 8)
        if nbits & 7 and buf[-1] >> (nbits & 7):
            raise FormatError(f"{what} joint {j} has nonzero padding bits")
        heads.append((int(j), k, (bx, by, bz), float(step), (b0, b1, b2), n1, 8 * start))
    if not heads:
        r.done()
        return const, values, {}, m == 2
    b = np.array([h[2] for h in heads], dtype=np.int64)
    n1 = np.array([h[5] for h in heads], dtype=np.int64)
    start = np.array([h[6] for h in heads], dtype=np.int64)
    rt = np.repeat(np.arange(len(heads)), n1)
    k = np.arange(len(rt)) - (np.cumsum(n1) - n1)[rt]
    pos = (start[rt] + k * b.sum(axis=1)[rt])[:, None] + (np.cumsum(b, axis=1) - b)[rt]
    u = get_fields(words_of(body), pos, b[rt])
    tracks = {}
    for i, (j, k, _, step, base, n, _) in enumerate(heads):
        a = int(n1[:i].sum())
        tracks[j] = VecTrack(key_list=k, bits=b[i], step=step, base=np.array(base), u=u[a:a + n])
    r.done()
    return const, values, tracks, m == 2
