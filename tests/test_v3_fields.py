"""The bit fields of version-3 containers against a field-by-field reference of
``docs/format.md`` §3.4-§3.6: :func:`v3.pack` writes the KEYS, ROTS, TRAN and SCAL bodies the
reference writes (one field at a time, block by block), :func:`v3.unpack` reads back the fields
the reference reads, and both refuse a cut or altered ROTS body with the same message."""

from __future__ import annotations

import copy
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from geoanim.errors import FormatError
from geoanim.format import v3
from geoanim.format.container import Reader, read_sections
from geoanim.format.contents import MAGIC
from geoanim.format.quantize import quantize_quaternions

HERE = Path(__file__).parent / "conformance"
VECTORS = sorted(HERE.glob("*.geoanim"))


# ---------------------------------------------------------------------------
# reference: one field at a time
# ---------------------------------------------------------------------------

class Bits:
    """An LSB-first bit string written one field at a time."""

    def __init__(self):
        self.bits = []

    def put(self, value: int, width: int):
        self.bits += [(int(value) >> i) & 1 for i in range(width)]

    def bytes(self) -> bytes:
        b = self.bits + [0] * (-len(self.bits) % 8)
        return bytes(sum(b[i + k] << k for k in range(8)) for i in range(0, len(b), 8))


def signed_width(values) -> int:
    v = [int(x) for x in values]
    if not any(v):
        return 0
    return max(max(v), -min(v) - 1).bit_length() + 1


def ref_keys(lists) -> bytes:
    out = [struct.pack("<I", len(lists))]
    for k in lists:
        d = np.diff(np.asarray(k)).tolist()
        dmin = min(d)
        dbits = max(x - dmin for x in d).bit_length()
        b = Bits()
        for x in d:
            b.put(x - dmin, dbits)
        out.append(struct.pack("<IIB", len(d), dmin, dbits) + b.bytes())
    return b"".join(out)


def modes(const, rest) -> list:
    return [1 if not c else 2 if rest is not None and rest[j] else 0 for j, c in enumerate(const)]


def ref_rots(t) -> bytes:
    m = modes(t.rot_const, t.rot_rest)
    out = [bytes(m)]
    for j in range(len(m)):
        if m[j] == 0:
            qb = 31 if t.rot_qbits is None else int(t.rot_qbits[j])
            ix, cd = quantize_quaternions(np.asarray(t.rot_values[j], float)[None], qb)
            b = Bits()
            b.put(ix[0], 2)
            for c in cd[0]:
                b.put(c, qb)
            out.append(struct.pack("<B", qb) + b.bytes())
    for j in range(len(m)):
        if m[j] == 1:
            r = t.rot_tracks[j]
            b = Bits()
            b.put(r.q_index, 2)
            for c in r.q_codes:
                b.put(c, r.qbits)
            s = np.asarray(r.s).tolist()
            for b0 in range(0, len(s), 16):
                blk = s[b0:b0 + 16]
                w = [signed_width([row[c] for row in blk]) for c in range(3)]
                for c in range(3):
                    b.put(w[c], 5)
                for row in blk:
                    for c in range(3):
                        b.put(row[c] % (1 << w[c]) if w[c] else 0, w[c])
            out.append(struct.pack("<IBf", r.key_list, r.qbits, r.vstep) + b.bytes())
    return b"".join(out)


def ref_vecs(const, values, tracks, rest) -> bytes:
    m = modes(const, rest)
    out = [bytes(m)] + [np.asarray(values[j], "<f8").tobytes() for j in range(len(m)) if m[j] == 0]
    for j in range(len(m)):
        if m[j] == 1:
            tr = tracks[j]
            bits = [int(x) for x in tr.bits]
            b = Bits()
            for row in np.asarray(tr.u).tolist():
                for c in range(3):
                    b.put(row[c], bits[c])
            out.append(struct.pack("<I3Bf3f", tr.key_list, *bits, tr.step, *[float(x) for x in tr.base]) + b.bytes())
    return b"".join(out)


