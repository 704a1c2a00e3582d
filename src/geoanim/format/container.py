"""The ``.geoanim`` container: byte layout, quantization, validation.

The format is specified in ``docs/format-v1.md`` (versions 1.x); this module is its reference
implementation.  :func:`pack` turns a :class:`Contents` into bytes and
:func:`unpack` turns bytes back into a :class:`Contents` whose key arrays are
exactly what every decoder reconstructs (the encoder fits its metrics on
``unpack(pack(c))``, so decoder and encoder see the same numbers).

Everything is little-endian.  A file is a fixed 32-byte header, a stored
payload (optionally zlib- or xz-compressed) holding a sequence of tagged
sections, and a CRC-32 of all preceding bytes.  Every length is checked
against the bytes actually present before anything is allocated; any
malformed file raises :class:`~geoanim.errors.FormatError`.

Quantization (see ``docs/format-v1.md`` for the formulas and error bounds):
rotations by smallest-three with ``bits`` (8..16 or 32) bits per stored
component; translations and scales by ``tbits`` (16, or 32 when ``bits`` is
32) bits per component relative to each keyed track's [min, max] range.
Constant tracks are stored once as float64.
"""

from __future__ import annotations

import json
import lzma
import math
import struct
import zlib

import numpy as np

from ..core import quaternion as qm
from ..clip import Skeleton
from ..errors import FormatError, GeoanimError
from ..jsonio import json_ready
from .contents import (COMPRESSION, FLAG_REQUIRED, HEADER_SIZE, INTERP_CODES, MAGIC, MAX_FRAMES, MAX_JOINTS, MAX_RAW,
                       METRIC_RANGE, OBJECTIVE_CODES, ROT_BITS, SOURCE_CODES, TRAILER_SIZE, VERSION, VERSION_KEY_MASK,
                       VERSION_RATES, Contents)
from .quantize import (RATE_QUANTUM, TRAT_QUANTUM_MAX, delta_codes, dequantize_quaternions, dequantize_range,
                       pack_bits, quantize_quaternions, quantize_range, rotation_error_bound, stream_len,
                       translation_bits, undelta_codes, unpack_bits)

__all__ = [
    "MAGIC", "VERSION", "Contents", "pack", "unpack", "peek",
    "quantize_quaternions", "dequantize_quaternions", "rotation_error_bound",
    "translation_bits", "RATE_QUANTUM", "INTERP_CODES", "OBJECTIVE_CODES",
]


# ---------------------------------------------------------------------------
# contents
# ---------------------------------------------------------------------------


# ---------------------------------------------------------------------------
# quantization
# ---------------------------------------------------------------------------


# ---------------------------------------------------------------------------
# bit streams
# ---------------------------------------------------------------------------


# ---------------------------------------------------------------------------
# byte reader
# ---------------------------------------------------------------------------

class Reader:
    """Bounds-checked reader over a bytes object (every read checks the length first)."""

    def __init__(self, data: bytes, what: str):
        self.data = data
        self.pos = 0
        self.what = what

    def remaining(self) -> int:
        return len(self.data) - self.pos

    def take(self, n: int) -> bytes:
        if n < 0 or n > self.remaining():
            raise FormatError(f"{self.what}: needs {n} more bytes, only {self.remaining()} left")
        b = self.data[self.pos:self.pos + n]
        self.pos += n
        return b

    def unpack(self, fmt: str):
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt)))

    def u8(self) -> int:
        return self.unpack("B")[0]

    def u16(self) -> int:
        return self.unpack("H")[0]

    def u32(self) -> int:
        return self.unpack("I")[0]

    def i32(self) -> int:
        return self.unpack("i")[0]

    def f64(self, n: int = 1) -> np.ndarray:
        return np.frombuffer(self.take(8 * n), dtype="<f8").astype(np.float64)

    def string(self, width: str = "H") -> str:
        n = self.unpack(width)[0]
        try:
            return self.take(n).decode("utf-8")
        except UnicodeDecodeError:
            raise FormatError(f"{self.what}: a name is not valid UTF-8") from None

    def done(self):
        if self.remaining():
            raise FormatError(f"{self.what}: {self.remaining()} unexpected trailing bytes")


def str_bytes(text: str, width: str = "H") -> bytes:
    b = text.encode("utf-8")
    limit = 0xFFFF if width == "H" else 0xFFFFFFFF
    if len(b) > limit:
        raise GeoanimError(f"name too long for the container ({len(b)} bytes)")
    return struct.pack("<" + width, len(b)) + b


def check_finite(a: np.ndarray, what: str):
    if not np.all(np.isfinite(a)):
        raise FormatError(f"{what} contains a non-finite number")


# ---------------------------------------------------------------------------
# sections
# ---------------------------------------------------------------------------

def _head(c: Contents) -> bytes:
    flags = 1 if c.scales is not None else 0
    return (struct.pack("<dIIIBBBBB", float(c.fps), int(c.frames), c.joints, c.keyframes,
                        int(c.bits), INTERP_CODES[c.interp], OBJECTIVE_CODES.get(c.objective, 255),
                        SOURCE_CODES.get(c.source_format, 0), flags)
            + str_bytes(c.name, "I"))


def _keys(c: Contents) -> bytes:
    return np.asarray(c.key_frames, dtype="<u4").tobytes()


