"""EXT_meshopt_compression, attribute mode (bitstream version 0) and its filters, in numpy.

Written from the extension's specification (``docs/gltf.md``, "meshopt"): the decoder side is
fixed by it, any valid encoding is allowed.  The encoder here takes, for every group of 16 byte
deltas, the smallest of the four group encodings (0, 2, 4 or 8 bits per delta).

- :func:`encode_attributes` / :func:`decode_attributes`: the ``ATTRIBUTES`` byte stream of
  ``count`` elements of ``stride`` bytes; :func:`attributes_size` its length without building it;
- :func:`quat_encode` / :func:`quat_decode`: filter ``QUATERNION`` (three K-bit components and the
  index of the dropped one; decodes to normalized int16 ``(x, y, z, w)``);
- :func:`exp_encode` / :func:`exp_decode`: filter ``EXPONENTIAL`` (``m * 2**e``, 24-bit mantissa);
- :func:`decode_view`: a compressed bufferView's bytes as a runtime sees them after the filter.
"""

from __future__ import annotations

import numpy as np

from ..errors import FormatError

__all__ = ["EXT", "encode_attributes", "decode_attributes", "attributes_size", "quat_encode",
           "quat_decode", "quat_index", "group_bytes", "exp_encode", "exp_decode", "decode_view", "MIN_QUAT_BITS",
           "MAX_QUAT_BITS"]

EXT = "EXT_meshopt_compression"
HEADER = 0xA0            # attribute stream, bitstream version 0
TAIL_MIN = 32            # the tail (baseline element) is padded to at least this many bytes
MIN_QUAT_BITS, MAX_QUAT_BITS = 4, 16
_COST = np.array([0, 4, 8, 16])         # fixed bytes of a group per mode (0, 2, 4, 8 bits)
_SENT = np.array([0, 3, 15, 256])       # a delta >= this is stored as an extra byte


