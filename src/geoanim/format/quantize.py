"""Every quantization step and clamp of the ``.geoanim`` format in one place: rotations by
smallest-three, translations and scales relative to each keyed track's range, the bit
streams and their deltas, and the steps of the smooth mode's stored rate offsets
(``docs/format.md`` and ``docs/format-v1.md`` give the formulas and error bounds)."""

from __future__ import annotations

import math

import numpy as np

from ..clip import Clip
from ..core import quaternion as qm
from ..errors import FormatError

SQRT1_2 = math.sqrt(0.5)


RATE_QUANTUM = 2.0 ** -7
"""Step (rad) in which the writer stores the smooth mode's rule-2 rate offsets (VRAT) at
a mean key spacing of 4 frames; it scales with the spacing (``codec.rate_quanta``).
Rounding an offset moves an in-between by at most ``0.26 *`` the step (2.0e-3 rad,
0.12 deg, at this one); measured (when the writer used this step at every spacing) on
walk60 at step 8: 1.4 % more mean error than unquantized offsets, for a third fewer bytes
than the step of the 16-bit key bound.
Also the value read for a file without ``VRAT``."""


TRAT_QUANTUM_MAX = 1e12 / (2 ** 31 - 1)
"""Largest TRAT quantum: every stored offset then stays within the coordinate range of
:data:`geoanim.clip.MAX_COORDINATE` (1e12).  Writers clamp their step to it (clips of
translation ranges beyond ~1.9e6 file units then get a relatively finer step)."""


def translation_bits(bits: int) -> int:
    """Bits per translation / scale component for a rotation ``bits`` setting."""
    return 32 if bits > 16 else 16


def rotation_error_bound(bits: int) -> float:
    """Worst-case rotation angle (radians) of smallest-three with ``bits`` bits.

    Each stored component has error at most ``d = 1 / (sqrt(2) (2^bits - 1))``;
    the reconstructed largest component then errs by at most ``3 d`` (its
    partial derivatives are bounded by 1 because it is the largest), so the
    quaternion moves by at most ``sqrt(12) d`` and the rotation angle by at
    most ``4 asin(sqrt(12) d / 2)`` (normalisation only shrinks the error).
    """
    d = SQRT1_2 / (2.0 ** bits - 1.0)
    return 4.0 * math.asin(min(1.0, math.sqrt(12.0) * d / 2.0))


QUAT_BLOCK = 1 << 16
"""Quaternions (de)quantized per block: the temporaries stay bounded; each quaternion's codes
depend on it alone, so the results are those of one pass over all."""