def skeleton_body(c: Contents) -> bytes:
    sk = c.skeleton
    J = sk.joints
    out = [struct.pack("<B", (1 if sk.bvh_channels is not None else 0)
                       | (2 if sk.gltf_nodes is not None else 0))]
    for j in range(J):
        end = sk.end_sites[j] if sk.end_sites is not None else None
        node = sk.gltf_nodes[j] if sk.gltf_nodes is not None else None
        chans = sk.bvh_channels[j] if sk.bvh_channels is not None else None
        f = ((1 if c.animated_rotation[j] else 0) | (2 if c.animated_translation[j] else 0)
             | (4 if c.animated_scale[j] else 0) | (8 if end is not None else 0)
             | (16 if node is not None else 0) | (32 if chans is not None else 0))
        out.append(str_bytes(sk.names[j]))
        out.append(struct.pack("<iB", int(sk.parents[j]), f))
        out.append(np.concatenate([sk.offsets[j], sk.rest_rotations[j], sk.rest_scales[j]])
                   .astype("<f8").tobytes())
        if end is not None:
            out.append(np.asarray(end, dtype="<f8").reshape(3).tobytes())
        if node is not None:
            out.append(struct.pack("<I", int(node)))
        if chans is not None:
            chans = list(chans)
            if len(chans) > 255:
                raise GeoanimError(f"joint {sk.names[j]!r} has more than 255 BVH channels")
            out.append(struct.pack("<B", len(chans)))
            for ch in chans:
                out.append(str_bytes(str(ch)))
    return b"".join(out)


def _metr(c: Contents) -> bytes:
    J = c.joints
    rec = np.zeros(J, dtype=np.dtype([("b", "<f8"), ("g", "<f8"), ("s", "u1")]))
    rec["b"] = c.beta
    rec["g"] = c.gamma
    rec["s"] = c.side
    return rec.tobytes()


def _keyed_streams(codes_list, bits: int, T: int, K: int, filt: int) -> bytes:
    out = []
    for n in codes_list:
        if filt:
            n = delta_codes(n, bits, T, K)
        out.append(pack_bits(n, bits))
    return b"".join(out)


def _rots(c: Contents, sel=None) -> bytes:
    K, bits = c.keyframes, int(c.bits)
    const = np.asarray(c.rot_const, dtype=bool)
    keyed = np.nonzero(~const)[0]
    T = len(keyed)
    out = [struct.pack("<B", c.filter), const.astype(np.uint8).tobytes()]
    out.append(np.asarray(c.rotations[0, const], dtype="<f8").tobytes())
    if T and sel is not None:     # per-bone key mask, only the kept entries (KMSK)
        q = np.asarray(c.rotations[:, keyed], dtype=np.float64).transpose(1, 0, 2)[sel]
        idx, n = quantize_quaternions(q, bits)
        first = np.nonzero(sel)[1] == 0
        out.append(_ragged_streams([idx.astype(np.uint64)], 2, first, c.filter))
        out.append(_ragged_streams([n[:, 0], n[:, 1], n[:, 2]], bits, first, c.filter))
    elif T:
        q = np.asarray(c.rotations[:, keyed], dtype=np.float64).transpose(1, 0, 2).reshape(-1, 4)
        idx, n = quantize_quaternions(q, bits)
        out.append(_keyed_streams([idx.astype(np.uint64)], 2, T, K, c.filter))
        out.append(_keyed_streams([n[:, 0], n[:, 1], n[:, 2]], bits, T, K, c.filter))
    return b"".join(out)


def _key_selection(c: Contents):
    """(T, K) bool mask of the keyed joints (ROTS order), or None when every keyed joint has
    every key (then no KMSK is written and the file is version 1.0)."""
    m = getattr(c, "key_mask", None)
    if m is None:
        return None
    m = np.asarray(m, dtype=bool)
    if m.shape != (c.keyframes, c.joints):
        raise GeoanimError(f"key mask has shape {m.shape}, expected {(c.keyframes, c.joints)}")
    sel = m[:, ~np.asarray(c.rot_const, dtype=bool)].T
    if sel.size == 0 or sel.all():
        return None
    if not (sel[:, 0].all() and sel[:, -1].all()):
        raise GeoanimError("key mask: every joint must keep the first and the last key")
    if c.interp != "geodesic":
        raise GeoanimError("per-bone key times (key mask) need the piecewise geodesic mode")
    return sel


def _kmsk(sel: np.ndarray) -> bytes:
    """T rows of K bits (LSB first), each row padded with zero bits to whole bytes."""
    return np.packbits(sel.astype(np.uint8), axis=1, bitorder="little").tobytes()


def _read_kmsk(body: bytes, T: int, K: int) -> np.ndarray:
    row = (K + 7) // 8
    if T == 0 or len(body) != T * row:
        raise FormatError(f"KMSK has {len(body)} bytes, expected {T * row} "
                          f"({T} keyed joints x {row} bytes)")
    b = np.unpackbits(np.frombuffer(body, dtype=np.uint8).reshape(T, row), axis=1,
                      bitorder="little")
    if np.any(b[:, K:]):
        raise FormatError("KMSK: padding bits are not 0")
    sel = b[:, :K].astype(bool)
    if not (sel[:, 0].all() and sel[:, -1].all()):
        raise FormatError("KMSK: a joint's first or last key is masked")
    return sel


def _track_start(first: np.ndarray) -> np.ndarray:
    """Index of the first value of each value's track (``first``: (N,) bool, first[0] True)."""
    return np.maximum.accumulate(np.where(first, np.arange(len(first)), 0))


def _ragged_streams(codes_list, bits: int, first: np.ndarray, filt: int) -> bytes:
    out = []
    for n in codes_list:
        n = np.asarray(n, dtype=np.uint64)
        if filt:
            d = n.copy()
            d[1:] = n[1:] - n[:-1]                            # wraps modulo 2^64
            d[first] = n[first]
            n = d & np.uint64((1 << bits) - 1)
        out.append(pack_bits(n, bits))
    return b"".join(out)