def ref_read_rot_tracks(body: bytes, J: int, lists: list) -> dict:
    """{joint: (q_index, q_codes, s, widths)} of a ROTS body, one field at a time; refuses as
    ``docs/format.md`` §3.5 and §4 say (the messages of :func:`v3.unpack`)."""
    r = Reader(body, "ROTS")
    m = list(r.take(J))
    if any(x > 2 for x in m):
        raise FormatError("ROTS: track mode is not 0, 1 or 2")
    for j in range(J):
        if m[j] == 0:
            qb = r.u8()
            if not 4 <= qb <= 31:
                raise FormatError(f"ROTS: joint {j}: constant width {qb} outside 4..31")
            x = int.from_bytes(r.take((2 + 3 * qb + 7) // 8), "little")
            if x >> (2 + 3 * qb):
                raise FormatError(f"ROTS joint {j} has nonzero padding bits")
    bits = [(byte >> k) & 1 for byte in body for k in range(8)]
    out = {}
    for j in range(J):
        if m[j] != 1:
            continue
        k = r.u32()
        if k >= len(lists):
            raise FormatError(f"ROTS: key list {k} does not exist ({len(lists)} lists)")
        qk, vstep = r.unpack("Bf")
        if not 4 <= qk <= 31:
            raise FormatError(f"ROTS: joint {j}: first-key width {qk} outside 4..31")
        if not (np.isfinite(vstep) and vstep > 0):
            raise FormatError(f"ROTS: joint {j}: velocity quantum {vstep!r} is not finite and positive")
        what = f"ROTS joint {j}"
        pos = 8 * r.pos

        def get(widths):
            nonlocal pos
            if pos + sum(widths) > len(bits):
                raise FormatError(f"{what}: needs {sum(widths)} more bits, only {len(bits) - pos} left")
            vals = []
            for w in widths:
                vals.append(sum(bits[pos + i] << i for i in range(w)))
                pos += w
            return vals

        head = get([2, qk, qk, qk])
        n = len(lists[k]) - 1
        s, ws = [], []
        for b0 in range(0, n, 16):
            w = get([5, 5, 5])
            cnt = min(16, n - b0)
            u = get(w * cnt)
            for i in range(cnt):
                s.append([x - (1 << b) if b and x >= 1 << (b - 1) else x for x, b in zip(u[3 * i:3 * i + 3], w)])
            ws.append(w)
        end = (pos + 7) // 8
        if any(bits[pos:8 * end]):
            raise FormatError(f"{what} has nonzero padding bits")
        r.take(end - r.pos)
        out[j] = (head[0], head[1:], s, ws)
    r.done()
    return out


# ---------------------------------------------------------------------------
# containers
# ---------------------------------------------------------------------------

def random_tracks(path: Path, seed: int) -> v3.Tracks:
    """The tracks of the vector ``path`` on 200 frames, with key lists of 1 to 199 segments
    (blocks full and partial) and random velocity codes (every width from 0 to 31: zero
    blocks, blocks of -1 and 0, codes up to 2^30 - 1), vector widths 0 to 32 and constant
    rotation widths 4 to 31."""
    rng = np.random.default_rng(seed)
    t = v3.unpack(path.read_bytes())
    F = 200
    t.frames = F
    sizes = [1, 2, 15, 16, 17, 31, 32, 33, 64, 199]
    t.key_lists = []
    for n in sizes:
        inner = np.sort(rng.choice(np.arange(1, F - 1), n - 1, replace=False)) if n > 1 else np.array([], int)
        t.key_lists.append(np.concatenate([[0], inner, [F - 1]]).astype(np.int64))
    for j, r in t.rot_tracks.items():
        r.key_list = int(rng.integers(len(sizes)))
        n = sizes[r.key_list]
        top = 1 << rng.integers(0, 31, ((n + 15) // 16, 1, 3))       # every width, block by block
        s = (rng.integers(-1 << 30, 1 << 30, (len(top), 16, 3)) % (2 * top) - top).reshape(-1, 3)[:n]
        s[rng.random((n, 3)) < 0.2] = 0
        s[16:32] = 0
        s[32:48] = rng.integers(-1, 1, s[32:48].shape)
        r.s = s
        r.vbits = None
        r.qbits = int(rng.integers(4, 32))
        r.q_codes = rng.integers(0, 1 << r.qbits, 3).astype(np.uint64)
        r.q_index = int(rng.integers(4))
    for tracks in (t.trans_tracks, t.scale_tracks):
        for tr in tracks.values():
            tr.key_list = int(rng.integers(len(sizes)))
            tr.bits = rng.integers(0, 33, 3)
            hi = (np.uint64(1) << tr.bits.astype(np.uint64)) - np.uint64(1)
            tr.u = (rng.integers(0, 1 << 63, (sizes[tr.key_list] + 1, 3), dtype=np.uint64) & hi)
    if t.rot_qbits is not None:
        t.rot_qbits = rng.integers(4, 32, t.joints)
    return t


def cases():
    out = [pytest.param(p, None, id=p.stem) for p in VECTORS]
    out += [pytest.param(HERE / name, seed, id=f"{Path(name).stem}-random{seed}")
            for name in ("scales_forest.geoanim", "metrics_mixed_zlib.geoanim", "walk_default_encoder.geoanim")
            for seed in range(3)]
    return out


def tracks_of(path, seed):
    return v3.unpack(path.read_bytes()) if seed is None else random_tracks(path, seed)


@pytest.mark.parametrize("path, seed", cases())
def test_pack_writes_the_reference_fields(path, seed):
    t = tracks_of(path, seed)
    t.compression = "none"
    secs = read_sections(v3.payload(v3.pack(copy.deepcopy(t))))
    assert secs["KEYS"][1] == ref_keys(t.key_lists)
    assert secs["ROTS"][1] == ref_rots(t)
    assert secs["TRAN"][1] == ref_vecs(t.trans_const, t.trans_values, t.trans_tracks, t.trans_rest)
    if t.scale_const is not None:
        assert secs["SCAL"][1] == ref_vecs(t.scale_const, t.scale_values, t.scale_tracks, t.scale_rest)


@pytest.mark.parametrize("path, seed", cases())
def test_unpack_reads_the_reference_fields(path, seed):
    t = tracks_of(path, seed)
    data = v3.pack(copy.deepcopy(t))
    u = v3.unpack(data)
    secs = read_sections(v3.payload(data))
    ref = ref_read_rot_tracks(secs["ROTS"][1], t.joints, t.key_lists)
    assert sorted(u.rot_tracks) == sorted(ref) == sorted(t.rot_tracks)
    for j, (qi, qc, s, ws) in ref.items():
        r = u.rot_tracks[j]
        assert r.s.dtype == np.int64 and r.vbits.dtype == np.int64 and r.q_codes.dtype == np.uint64
        assert r.s.shape == (len(s), 3) and r.vbits.shape == (len(ws), 3)
        assert np.array_equal(r.s, np.array(s, dtype=np.int64).reshape(-1, 3))
        assert np.array_equal(r.s, np.asarray(t.rot_tracks[j].s))
        assert np.array_equal(r.vbits, np.array(ws, dtype=np.int64).reshape(-1, 3))
        assert (r.q_index, r.q_codes.tolist()) == (qi, qc)
        assert (r.key_list, r.qbits, r.vstep) == (t.rot_tracks[j].key_list, t.rot_tracks[j].qbits,
                                                  t.rot_tracks[j].vstep)
    for a, b in zip(u.key_lists, t.key_lists):
        assert a.dtype == np.int64 and np.array_equal(a, b)
    for mine, theirs in ((u.trans_tracks, t.trans_tracks), (u.scale_tracks, t.scale_tracks)):
        assert sorted(mine) == sorted(theirs)
        for j, tr in theirs.items():
            assert mine[j].u.dtype == np.uint64 and np.array_equal(mine[j].u, np.asarray(tr.u))
            assert mine[j].bits.tolist() == [int(x) for x in tr.bits]
    again = read_sections(v3.payload(v3.pack(u)))
    for name in ("KEYS", "ROTS", "TRAN", "SCAL"):
        assert again.get(name) == secs.get(name)


def _with_rots(data: bytes, rots: bytes) -> bytes:
    secs = read_sections(v3.payload(data))
    secs["ROTS"] = (secs["ROTS"][0], rots)
    payload = b"".join(k.encode() + struct.pack("<IQ", f, len(b)) + b for k, (f, b) in secs.items())
    body = MAGIC + struct.pack("<HHB3xQQ", 3, 0, 0, len(payload), len(payload)) + payload
    return body + struct.pack("<I", zlib.crc32(body) & 0xFFFFFFFF)


def _outcome(fn):
    try:
        fn()
    except FormatError as e:
        return str(e)
    return None


@pytest.mark.parametrize("seed", range(2))
def test_cut_and_altered_rotation_bodies_are_refused_as_the_reference_does(seed):
    t = random_tracks(HERE / "metrics_mixed_zlib.geoanim", seed)
    data = v3.pack(t)
    rots = read_sections(v3.payload(data))["ROTS"][1]
    rng = np.random.default_rng(seed)
    bodies = [rots[:n] for n in range(len(rots))] + [rots + b"\0", rots + b"\1"]
    for _ in range(300):
        b = bytearray(rots)
        i = int(rng.integers(t.joints, len(b)))
        b[i] ^= 1 << int(rng.integers(8))
        bodies.append(bytes(b))
    refused = 0
    for body in bodies:
        want = _outcome(lambda: ref_read_rot_tracks(body, t.joints, t.key_lists))
        got = _outcome(lambda: v3.unpack(_with_rots(data, body)))
        if want is None:
            assert got is None or not got.startswith("ROTS")
        else:
            assert got == want
            refused += 1
    assert refused > len(rots)