def _block_elements(stride: int) -> int:
    return min((8192 // stride) & ~15, 256)


def _deltas(rows: np.ndarray):
    """Per block: (zigzag byte deltas ``(stride, groups, 16)`` uint8, element count)."""
    count, stride = rows.shape
    be = _block_elements(stride)
    prev = rows[:1]
    for s in range(0, count, be):
        blk = rows[s:s + be]
        d = (blk.astype(np.int16) - np.concatenate([prev, blk[:-1]]).astype(np.int16)) & 0xFF
        d = d.astype(np.uint8).view(np.int8).astype(np.int16)
        z = (((d << 1) ^ (d >> 7)) & 0xFF).astype(np.uint8)
        n = len(blk)
        g = (n + 15) // 16
        pad = np.zeros((g * 16, stride), dtype=np.uint8)
        pad[:n] = z
        prev = blk[-1:]
        yield pad.T.reshape(stride, g, 16), n


def _modes(z: np.ndarray):
    """(mode per group 0..3, its byte size) of deltas ``z`` ``(..., 16)``: the smallest."""
    costs = np.stack([np.where(z.any(axis=-1), 1 << 20, 0),
                      4 + (z >= 3).sum(axis=-1),
                      8 + (z >= 15).sum(axis=-1),
                      np.full(z.shape[:-1], 16)], axis=-1)
    mode = np.argmin(costs, axis=-1)
    return mode, np.take_along_axis(costs, mode[..., None], axis=-1)[..., 0]


def _as_rows(data, stride: int) -> np.ndarray:
    raw = np.frombuffer(bytes(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else \
        np.ascontiguousarray(data).view(np.uint8).ravel()
    if stride <= 0 or stride % 4 or stride > 256 or len(raw) % stride or not len(raw):
        raise ValueError(f"attribute data of {len(raw)} bytes is not whole elements of stride {stride}"
                         " (a multiple of 4, at most 256)")
    return raw.reshape(-1, stride)


def attributes_size(data, stride: int) -> int:
    """Bytes of :func:`encode_attributes` ``(data, stride)``, without building the stream."""
    rows = _as_rows(data, stride)
    total = 1 + max(TAIL_MIN, stride)
    for z, _ in _deltas(rows):
        _, size = _modes(z)
        total += int(size.sum()) + stride * ((z.shape[1] + 3) // 4)
    return total


def group_bytes(data, stride: int) -> int:
    """:func:`attributes_size` less the stream's header byte and tail: what ``data`` adds to a
    stream it is part of (an estimate at block boundaries)."""
    return attributes_size(data, stride) - 1 - max(TAIL_MIN, stride)


def encode_attributes(data, stride: int) -> bytes:
    """The ``ATTRIBUTES`` stream (version 0) of ``data`` (bytes or an array), ``stride`` bytes an
    element."""
    rows = _as_rows(data, stride)
    out = bytearray([HEADER])
    for z, _ in _deltas(rows):
        mode, _ = _modes(z)
        G = z.shape[1]
        e2 = np.minimum(z, 3).reshape(stride, G, 4, 4)
        p2 = (e2[..., 0] << 6) | (e2[..., 1] << 4) | (e2[..., 2] << 2) | e2[..., 3]
        e4 = np.minimum(z, 15).reshape(stride, G, 8, 2)
        p4 = (e4[..., 0] << 4) | e4[..., 1]
        for k in range(stride):
            m = np.zeros(((G + 3) // 4) * 4, dtype=np.uint8)
            m[:G] = mode[k]
            hdr = m[0::4] | (m[1::4] << 2) | (m[2::4] << 4) | (m[3::4] << 6)
            out += hdr.astype(np.uint8).tobytes()
            for g in range(G):
                md = mode[k, g]
                if md == 0:
                    continue
                zg = z[k, g]
                if md == 3:
                    out += zg.tobytes()
                    continue
                out += (p2 if md == 1 else p4)[k, g].astype(np.uint8).tobytes()
                out += zg[zg >= _SENT[md]].tobytes()
    out += b"\x00" * (max(TAIL_MIN, stride) - stride)
    out += rows[0].tobytes()
    return bytes(out)


def decode_attributes(buf: bytes, count: int, stride: int) -> bytes:
    """``count * stride`` bytes of an ``ATTRIBUTES`` stream (version 0); FormatError when the
    stream is malformed."""
    buf = bytes(buf)
    if stride <= 0 or stride % 4 or stride > 256:
        raise FormatError(f"meshopt attribute stride {stride} is not a multiple of 4 up to 256")
    tail = max(TAIL_MIN, stride)
    if len(buf) < 1 + tail or buf[0] != HEADER:
        raise FormatError("meshopt attribute stream: bad header or too short (only version 0 is read)")
    last = np.frombuffer(buf, dtype=np.uint8, count=stride, offset=len(buf) - stride).copy()
    out = np.empty((count, stride), dtype=np.uint8)
    pos, end = 1, len(buf) - tail
    be = _block_elements(stride)
    for s in range(0, count, be):
        n = min(be, count - s)
        G = (n + 15) // 16
        z = np.empty((stride, G * 16), dtype=np.uint8)
        for k in range(stride):
            hb = (G + 3) // 4
            if pos + hb > end:
                raise FormatError("meshopt attribute stream is truncated")
            hdr = buf[pos:pos + hb]
            pos += hb
            for g in range(G):
                md = (hdr[g // 4] >> (2 * (g % 4))) & 3
                if md == 0:
                    z[k, g * 16:g * 16 + 16] = 0
                    continue
                if md == 3:
                    if pos + 16 > end:
                        raise FormatError("meshopt attribute stream is truncated")
                    z[k, g * 16:g * 16 + 16] = np.frombuffer(buf, np.uint8, 16, pos)
                    pos += 16
                    continue
                bits = 2 if md == 1 else 4
                nb = 16 * bits // 8
                if pos + nb > end:
                    raise FormatError("meshopt attribute stream is truncated")
                packed = np.frombuffer(buf, np.uint8, nb, pos)
                pos += nb
                per = 8 // bits
                shifts = np.arange(per - 1, -1, -1) * bits
                vals = ((packed[:, None] >> shifts[None]) & ((1 << bits) - 1)).ravel()
                sent = (1 << bits) - 1
                k_out = np.nonzero(vals == sent)[0]
                if pos + len(k_out) > end:
                    raise FormatError("meshopt attribute stream is truncated")
                vals = vals.astype(np.uint8)
                vals[k_out] = np.frombuffer(buf, np.uint8, len(k_out), pos)
                pos += len(k_out)
                z[k, g * 16:g * 16 + 16] = vals
        z = z[:, :n].astype(np.int16)
        d = (z >> 1) ^ -(z & 1)                              # unzigzag
        acc = (np.cumsum(d, axis=1) + last[:, None].astype(np.int64)) & 0xFF
        out[s:s + n] = acc.T.astype(np.uint8)
        last = out[s + n - 1].copy()
    if pos != end:
        raise FormatError(f"meshopt attribute stream has {end - pos} unread bytes before its tail")
    return out.tobytes()


# ---------------------------------------------------------------------------
# filters
# ---------------------------------------------------------------------------

_RANGE = np.float32(1.0 / np.sqrt(2.0))


def quat_index(q: np.ndarray) -> np.ndarray:
    """Dropped component per row of a hemisphere-continuous sequence of unit quaternions ``q``:
    the previous row's while it stays positive and the other three fit the filter's range (fewer
    byte changes and no sign flip), else the largest positive one that fits, else the largest."""
    q = np.asarray(q, dtype=np.float64)
    a = np.abs(q)
    lim = float(_RANGE) - 1e-7
    out = np.empty(len(q), dtype=np.int64)
    prev = -1
    for f in range(len(q)):
        ok = [c for c in range(4) if q[f, c] > 0 and max(a[f, k] for k in range(4) if k != c) <= lim]
        if prev in ok:
            c = prev
        elif ok:
            c = max(ok, key=lambda k: a[f, k])
        else:
            c = int(np.argmax(a[f]))
        out[f] = prev = c
    return out


def quat_encode(q: np.ndarray, bits, index=None) -> np.ndarray:
    """(n, 4) int16 filter input of unit quaternions ``q`` ``(x, y, z, w)`` with ``bits`` (4..16,
    a scalar or one per row) per component: the largest component (or ``index``, one per row) is
    dropped (its sign made positive), the other three are scaled by sqrt(2) and rounded to signed K-bit integers, and the
    fourth int16 is K-bit 1.0 with the dropped index in its low two bits."""
    q = np.asarray(q, dtype=np.float64)
    n = len(q)
    bits = np.broadcast_to(np.asarray(bits, dtype=np.int64), (n,))
    if np.any((bits < MIN_QUAT_BITS) | (bits > MAX_QUAT_BITS)):
        raise ValueError("quaternion filter bits must be 4..16")
    m = np.argmax(np.abs(q), axis=1) if index is None else np.asarray(index, dtype=np.int64)
    sign = np.where(q[np.arange(n), m] < 0, -1.0, 1.0)
    qs = q * sign[:, None]
    scale = ((1 << (bits - 1)) - 1).astype(np.float64)
    out = np.empty((n, 4), dtype=np.int16)
    for c in range(3):
        v = qs[np.arange(n), (m + 1 + c) % 4] * np.sqrt(2.0) * scale
        out[:, c] = np.clip(np.round(v), -scale, scale).astype(np.int16)
    out[:, 3] = ((((1 << (bits - 1)) - 1) & ~3) | m).astype(np.int16)
    return out


def quat_decode(enc: np.ndarray) -> np.ndarray:
    """The filter's output (n, 4) int16 for its input ``enc`` (the specification's float32
    arithmetic)."""
    enc = np.asarray(enc, dtype=np.int16).reshape(-1, 4)
    one = (enc[:, 3].astype(np.int32) | 3).astype(np.float32)
    xyz = enc[:, :3].astype(np.float32) / one[:, None] * _RANGE
    w = np.sqrt(np.maximum(np.float32(0), np.float32(1) - (xyz * xyz).sum(axis=1, dtype=np.float32)))
    mc = (enc[:, 3].astype(np.int32) & 3)
    out = np.empty(enc.shape, dtype=np.int16)
    rows = np.arange(len(enc))
    for c in range(3):
        out[rows, (mc + 1 + c) % 4] = np.round(xyz[:, c] * np.float32(32767.0)).astype(np.int16)
    out[rows, mc] = np.round(w * np.float32(32767.0)).astype(np.int16)
    return out


def exp_encode(v: np.ndarray, exponent) -> np.ndarray:
    """int32 filter input of ``v`` with exponent ``exponent`` (broadcast against ``v``): mantissa
    ``round(v / 2**e)`` (signed 24 bits) in the low 24 bits, ``e`` (-100..100) in the top 8."""
    v = np.asarray(v, dtype=np.float64)
    e = np.broadcast_to(np.asarray(exponent, dtype=np.int64), v.shape)
    if np.any((e < -100) | (e > 100)):
        raise ValueError("exponent out of -100..100")
    m = np.round(v / np.exp2(e.astype(np.float64)))
    if np.any(np.abs(m) > (1 << 23) - 1):
        raise ValueError("mantissa does not fit 24 bits: raise the exponent")
    return (((e & 0xFF) << 24) | (m.astype(np.int64) & 0xFFFFFF)).astype(np.uint32).view(np.int32)


def exp_decode(enc: np.ndarray) -> np.ndarray:
    """float32 values of the filter input ``enc`` (int32): ``2**e * m``."""
    enc = np.asarray(enc, dtype=np.int32)
    e = enc >> 24
    m = (enc << 8) >> 8
    return (np.exp2(e.astype(np.float64)) * m).astype(np.float32)


def decode_view(ext: dict, compressed: bytes, what: str) -> bytes:
    """The bytes of a bufferView compressed as ``ext`` (its EXT_meshopt_compression object) says,
    after its filter; ``ATTRIBUTES`` mode only (TRIANGLES / INDICES: FormatError)."""
    try:
        count, stride = int(ext["count"]), int(ext["byteStride"])
    except (KeyError, TypeError, ValueError):
        raise FormatError(f"{what}: {EXT} needs integer count and byteStride") from None
    mode, filt = ext.get("mode"), ext.get("filter", "NONE")
    if mode != "ATTRIBUTES":
        raise FormatError(f"{what}: {EXT} mode {mode!r} is not read (only ATTRIBUTES: animation data)")
    if count < 1:
        raise FormatError(f"{what}: {EXT} count {count} is not positive")
    raw = decode_attributes(compressed, count, stride)
    if filt == "NONE":
        return raw
    if filt == "QUATERNION":
        if stride != 8:
            raise FormatError(f"{what}: the QUATERNION filter needs byteStride 8")
        return quat_decode(np.frombuffer(raw, dtype="<i2")).tobytes()
    if filt == "EXPONENTIAL":
        return exp_decode(np.frombuffer(raw, dtype="<i4")).tobytes()
    raise FormatError(f"{what}: {EXT} filter {filt!r} is not read")