def _ragged_undelta(d: np.ndarray, bits: int, first: np.ndarray) -> np.ndarray:
    cs = np.cumsum(d.astype(np.uint64), dtype=np.uint64)
    s = _track_start(first)
    base = cs[s] - d[s]                                      # sum before the track (mod 2^64)
    return (cs - base) & np.uint64((1 << bits) - 1)


def _ragged_continuous(q: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Hemisphere continuity along each track's kept keys (as ``make_continuous``), in place
    (``q`` is returned)."""
    flip = np.zeros(len(q), dtype=np.int64)
    flip[1:] = np.sum(q[1:] * q[:-1], axis=-1) < 0
    flip[first] = 0
    par = np.cumsum(flip)
    par = (par - par[_track_start(first)]) % 2
    flip = par == 1
    q[flip] = -q[flip]                   # in place: the values of np.where(flip, -q, q)
    return q


def _vecs(values: np.ndarray, const: np.ndarray, K: int, tbits: int, filt: int) -> bytes:
    const = np.asarray(const, dtype=bool)
    keyed = np.nonzero(~const)[0]
    T = len(keyed)
    out = [struct.pack("<BB", filt, tbits), const.astype(np.uint8).tobytes()]
    out.append(np.asarray(values[0, const], dtype="<f8").tobytes())
    if T:
        v = np.asarray(values[:, keyed], dtype=np.float64).transpose(1, 0, 2)   # (T, K, 3)
        lo = v.min(axis=1)
        hi = v.max(axis=1)
        out.append(np.concatenate([lo, hi], axis=1).astype("<f8").tobytes())
        n = quantize_range(v, lo[:, None, :], hi[:, None, :], tbits)         # (T, K, 3)
        out.append(_keyed_streams([n[..., a].reshape(-1) for a in range(3)], tbits, T, K, filt))
    return b"".join(out)


def xtra_body(c: Contents) -> bytes:
    return json.dumps(json_ready(c.extra), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=False, allow_nan=False).encode("utf-8")


def _vscl(c: Contents) -> bytes:
    """One byte ``round(8 * scale)`` per joint (smooth-mode key-velocity scale)."""
    v = np.asarray(c.vscale, dtype=np.float64)
    if v.shape != (c.joints,) or not np.all(np.isfinite(v)):
        raise GeoanimError(f"key-velocity scales must be {c.joints} finite numbers")
    n = np.round(v * 8.0)
    if np.any(n < 0) or np.any(n > 255) or np.any(np.abs(n - v * 8.0) > 1e-9):
        raise GeoanimError("key-velocity scales must be multiples of 1/8 in [0, 31.875]")
    return n.astype(np.uint8).tobytes()


def _vrul(c: Contents) -> bytes:
    """One byte per joint, the smooth mode's key-velocity rule (0 spline, 1 bessel,
    2 fitted)."""
    v = np.asarray(c.vrule)
    if v.shape != (c.joints,) or not np.all(np.isin(v, (0, 1, 2))):
        raise GeoanimError(f"key-velocity rules must be {c.joints} values 0, 1 or 2")
    return v.astype(np.uint8).tobytes()


def _rate_joints(c: Contents) -> np.ndarray:
    """Joints whose rate offsets VRAT stores: keyed joints with rule 2, ascending."""
    if c.vrule is None:
        return np.zeros(0, dtype=np.int64)
    return np.nonzero((np.asarray(c.vrule) == 2) & ~np.asarray(c.rot_const, dtype=bool))[0]


_RATE_WIDTHS = {1: "<i1", 2: "<i2", 4: "<i4"}


def _vrat(c: Contents) -> bytes:
    """``f64`` quantum, ``u8`` width (1, 2 or 4), then the rule-2 joints' offsets,
    each joint's K keys x 3 components as signed little-endian integers of that width."""
    qn = float(c.vrate_quantum)
    if not (math.isfinite(qn) and 0.0 < qn <= 1.0):
        raise GeoanimError("the rate-offset quantum must be in (0, 1] rad")
    jj = _rate_joints(c)
    K = c.keyframes
    v = np.asarray(c.vrate)
    if v.shape != (K, c.joints, 3):
        raise GeoanimError(f"rate offsets must have shape ({K}, {c.joints}, 3)")
    return _ints(qn, np.ascontiguousarray(np.moveaxis(v[:, jj], 1, 0)), "rate")


def _ints(qn: float, n: np.ndarray, what: str) -> bytes:
    """``f64 quantum``, ``u8 width``, then ``n`` as signed little-endian ints of that width
    (the smallest of 1, 2, 4 bytes that holds every value; non-integers and values beyond
    ±(2^31 - 1) are refused)."""
    a = np.asarray(n)
    if a.dtype.kind not in "iu":
        if a.dtype.kind != "f" or not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
            raise GeoanimError(f"{what} offsets must be integers")
    lim = 2 ** 31 - 1
    if a.size and not (np.all(a >= -lim) and np.all(a <= lim)):
        raise GeoanimError(f"{what} offsets exceed the 32-bit range")
    a = a.astype(np.int64)
    big = int(np.max(np.abs(a))) if a.size else 0
    width = 1 if big <= 127 else 2 if big <= 32767 else 4
    return struct.pack("<dB", qn, width) + a.astype(_RATE_WIDTHS[width]).tobytes()