def quantize_quaternions(q: np.ndarray, bits):
    """Smallest-three quantization.

    q: (N, 4) unit quaternions; ``bits``: an int, or (N,) ints (each quaternion's own).
    Returns ``(index (N,) uint8, codes (N, 3) uint64)``: ``index`` is the position (0..3 of
    w, x, y, z) of the largest magnitude component, made positive by flipping the sign of q;
    ``codes`` the other three components in increasing position order, each
    ``round((c * sqrt(2) + 1) / 2 * (2^bits - 1))`` clipped to ``[0, 2^bits - 1]`` (round half
    to even).  Blocks of :data:`QUAT_BLOCK`.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    N = len(q)
    scale = _scales(bits, N)
    if N <= QUAT_BLOCK:
        return _quantize_block(q, scale)
    idx = np.empty(N, dtype=np.uint8)
    codes = np.empty((N, 3), dtype=np.uint64)
    for a in range(0, N, QUAT_BLOCK):
        sl = slice(a, a + QUAT_BLOCK)
        idx[sl], codes[sl] = _quantize_block(q[sl], scale if np.ndim(scale) == 0 else scale[sl])
    return idx, codes


def _scales(bits, n):
    """``2^bits - 1`` as a float (``bits`` an int) or an (n, 1) float array (``bits`` (n,))."""
    if np.ndim(bits) == 0:
        return float(2 ** int(bits) - 1)
    b = np.asarray(bits, dtype=np.int64).reshape(-1)
    if len(b) != n:
        raise ValueError(f"{len(b)} bit counts for {n} quaternions")
    return (np.left_shift(np.int64(1), b) - 1).astype(np.float64)[:, None]


def _quantize_block(q: np.ndarray, scale):
    q = qm.normalize(q)
    idx = np.argmax(np.abs(q), axis=1)
    big = q[np.arange(len(q)), idx]
    q = np.where((big < 0)[:, None], -q, q)
    keep = np.ones((len(q), 4), dtype=bool)
    keep[np.arange(len(q)), idx] = False
    others = q[keep].reshape(-1, 3)
    n = np.rint((others / SQRT1_2 + 1.0) * 0.5 * scale)
    n = np.clip(n, 0.0, scale).astype(np.uint64)
    return idx.astype(np.uint8), n


def dequantize_quaternions(idx: np.ndarray, codes: np.ndarray, bits) -> np.ndarray:
    """Inverse of :func:`quantize_quaternions`: (N,) index, (N, 3) codes -> (N, 4) unit;
    ``bits`` an int or (N,) ints.

    ``c = (2 n / (2^bits - 1) - 1) / sqrt(2)`` for the three stored
    components, the largest is ``sqrt(max(0, 1 - sum c^2))``, then the
    quaternion is divided by its norm.  Blocks of :data:`QUAT_BLOCK`.
    """
    idx = np.asarray(idx, dtype=np.int64)
    codes = np.asarray(codes)
    N = len(idx)
    scale = _scales(bits, N)
    if N <= QUAT_BLOCK:
        return _dequantize_block(idx, codes, scale)
    out = np.empty((N, 4))
    for a in range(0, N, QUAT_BLOCK):
        sl = slice(a, a + QUAT_BLOCK)
        out[sl] = _dequantize_block(idx[sl], codes[sl], scale if np.ndim(scale) == 0 else scale[sl])
    return out


def _dequantize_block(idx: np.ndarray, codes: np.ndarray, scale) -> np.ndarray:
    c = (2.0 * (codes.astype(np.float64) / scale) - 1.0) * SQRT1_2
    big = np.sqrt(np.maximum(0.0, 1.0 - np.sum(c * c, axis=1)))
    N = len(idx)
    out = np.empty((N, 4))
    keep = np.ones((N, 4), dtype=bool)
    keep[np.arange(N), idx] = False
    out[keep] = c.reshape(-1)
    out[np.arange(N), idx] = big
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def quantize_range(v: np.ndarray, lo: np.ndarray, hi: np.ndarray, bits: int) -> np.ndarray:
    scale = float(2 ** bits - 1)
    span = hi - lo
    safe = np.where(span > 0, span, 1.0)
    n = np.rint((v - lo) / safe * scale)
    n = np.where(span > 0, n, 0.0)
    return np.clip(n, 0.0, scale).astype(np.uint64)


def dequantize_range(n: np.ndarray, lo: np.ndarray, hi: np.ndarray, bits: int) -> np.ndarray:
    scale = float(2 ** bits - 1)
    return lo + (hi - lo) * (n.astype(np.float64) / scale)


def pack_bits(values: np.ndarray, bits: int) -> bytes:
    """Values (uint64, < 2^bits) as an LSB-first bit stream, zero-padded to a byte."""
    v = np.ascontiguousarray(values, dtype=np.uint64).reshape(-1)
    if bits in (8, 16, 32):
        return v.astype(f"<u{bits // 8}").tobytes()
    b = ((v[:, None] >> np.arange(bits, dtype=np.uint64)[None, :]) & np.uint64(1)).astype(np.uint8)
    return np.packbits(b.reshape(-1), bitorder="little").tobytes()


def stream_len(n: int, bits: int) -> int:
    return (n * bits + 7) // 8


def unpack_bits(buf: bytes, n: int, bits: int) -> np.ndarray:
    need = stream_len(n, bits)
    if len(buf) != need:
        raise FormatError(f"bit stream has {len(buf)} bytes, expected {need}")
    if bits in (8, 16, 32):
        return np.frombuffer(buf, dtype=f"<u{bits // 8}", count=n).astype(np.uint64)
    raw = np.unpackbits(np.frombuffer(buf, dtype=np.uint8), bitorder="little", count=n * bits)
    w = (np.uint64(1) << np.arange(bits, dtype=np.uint64))
    return raw.reshape(n, bits).astype(np.uint64) @ w


def delta_codes(n: np.ndarray, bits: int, T: int, K: int) -> np.ndarray:
    """Per track (T rows of K keys): first value raw, then differences mod 2^bits."""
    a = n.reshape(T, K).astype(np.uint64)
    d = a.copy()
    d[:, 1:] = a[:, 1:] - a[:, :-1]          # wraps modulo 2^64
    mask = np.uint64((1 << bits) - 1) if bits < 64 else np.uint64(-1)
    return (d & mask).reshape(-1)


def undelta_codes(d: np.ndarray, bits: int, T: int, K: int) -> np.ndarray:
    a = np.cumsum(d.reshape(T, K).astype(np.uint64), axis=1, dtype=np.uint64)
    mask = np.uint64((1 << bits) - 1)
    return (a & mask).reshape(-1)


TRANSLATION_RATE_QUANTUM = 2.0 ** -12
"""Step of the smooth mode's stored translation slope offsets (TRAT) at the mean key
spacing :data:`RATE_SPACING_REFERENCE`, relative to :func:`translation_scale` (rounding
moves an in-between by at most ~0.26 step); it grows with the spacing, see
:func:`rate_quanta`."""


RATE_SPACING_REFERENCE = 4.0
"""Mean key spacing (frames) at which the stored rate steps are ``container.RATE_QUANTUM``
and :data:`TRANSLATION_RATE_QUANTUM`."""


def rate_quanta(kf, clip: Clip, key_t: np.ndarray, keyed: np.ndarray) -> tuple:
    """``(rotation step (rad), translation step (file units))`` of the smooth mode's stored
    rate offsets (VRAT, TRAT) for key frames ``kf``: both proportional to the mean key
    spacing ``s = (kf[-1] - kf[0]) / (K - 1)``, ``RATE_QUANTUM · s / 4`` and
    ``TRANSLATION_RATE_QUANTUM · translation_scale · s / 4`` (clamped to what readers
    accept).  The interpolation error grows with the spacing, so a coarser step costs
    little accuracy there and saves bytes: measured with ``benchmarks/rate_smooth.py``
    against the fixed steps (``--fixed-rate-steps``), the equal-bytes error ratios drop by
    8–17 % (geometric means) at spacing 8 and 12 and are unchanged at 4; clips whose error is
    small lose (``docs/smooth.md``, "Step of the stored rates")."""
    kf = np.asarray(kf, dtype=np.float64)
    s = (kf[-1] - kf[0]) / (len(kf) - 1) if len(kf) > 1 else RATE_SPACING_REFERENCE
    f = max(float(s), 1.0) / RATE_SPACING_REFERENCE
    return (min(RATE_QUANTUM * f, 1.0),
            min(TRANSLATION_RATE_QUANTUM * f * translation_scale(clip, key_t, keyed),
                TRAT_QUANTUM_MAX))


def translation_scale(clip: Clip, kt: np.ndarray, keyed: np.ndarray) -> float:
    """Length that sets the translation-offset step: the skeleton height, or the largest
    range of a keyed translation track when that is larger (1 when both are 0)."""
    h = float(clip.skeleton.height()) if clip.joints else 0.0
    r = float(np.max(np.ptp(kt[:, keyed], axis=0))) if np.any(keyed) else 0.0
    s = max(h, r)
    return s if math.isfinite(s) and s > 0 else 1.0


_MASKS = np.array([(1 << w) - 1 for w in range(65)], dtype=np.uint64)


def field_masks(widths) -> np.ndarray:
    """``2^w - 1`` (uint64) of each width ``w`` (0..64)."""
    return _MASKS[np.asarray(widths, dtype=np.int64)]


def put_fields(words: np.ndarray, pos, values, widths):
    """ORs fields into the LSB-first bit string ``words`` (uint64, little-endian bit order: bit
    ``p`` is bit ``p % 64`` of word ``p // 64``), in place: field ``i`` holds the low
    ``widths[i]`` (0..64) bits of ``values[i]`` at bit ``pos[i]``.  The positions must not
    decrease and the fields must not overlap; ``words`` needs a word beyond the last field's."""
    pos = np.asarray(pos, dtype=np.int64).reshape(-1)
    w = np.asarray(widths, dtype=np.int64).reshape(-1)
    if not len(pos):
        return
    v = np.asarray(values, dtype=np.uint64).reshape(-1) & field_masks(w)
    i = pos >> 6
    sh = pos & 63
    lo = v << sh.astype(np.uint64)
    first = np.flatnonzero(np.diff(i, prepend=-1))
    words[i[first]] |= np.bitwise_or.reduceat(lo, first)
    c = np.flatnonzero(sh + w > 64)
    if len(c):
        words[i[c] + 1] |= v[c] >> (64 - sh[c]).astype(np.uint64)


def words_of(buf: bytes) -> np.ndarray:
    """``buf`` as uint64 words of an LSB-first bit string (:func:`put_fields`), zero-padded
    with at least one whole word past its end (what :func:`get_fields` reads)."""
    out = np.zeros(len(buf) // 8 + 2, dtype="<u8")
    out.view(np.uint8)[:len(buf)] = np.frombuffer(buf, dtype=np.uint8)
    return out.astype(np.uint64, copy=False)


def get_fields(words: np.ndarray, pos, widths) -> np.ndarray:
    """Fields of ``widths`` (0..64 bits) at bit positions ``pos`` of the bit string ``words``
    (:func:`words_of`): uint64 values, in the broadcast shape of ``pos`` and ``widths``."""
    pos = np.asarray(pos, dtype=np.int64)
    i = pos >> 6
    sh = (pos & 63).astype(np.uint64)
    v = words[i]
    v >>= sh
    hi = words[i + 1]
    hi <<= np.uint64(1)
    hi <<= np.uint64(63) - sh
    v |= hi
    return v & field_masks(widths)


def words_bytes(words: np.ndarray, n: int) -> bytes:
    """The first ``n`` bytes of the bit string ``words``."""
    return words.astype("<u8", copy=False).tobytes()[:n]


def pack_fields(values: np.ndarray, widths: np.ndarray) -> bytes:
    """Fields of mixed widths as one LSB-first bit string, zero-padded to a byte.

    ``values`` (n,) unsigned integers (each < 2^width), ``widths`` (n,) 0..32 bits; a field of
    width 0 takes no bits (``docs/format.md`` §1)."""
    v = np.ascontiguousarray(values, dtype=np.uint64).reshape(-1)
    w = np.asarray(widths, dtype=np.int64).reshape(-1)
    if len(v) != len(w):
        raise ValueError("values and widths differ in length")
    total = int(w.sum())
    if total == 0:
        return b""
    words = np.zeros(total // 64 + 2, dtype=np.uint64)
    put_fields(words, np.cumsum(w) - w, v, w)
    return words_bytes(words, (total + 7) // 8)


def unpack_fields(buf: bytes, widths: np.ndarray, what: str = "bit string") -> np.ndarray:
    """Inverse of :func:`pack_fields`: (n,) uint64 values.  The buffer must be exactly
    ``ceil(sum(widths) / 8)`` bytes with zero padding bits (else :class:`FormatError`)."""
    w = np.asarray(widths, dtype=np.int64).reshape(-1)
    total = int(w.sum())
    if len(buf) != (total + 7) // 8:
        raise FormatError(f"{what} has {len(buf)} bytes, expected {(total + 7) // 8}")
    if total == 0:
        return np.zeros(len(w), dtype=np.uint64)
    if total & 7 and buf[-1] >> (total & 7):
        raise FormatError(f"{what} has nonzero padding bits")
    return get_fields(words_of(buf), np.cumsum(w) - w, w)


def signed_bits(s: np.ndarray) -> int:
    """Fewest bits of a two's-complement field holding every value of ``s`` (0 when all 0)."""
    s = np.asarray(s, dtype=np.int64)
    if s.size == 0 or not np.any(s):
        return 0
    hi = int(max(s.max(), -s.min() - 1))
    return hi.bit_length() + 1


def unsigned_bits(u: np.ndarray) -> int:
    """Fewest bits of an unsigned field holding every value of ``u`` (0 when all 0)."""
    u = np.asarray(u, dtype=np.int64)
    return 0 if u.size == 0 else int(u.max()).bit_length()


def to_signed(u: np.ndarray, bits: np.ndarray) -> np.ndarray:
    """Two's-complement fields (unsigned values of ``bits`` bits) -> int64; 0-bit fields are 0."""
    u = np.asarray(u, dtype=np.int64)
    b = np.asarray(bits, dtype=np.int64)
    half = np.where(b > 0, np.left_shift(1, np.maximum(b - 1, 0)), 1)
    return np.where((b > 0) & (u >= half), u - 2 * half, u)


def from_signed(s: np.ndarray, bits: np.ndarray) -> np.ndarray:
    """int64 values -> their two's-complement fields of ``bits`` bits (uint64)."""
    s = np.asarray(s, dtype=np.int64)
    b = np.asarray(bits, dtype=np.int64)
    return np.where(s < 0, s + np.left_shift(1, b), s).astype(np.uint64)


def read_fields(bits: np.ndarray, start: int, widths, what: str = "bit string"):
    """Fields of ``widths`` read from the unpacked bit array ``bits`` (LSB-first order, as
    ``np.unpackbits(..., bitorder="little")``) at bit ``start``: ``(values uint64, next bit)``.
    Raises :class:`FormatError` when the fields run past the end."""
    w = np.asarray(widths, dtype=np.int64).reshape(-1)
    total = int(w.sum())
    if start + total > len(bits):
        raise FormatError(f"{what}: needs {total} more bits, only {len(bits) - start} left")
    out = np.zeros(len(w), dtype=np.uint64)
    if total:
        owner = np.repeat(np.arange(len(w)), w)
        off = (np.arange(total) - np.repeat(np.cumsum(w) - w, w)).astype(np.uint64)
        np.add.at(out, owner, bits[start:start + total].astype(np.uint64) << off)
    return out, start + total


BLOCK = 16
"""Segments per block of a version-3 rotation track (each block has its own field widths)."""


_POW2 = np.left_shift(np.int64(1), np.arange(63, dtype=np.int64))


def bit_lengths(u) -> np.ndarray:
    """``int.bit_length`` of each value of ``u`` (int64, >= 0)."""
    return np.searchsorted(_POW2, u, side="right")


def block_widths(s: np.ndarray, starts=None) -> np.ndarray:
    """``(blocks, 3)`` fewest two's-complement widths (:func:`signed_bits`) of each block of
    ``s (n, 3)``: the rows from each of ``starts`` (increasing, default every
    :data:`BLOCK` rows) to the next start or the end."""
    s = np.asarray(s, dtype=np.int64).reshape(-1, 3)
    if starts is None:
        starts = np.arange(0, len(s), BLOCK)
    if not len(starts):
        return np.zeros((0, 3), dtype=np.int64)
    # x and -x - 1 (x < 0) need the same bits; doubled, plus 1 for any nonzero x, the bit
    # length of a block's largest is its signed width
    g = ((s ^ (s >> 63)) << 1) | (s != 0)
    return bit_lengths(np.maximum.reduceat(g, starts, axis=0)).astype(np.int64)