def _trat(c: Contents) -> bytes:
    """The smooth mode's translation slope offsets (TRAT), laid out as VRAT with
    the translation-keyed joints (TRAN track mode 0) and a quantum in file units."""
    qn = float(c.trate_quantum)
    if not (math.isfinite(qn) and 0.0 < qn <= TRAT_QUANTUM_MAX):
        raise GeoanimError(f"the translation-offset quantum must be in (0, {TRAT_QUANTUM_MAX:.3g}]")
    jj = np.nonzero(~np.asarray(c.trans_const, dtype=bool))[0]
    v = np.asarray(c.trate)
    if v.shape != (c.keyframes, c.joints, 3):
        raise GeoanimError(f"translation offsets must have shape ({c.keyframes}, {c.joints}, 3)")
    return _ints(qn, np.ascontiguousarray(np.moveaxis(v[:, jj], 1, 0)), "translation")


def _read_ints(tag: str, body: bytes, jj: np.ndarray, J: int, K: int, qmax: float, unit: str,
               tracks: str):
    """(offsets (K, J, 3) int64, quantum) of a VRAT / TRAT body: ``f64 quantum`` in
    ``(0, qmax]``, ``u8 width`` (1, 2, 4), then ``len(jj)`` tracks of K x 3 integers."""
    if len(body) < 9:
        raise FormatError(f"{tag} has {len(body)} bytes, fewer than its 9-byte head")
    qn, width = struct.unpack_from("<dB", body)
    if not (math.isfinite(qn) and 0.0 < qn <= qmax):
        raise FormatError(f"{tag}: the quantum is not in (0, {qmax:.3g}] {unit}")
    if width not in _RATE_WIDTHS:
        raise FormatError(f"{tag}: the integer width {width} is not 1, 2 or 4")
    T = len(jj)
    if len(body) != 9 + width * 3 * K * T:
        raise FormatError(f"{tag} has {len(body)} bytes, expected {9 + width * 3 * K * T}"
                          f" ({T} {tracks}, {K} keys, width {width})")
    out = np.zeros((K, J, 3), dtype=np.int64)
    if T:
        n = np.frombuffer(body, dtype=_RATE_WIDTHS[width], offset=9).astype(np.int64)
        out[:, jj] = np.moveaxis(n.reshape(T, K, 3), 0, 1)
    return out, float(qn)


def section(tag: bytes, body: bytes, required: bool = True) -> bytes:
    return tag + struct.pack("<IQ", FLAG_REQUIRED if required else 0, len(body)) + body


# ---------------------------------------------------------------------------
# pack
# ---------------------------------------------------------------------------

def _validate(c: Contents):
    J, K, F = c.joints, c.keyframes, int(c.frames)
    if int(c.bits) not in ROT_BITS:
        raise GeoanimError(f"rotation bits must be 8 to 16 or 32, got {c.bits}")
    if c.interp not in INTERP_CODES:
        raise GeoanimError(f"unknown interpolation mode {c.interp!r}")
    kf = np.asarray(c.key_frames)
    if not (1 <= K <= F and kf[0] == 0 and kf[-1] == F - 1 and np.all(np.diff(kf) > 0)):
        raise GeoanimError("key frames must be strictly increasing from 0 to frames - 1")
    if c.rotations.shape != (K, J, 4) or c.translations.shape != (K, J, 3):
        raise GeoanimError("key arrays do not match the key and joint counts")
    if c.scales is not None and c.scales.shape != (K, J, 3):
        raise GeoanimError("key scales do not match the key and joint counts")
    lo, hi = METRIC_RANGE
    b, g = np.asarray(c.beta), np.asarray(c.gamma)
    if not (np.all(np.isfinite(b)) and np.all(np.isfinite(g)) and np.all(b >= lo)
            and np.all(g >= lo) and np.all(b <= hi) and np.all(g <= hi)):
        raise GeoanimError(f"metric parameters must be between {lo:g} and {hi:g}")
    km = getattr(c, "key_mask", None)     # masked rotation entries are not stored
    rv = c.rotations if km is None or np.shape(km) != (K, J) else c.rotations[np.asarray(km, bool)]
    for a in (rv, c.translations, c.scales):
        if a is not None and not np.all(np.isfinite(a)):
            raise GeoanimError("the clip contains non-finite values")


def pack(c: Contents) -> bytes:
    """Serialise ``c`` (see ``docs/format-v1.md``).  Deterministic: the same contents
    give the same bytes.  ``c.filter`` -1 (auto) tries both filters and keeps
    the smaller file (ties: no filter).  Sets ``c.stored_compression``."""
    if c.filter not in (-1, 0, 1):
        raise GeoanimError(f"unknown stream filter {c.filter!r}")
    if c.filter == -1:
        best = None
        for f in (0, 1):
            c.filter = f
            try:
                data = _pack(c)
            finally:
                c.filter = -1
            if best is None or len(data) < len(best[0]):
                best = (data, c.stored_compression)
        c.stored_compression = best[1]
        return best[0]
    return _pack(c)


def _pack(c: Contents) -> bytes:
    _validate(c)
    K = c.keyframes
    tb = translation_bits(int(c.bits))
    sel = _key_selection(c)           # per-bone key mask (None: version 1.0 layout)
    parts = [
        section(b"HEAD", _head(c)),
        section(b"KEYS", _keys(c)),
        section(b"SKEL", skeleton_body(c)),
        section(b"METR", _metr(c)),
    ] + ([section(b"KMSK", _kmsk(sel))] if sel is not None else []) + [
        section(b"ROTS", _rots(c, sel)),
        section(b"TRAN", _vecs(c.translations, c.trans_const, K, tb, c.filter)),
    ]
    if c.scales is not None:
        parts.append(section(b"SCAL", _vecs(c.scales, c.scale_const, K, tb, c.filter)))
    if c.extra:
        parts.append(section(b"XTRA", xtra_body(c), required=False))
    has_vscl = c.vscale is not None and bool(np.any(np.asarray(c.vscale, dtype=np.float64) != 1.0))
    has_vrul = c.vrule is not None and bool(np.any(np.asarray(c.vrule) != 0))
    if (has_vscl or has_vrul) and c.interp != "smooth":
        raise GeoanimError("key-velocity scales and rules are only defined for the smooth mode")
    if has_vscl:
        parts.append(section(b"VSCL", _vscl(c)))
    if has_vrul:
        parts.append(section(b"VRUL", _vrul(c)))
    has_vrat = len(_rate_joints(c)) > 0
    if has_vrat:
        if c.vrate is None:
            raise GeoanimError("rule-2 joints need rate offsets")
        parts.append(section(b"VRAT", _vrat(c)))
    has_trat = c.trate is not None and bool(np.any(~np.asarray(c.trans_const, dtype=bool)))
    if has_trat:
        if c.interp != "smooth":
            raise GeoanimError("translation slope offsets are only defined for the smooth mode")
        parts.append(section(b"TRAT", _trat(c)))
    payload = b"".join(parts)
    candidates = {}
    if c.compression in ("auto", "none"):
        candidates[0] = payload
    if c.compression in ("auto", "zlib"):
        candidates[1] = zlib.compress(payload, 9)
    if c.compression in ("auto", "xz"):
        candidates[2] = lzma.compress(payload, format=lzma.FORMAT_XZ, check=lzma.CHECK_NONE,
                                      preset=9 | lzma.PRESET_EXTREME)
    if not candidates:
        raise GeoanimError(f"unknown compression {c.compression!r}")
    method = min(candidates, key=lambda m: (len(candidates[m]), m))
    stored = candidates[method]
    c.stored_compression = COMPRESSION[method]
    ver = VERSION_RATES if has_vrat or has_trat else VERSION if sel is None and not has_vrul else VERSION_KEY_MASK
    header = (MAGIC + struct.pack("<HHB3xQQ", ver[0], ver[1], method,
                                  len(stored), len(payload)))
    body = header + stored
    return body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)


def payload_sizes(c: Contents) -> dict:
    """Size in bytes of the container with each entropy stage (for measurements)."""
    out = {}
    for m in ("none", "zlib", "xz"):
        saved = c.compression
        c.compression = m
        try:
            out[m] = len(pack(c))
        finally:
            c.compression = saved
    return out


# ---------------------------------------------------------------------------
# unpack
# ---------------------------------------------------------------------------

def peek(data: bytes, path: str | None = None):
    """Check magic, version, lengths and checksum; return ``(version, method, payload)``
    with the payload decompressed.  Raises FormatError on any problem."""
    try:
        return _peek(data)
    except GeoanimError as e:
        raise e.with_path(path) if path else e


def _peek(data: bytes):
    data = bytes(data)
    major, minor = framed_version(data)
    if major != VERSION[0]:
        raise FormatError(f"unsupported .geoanim major version {major}.{minor}"
                          f" (this geoanim reads version {VERSION[0]}.x)")
    method, payload = framed_payload(data, tuple(COMPRESSION))
    return (major, minor), COMPRESSION[method], payload


def framed_version(data: bytes) -> tuple:
    """``(major, minor)`` of a container: checks the magic and that the header is there."""
    if len(data) < len(MAGIC) or not data.startswith(MAGIC):
        raise FormatError("not a .geoanim container (wrong magic)")
    if len(data) < HEADER_SIZE + TRAILER_SIZE:
        raise FormatError(f"truncated .geoanim container ({len(data)} bytes)")
    return struct.unpack("<HH", data[8:12])


def framed_payload(data: bytes, methods: tuple, reserved_zero: bool = False) -> tuple:
    """``(method, payload)``: checks the stored length against the file size, the CRC, (with
    ``reserved_zero``) the reserved header bytes, that the compression is one of ``methods``
    (0 none, 1 zlib, 2 xz) and ``R <= MAX_RAW``, and decompresses at most ``R + 1`` bytes: the
    result must be exactly ``R`` bytes and the stream must end exactly at the payload's end."""
    method, stored_len, raw_len = struct.unpack("<B3xQQ", data[12:HEADER_SIZE])
    expect = HEADER_SIZE + stored_len + TRAILER_SIZE
    if stored_len > len(data) or expect != len(data):
        if expect > len(data):
            raise FormatError(f"truncated .geoanim container: header announces {expect} bytes,"
                              f" the file has {len(data)}")
        raise FormatError(f".geoanim container has {len(data) - expect} bytes after its end")
    crc = struct.unpack("<I", data[-4:])[0]
    if zlib.crc32(data[:-4]) & 0xFFFFFFFF != crc:
        raise FormatError("corrupted .geoanim container (checksum mismatch)")
    if reserved_zero and data[13:16] != b"\0\0\0":
        raise FormatError("reserved header bytes are not 0")
    if method not in methods:
        raise FormatError(f"unknown compression method {method} (this version: "
                          + ", ".join(f"{m} {COMPRESSION[m]}" for m in methods) + ")")
    if raw_len > MAX_RAW:
        raise FormatError(f"payload of {raw_len} bytes is larger than the limit")
    stored = data[HEADER_SIZE:HEADER_SIZE + stored_len]
    if method == 0:
        if raw_len != stored_len:
            raise FormatError("uncompressed payload length does not match the header")
        return method, stored
    try:
        if method == 1:
            d = zlib.decompressobj()
            payload = d.decompress(stored, raw_len + 1)
            ok = d.eof and not d.unused_data and not d.unconsumed_tail
        else:
            d = lzma.LZMADecompressor(format=lzma.FORMAT_XZ, memlimit=1 << 28)
            payload = d.decompress(stored, max_length=raw_len + 1)
            ok = d.eof and not d.unused_data
    except (zlib.error, lzma.LZMAError) as e:
        raise FormatError(f"payload does not decompress: {e}") from None
    if not ok or len(payload) != raw_len:
        raise FormatError("decompressed payload length does not match the header")
    return method, payload


def read_sections(payload: bytes):
    r = Reader(payload, "payload")
    out = {}
    while r.remaining():
        tag = r.take(4)
        flags, length = r.unpack("IQ")
        if length > r.remaining():
            raise FormatError(f"section {tag!r} claims {length} bytes, only {r.remaining()} left")
        body = r.take(length)
        try:
            name = tag.decode("ascii")
        except UnicodeDecodeError:
            raise FormatError(f"bad section tag {tag!r}") from None
        if name in out:
            raise FormatError(f"duplicate section {name}")
        out[name] = (flags, body)
    return out


KNOWN = ("HEAD", "KEYS", "SKEL", "METR", "ROTS", "TRAN", "SCAL", "XTRA", "VSCL", "VRUL", "KMSK",
         "VRAT", "TRAT")


def unpack(data: bytes, path: str | None = None) -> Contents:
    """Parse and validate a container; returns its :class:`Contents` (decoded keys).

    Raises :class:`~geoanim.errors.FormatError` (with ``path``) for a wrong
    magic, an unknown major version, a length mismatch, a checksum mismatch
    or any inconsistent field.  Unknown optional sections are skipped.
    """
    try:
        with np.errstate(all="ignore"):      # absurd stored numbers are refused, not warned about
            return _unpack(data)
    except GeoanimError as e:
        raise e.with_path(path) if path else e


def _unpack(data: bytes) -> Contents:
    version, method, payload = _peek(data)
    secs = read_sections(payload)
    for name, (flags, _) in secs.items():
        if name not in KNOWN and flags & FLAG_REQUIRED:
            raise FormatError(f"unknown required section {name!r} (written by a newer geoanim)")
    for name in ("HEAD", "KEYS", "SKEL", "METR", "ROTS", "TRAN"):
        if name not in secs:
            raise FormatError(f"missing section {name}")

    r = Reader(secs["HEAD"][1], "HEAD")
    fps, F, J, K, bits, interp, objective, source, flags = r.unpack("dIIIBBBBB")
    name = r.string("I")
    r.done()
    if not (math.isfinite(fps) and fps > 0 and math.isfinite(1.0 / fps)):
        raise FormatError(f"frame rate {fps!r} is not positive with a finite frame time")
    if not (1 <= F <= MAX_FRAMES and 1 <= K <= F and 1 <= J <= MAX_JOINTS):
        raise FormatError(f"bad counts: {F} frames, {K} keys, {J} joints")
    if bits not in ROT_BITS:
        raise FormatError(f"bad rotation bit count {bits}")
    interp_names = {v: k for k, v in INTERP_CODES.items()}
    if interp not in interp_names:
        raise FormatError(f"unknown interpolation mode {interp}")
    if flags & ~1:
        raise FormatError(f"unknown clip flags {flags:#x}")
    has_scales = bool(flags & 1)
    if has_scales and "SCAL" not in secs:
        raise FormatError("missing section SCAL")

    kb = secs["KEYS"][1]
    if len(kb) != 4 * K:
        raise FormatError(f"KEYS has {len(kb)} bytes, expected {4 * K}")
    key_frames = np.frombuffer(kb, dtype="<u4").astype(np.int64)
    if key_frames[0] != 0 or key_frames[-1] != F - 1 or np.any(np.diff(key_frames) <= 0):
        raise FormatError("key frames are not strictly increasing from 0 to frames - 1")

    skeleton, anim = read_skeleton(secs["SKEL"][1], J)

    mb = secs["METR"][1]
    if len(mb) != 17 * J:
        raise FormatError(f"METR has {len(mb)} bytes, expected {17 * J}")
    rec = np.frombuffer(mb, dtype=np.dtype([("b", "<f8"), ("g", "<f8"), ("s", "u1")]))
    beta = rec["b"].astype(np.float64)
    gamma = rec["g"].astype(np.float64)
    side = rec["s"].astype(np.int8)
    lo, hi = METRIC_RANGE
    if not (np.all(np.isfinite(beta)) and np.all(np.isfinite(gamma)) and np.all(beta >= lo)
            and np.all(gamma >= lo) and np.all(beta <= hi) and np.all(gamma <= hi)):
        raise FormatError(f"metric parameters are not between {lo:g} and {hi:g}")
    if np.any(side > 1):
        raise FormatError("metric side is not 0 or 1")

    kmsk = secs["KMSK"][1] if "KMSK" in secs else None      # per-bone key mask
    if kmsk is not None and interp_names[interp] != "geodesic":
        raise FormatError("KMSK (per-bone key times) is only defined for the piecewise geodesic mode")
    rotations, rot_const, filt, key_mask = _read_rots(secs["ROTS"][1], J, K, bits, kmsk)
    tb = translation_bits(bits)
    translations, trans_const = _read_vecs(secs["TRAN"][1], J, K, tb, "TRAN")
    scales = scale_const = None
    if has_scales:
        scales, scale_const = _read_vecs(secs["SCAL"][1], J, K, tb, "SCAL")
    extra = {}
    if "XTRA" in secs:
        try:
            extra = json.loads(secs["XTRA"][1].decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise FormatError("XTRA is not valid JSON") from None
        if not isinstance(extra, dict):
            raise FormatError("XTRA is not a JSON object")
    vscale = None
    if "VSCL" in secs:
        vb = secs["VSCL"][1]
        if len(vb) != J:
            raise FormatError(f"VSCL has {len(vb)} bytes, expected {J}")
        vscale = np.frombuffer(vb, dtype=np.uint8).astype(np.float64) / 8.0
    vrule = None
    if "VRUL" in secs:
        rb = secs["VRUL"][1]
        if len(rb) != J:
            raise FormatError(f"VRUL has {len(rb)} bytes, expected {J}")
        vrule = np.frombuffer(rb, dtype=np.uint8).astype(np.int64)
        if np.any(vrule > 2):
            raise FormatError("VRUL holds a key-velocity rule other than 0, 1 or 2")
    if (vscale is not None or vrule is not None) and interp_names[interp] != "smooth":
        raise FormatError("VSCL / VRUL are only defined for the smooth mode")
    rate_jj = np.zeros(0, dtype=np.int64) if vrule is None else \
        np.nonzero((vrule == 2) & ~np.asarray(rot_const, dtype=bool))[0]
    vrate, vq = None, RATE_QUANTUM
    if "VRAT" in secs:
        if len(rate_jj) == 0:
            raise FormatError("VRAT without a keyed joint of key-velocity rule 2")
        vrate, vq = _read_ints("VRAT", secs["VRAT"][1], rate_jj, J, K, 1.0, "rad",
                               "joints with rule 2")
    elif len(rate_jj):
        raise FormatError("key-velocity rule 2 without its VRAT section")
    trate, tq = None, 1.0
    if "TRAT" in secs:
        if interp_names[interp] != "smooth":
            raise FormatError("TRAT is only defined for the smooth mode")
        tj = np.nonzero(~np.asarray(trans_const, dtype=bool))[0]
        if len(tj) == 0:
            raise FormatError("TRAT without a keyed translation track")
        trate, tq = _read_ints("TRAT", secs["TRAT"][1], tj, J, K, TRAT_QUANTUM_MAX, "file units",
                               "keyed translation tracks")
    src_names = {v: k for k, v in SOURCE_CODES.items()}
    obj_names = {v: k for k, v in OBJECTIVE_CODES.items()}
    return Contents(
        fps=float(fps), frames=int(F), key_frames=key_frames, skeleton=skeleton,
        animated_rotation=anim[0], animated_translation=anim[1], animated_scale=anim[2],
        beta=beta, gamma=gamma, side=side, rotations=rotations, rot_const=rot_const,
        translations=translations, trans_const=trans_const, scales=scales,
        scale_const=scale_const, bits=int(bits), interp=interp_names[interp],
        objective=obj_names.get(objective, "unknown"), name=name,
        source_format=src_names.get(source, ""), extra=extra, filter=filt,
        compression=method, version=version, stored_compression=method, vscale=vscale,
        vrule=vrule, vrate=vrate, vrate_quantum=vq, trate=trate, trate_quantum=tq,
        key_mask=key_mask)


def read_skeleton(body: bytes, J: int):
    r = Reader(body, "SKEL")
    sflags = r.u8()
    if sflags & ~3:
        raise FormatError(f"unknown skeleton flags {sflags:#x}")
    names, parents, offsets, rest_r, rest_s = [], [], [], [], []
    ends, nodes, chans = [], [], []
    anim = np.zeros((3, J), dtype=bool)
    for j in range(J):
        names.append(r.string())
        p, f = r.unpack("iB")
        if not (-1 <= p < j):
            raise FormatError(f"joint {j}: parent {p} is not before it")
        if f & ~63:
            raise FormatError(f"joint {j}: unknown flags {f:#x}")
        parents.append(p)
        v = r.f64(10)
        check_finite(v, "SKEL")
        offsets.append(v[:3])
        rr = v[3:7]
        n = np.linalg.norm(rr)
        if not (0.5 < n < 2.0):
            raise FormatError(f"joint {j}: rest rotation is not a unit quaternion")
        rest_r.append(rr / n)
        rest_s.append(v[7:10])
        anim[:, j] = [bool(f & 1), bool(f & 2), bool(f & 4)]
        if f & 8:
            e = r.f64(3)
            check_finite(e, "SKEL")
            ends.append(e)
        else:
            ends.append(None)
        nodes.append(r.u32() if f & 16 else None)
        if f & 32:
            n = r.u8()
            chans.append(tuple(r.string() for _ in range(n)))
        else:
            chans.append(None)
    r.done()
    if len(set(names)) != J:
        raise FormatError("duplicate joint names")
    try:
        sk = Skeleton(names=names, parents=np.array(parents, dtype=np.int64),
                      offsets=np.array(offsets), rest_rotations=np.array(rest_r),
                      rest_scales=np.array(rest_s), end_sites=ends,
                      bvh_channels=chans if sflags & 1 else None,
                      gltf_nodes=nodes if sflags & 2 else None)
    except GeoanimError as e:
        raise FormatError(e.message) from None
    return sk, anim


def const_mask(r: Reader, J: int) -> np.ndarray:
    m = np.frombuffer(r.take(J), dtype=np.uint8)
    if np.any(m > 1):
        raise FormatError(f"{r.what}: track mode is not 0 or 1")
    return m.astype(bool)


def _read_rots(body: bytes, J: int, K: int, bits: int, kmsk: bytes | None = None):
    r = Reader(body, "ROTS")
    filt = r.u8()
    if filt > 1:
        raise FormatError(f"ROTS: unknown filter {filt}")
    const = const_mask(r, J)
    C = int(const.sum())
    T = J - C
    if kmsk is not None:              # only the entries whose KMSK bit is 1
        sel = _read_kmsk(kmsk, T, K)
        return _read_rots_masked(r, const, sel, J, K, bits, filt)
    need = 32 * C + (stream_len(T * K, 2) + 3 * stream_len(T * K, bits) if T else 0)
    if r.remaining() != need:
        raise FormatError(f"ROTS has {r.remaining()} bytes of data, expected {need}")
    cv = r.f64(4 * C).reshape(C, 4)
    check_finite(cv, "ROTS")
    nrm = np.linalg.norm(cv, axis=1)
    if np.any((nrm < 0.5) | (nrm > 2.0)):
        raise FormatError("ROTS: constant rotation is not a unit quaternion")
    out = np.empty((K, J, 4))
    out[:, const] = (cv / nrm[:, None])[None]
    if T:
        idx = unpack_bits(r.take(stream_len(T * K, 2)), T * K, 2)
        comps = [unpack_bits(r.take(stream_len(T * K, bits)), T * K, bits) for _ in range(3)]
        if filt:
            idx = undelta_codes(idx, 2, T, K)
            comps = [undelta_codes(n, bits, T, K) for n in comps]
        keyed = np.nonzero(~const)[0]
        step = max(1, ROT_READ_BLOCK // K)          # tracks per block (memory; per track exact)
        for t0 in range(0, T, step):
            t1 = min(T, t0 + step)
            n = slice(t0 * K, t1 * K)
            q = dequantize_quaternions(idx[n], np.stack([c[n] for c in comps], axis=1), bits)
            q = qm.make_continuous(q.reshape(t1 - t0, K, 4), axis=1)
            out[:, keyed[t0:t1]] = q.transpose(1, 0, 2)
    r.done()
    return out, const, filt, None


ROT_READ_BLOCK = 1 << 18
"""Quaternions dequantized per block by the ROTS reader (whole tracks; memory)."""


def _read_rots_masked(r, const, sel, J, K, bits, filt):
    """ROTS with a key mask: N = popcount(sel) stored entries; masked entries NaN."""
    C = int(const.sum())
    N = int(sel.sum())
    need = 32 * C + stream_len(N, 2) + 3 * stream_len(N, bits)
    if r.remaining() != need:
        raise FormatError(f"ROTS has {r.remaining()} bytes of data, expected {need} "
                          f"(KMSK keeps {N} keys)")
    cv = r.f64(4 * C).reshape(C, 4)
    check_finite(cv, "ROTS")
    nrm = np.linalg.norm(cv, axis=1)
    if np.any((nrm < 0.5) | (nrm > 2.0)):
        raise FormatError("ROTS: constant rotation is not a unit quaternion")
    out = np.full((K, J, 4), np.nan)
    out[:, const] = (cv / nrm[:, None])[None]
    first = np.nonzero(sel)[1] == 0
    idx = unpack_bits(r.take(stream_len(N, 2)), N, 2)
    comps = [unpack_bits(r.take(stream_len(N, bits)), N, bits) for _ in range(3)]
    if filt:
        idx = _ragged_undelta(idx, 2, first)
        comps = [_ragged_undelta(n, bits, first) for n in comps]
    q = dequantize_quaternions(idx, np.stack(comps, axis=1), bits)
    del idx, comps
    q = _ragged_continuous(q, first)
    # the stored entries in track order (KMSK's order) into out[key, joint], without a
    # (tracks, keys, 4) temporary (memory)
    tt, kk = np.nonzero(sel)
    at = kk * J + np.nonzero(~const)[0][tt]
    del tt, kk
    out.reshape(K * J, 4)[at] = q
    r.done()
    mask = np.ones((K, J), dtype=bool)
    mask[:, ~const] = sel.T
    return out, const, filt, mask


def _read_vecs(body: bytes, J: int, K: int, tbits: int, what: str):
    r = Reader(body, what)
    filt, tb = r.unpack("BB")
    if filt > 1:
        raise FormatError(f"{what}: unknown filter {filt}")
    if tb != tbits:
        raise FormatError(f"{what}: {tb} bits per component, expected {tbits}")
    const = const_mask(r, J)
    C = int(const.sum())
    T = J - C
    need = 24 * C + (48 * T + 3 * stream_len(T * K, tb) if T else 0)
    if r.remaining() != need:
        raise FormatError(f"{what} has {r.remaining()} bytes of data, expected {need}")
    cv = r.f64(3 * C).reshape(C, 3)
    check_finite(cv, what)
    out = np.empty((K, J, 3))
    out[:, const] = cv[None]
    if T:
        lohi = r.f64(6 * T).reshape(T, 6)
        check_finite(lohi, what)
        lo, hi = lohi[:, :3], lohi[:, 3:]
        if np.any(hi < lo):
            raise FormatError(f"{what}: track range with max < min")
        comps = [unpack_bits(r.take(stream_len(T * K, tb)), T * K, tb) for _ in range(3)]
        if filt:
            comps = [undelta_codes(n, tb, T, K) for n in comps]
        n = np.stack([c.reshape(T, K) for c in comps], axis=-1)              # (T, K, 3)
        v = dequantize_range(n, lo[:, None, :], hi[:, None, :], tb)
        if not np.all(np.isfinite(v)):
            raise FormatError(f"{what}: track range too large")
        out[:, ~const] = v.transpose(1, 0, 2)
    r.done()
    return out, const


def roundtrip(c: Contents) -> Contents:
    """``unpack(pack(c))`` without the entropy stage: the key values every decoder sees."""
    saved = c.compression, c.filter
    c.compression = "none"
    c.filter = 0 if c.filter == -1 else c.filter
    try:
        return unpack(pack(c))
    finally:
        c.compression, c.filter = saved
