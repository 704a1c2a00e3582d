"""A small writer of .geoanim 3.0 containers and a model of their decoding, written
from docs/format.md with ``struct`` and ``zlib`` only, for tests/test_libgeoanim.py.

It shares no code with geoanim: it is a second reading of the specification, used

* to make test containers (valid ones from a :class:`ClipSpec`, and invalid ones by
  editing the fields of a spec or the bytes of its sections);
* to compute the expected pose of a :class:`ClipSpec` (:class:`Model`: spec 3.4-3.6,
  5 and 6 in binary64 with the same operations as the text);
* to check the closed form of spec 5 against an integration of the free rigid body
  (:func:`geodesic_rk4`).

A spec holds the stored values themselves (codes, bit widths, f32 steps), so the
writer packs exactly what it is given: a test can write out-of-range fields.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import struct
import zlib

MAGIC = b"GEOANIM\0"


# ---------------------------------------------------------------------------
# bytes
# ---------------------------------------------------------------------------

def pack_bits(fields) -> bytes:
    """A bit string (spec 1) of ``(value, nbits)`` fields, zero-padded to bytes."""
    acc = 0
    pos = 0
    for v, b in fields:
        if b == 0:
            assert v == 0, (v, b)
            continue
        assert 0 <= v < (1 << b), (v, b)
        acc |= v << pos
        pos += b
    return acc.to_bytes((pos + 7) // 8, "little")


def signed_code(s: int, b: int) -> int:
    """The unsigned field of ``b`` bits holding the two's-complement value ``s``."""
    if b == 0:
        assert s == 0
        return 0
    assert -(1 << (b - 1)) <= s < (1 << (b - 1)), (s, b)
    return s & ((1 << b) - 1)


def f32(x: float) -> float:
    """x rounded to binary32 (the value an f32 field stores)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def str16(s) -> bytes:
    b = s.encode() if isinstance(s, str) else s
    return struct.pack("<H", len(b)) + b


def str32(s) -> bytes:
    b = s.encode() if isinstance(s, str) else s
    return struct.pack("<I", len(b)) + b


def section(tag: bytes, body: bytes, required: bool | int = True) -> bytes:
    return tag + struct.pack("<IQ", int(required), len(body)) + body


def container(payload: bytes, compression: int = 0, major: int = 3, minor: int = 0,
              stored: bytes | None = None, R: int | None = None, reserved: bytes = b"\0\0\0",
              crc: int | None = None) -> bytes:
    """The file of ``payload``: compression 1 deflates it with zlib unless ``stored``
    (the stored payload) is given; ``R`` overrides the header's R, ``crc`` the CRC."""
    if stored is None:
        stored = zlib.compress(payload, 9) if compression == 1 else payload
    R = len(payload) if R is None else R
    head = MAGIC + struct.pack("<HHB", major, minor, compression) + reserved + \
        struct.pack("<QQ", len(stored), R)
    body = head + stored
    return body + struct.pack("<I", zlib.crc32(body) if crc is None else crc)


def payload_of(data: bytes) -> bytes:
    """The payload of a valid file (decompressed)."""
    S = struct.unpack_from("<Q", data, 16)[0]
    stored = data[32:32 + S]
    return zlib.decompress(stored) if data[12] == 1 else stored


def split_payload(payload: bytes):
    """``[(tag, flags, body)]`` of a well-formed payload."""
    out, pos = [], 0
    while pos < len(payload):
        tag = payload[pos:pos + 4]
        flags, L = struct.unpack_from("<IQ", payload, pos + 4)
        out.append((tag, flags, payload[pos + 16:pos + 16 + L]))
        pos += 16 + L
    return out


def join_payload(sections) -> bytes:
    return b"".join(t + struct.pack("<IQ", f, len(b)) + b for t, f, b in sections)


# ---------------------------------------------------------------------------
# a clip as stored
# ---------------------------------------------------------------------------

REST = "rest"              # track mode 2: the joint's rest value
CHANNELS = ["Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"]


@dataclasses.dataclass
class RotConst:
    """A mode-0 rotation: quantized like the first key of a keyed track."""
    qbits: int
    i: int
    abc: tuple


@dataclasses.dataclass
class RotKeyed:
    list: int
    qbits: int
    vstep: float            # an f32 value
    i: int                  # index of the first key's largest component
    abc: tuple              # the codes of the other three components
    s: list                 # n tuples (s_x, s_y, s_z)
    widths: list            # ceil(n / 16) tuples (w_x, w_y, w_z), one per block of 16 segments


@dataclasses.dataclass
class VecKeyed:
    list: int
    bits: tuple
    step: float             # f32
    base: tuple             # f32 x 3
    u: list                 # n + 1 tuples


@dataclasses.dataclass
class KeyList:
    dmin: int
    dbits: int
    codes: list             # n codes


@dataclasses.dataclass
class ClipSpec:
    fps: float
    F: int
    names: list
    parents: list
    rest: list              # J x 10: translation, rotation (w x y z), scale
    metrics: list           # J x (beta, gamma, side)
    lists: list             # KeyList
    rots: list              # J x (RotConst | RotKeyed | REST)
    trans: list             # J x (3-tuple | VecKeyed | REST)
    scales: list | None = None
    decimals: int = 255     # offsets as 3 x f64 (255) or 3 x i32 n with the value n / 10^decimals
    compact: bool = False   # joint flag bits 6 and 7 where the rest rotation / scale is the identity
    source: int = 1
    anim_name: str = "clip"
    skel_flags: int = 0
    joint_flags: list | None = None     # J u8; default: animated bits from the tracks
    end_sites: dict = dataclasses.field(default_factory=dict)    # j -> 3 floats
    nodes: dict = dataclasses.field(default_factory=dict)        # j -> u32
    channels: dict = dataclasses.field(default_factory=dict)     # j -> [names, or int codes as written]
    xtra: dict | None = None
    extra_sections: list = dataclasses.field(default_factory=list)   # (tag, flags, body)
    order: list | None = None           # section tags in writing order

    @property
    def J(self):
        return len(self.names)

    # -- sections ---------------------------------------------------------
    def head(self) -> bytes:
        flags = 1 if self.scales is not None else 0
        return struct.pack("<dIIBB", self.fps, self.F, self.J, flags, self.source) + \
            str32(self.anim_name)

    def offset_codes(self, v):
        """The i32 integers of an offset stored with ``decimals`` digits."""
        return tuple(int(round(x * 10 ** self.decimals)) for x in v)

    def offset_value(self, v):
        """The value a reader gets for the offset v (spec 3.2)."""
        if self.decimals == 255:
            return tuple(float(x) for x in v)
        return tuple(n / float(10 ** self.decimals) for n in self.offset_codes(v))

    def pack_offset(self, v) -> bytes:
        if self.decimals == 255:
            return struct.pack("<3d", *v)
        return struct.pack("<3i", *self.offset_codes(v))

    def skel(self) -> bytes:
        out = [bytes([self.skel_flags, self.decimals])]
        for j in range(self.J):
            fl = self.joint_flags[j] if self.joint_flags is not None else self._default_flags(j)
            rest = self.rest[j]
            rec = str16(self.names[j]) + struct.pack("<iB", self.parents[j], fl) + \
                self.pack_offset(rest[:3])
            if not fl & 64:
                rec += struct.pack("<4d", *rest[3:7])
            if not fl & 128:
                rec += struct.pack("<3d", *rest[7:10])
            if fl & 8:
                rec += self.pack_offset(self.end_sites.get(j, (0.0, 0.0, 0.0)))
            if fl & 16:
                rec += struct.pack("<I", self.nodes.get(j, j))
            if fl & 32:
                ch = self.channels.get(j, [])
                rec += bytes([len(ch)])
                for c in ch:
                    if isinstance(c, int):
                        rec += bytes([c])
                    elif c in CHANNELS:
                        rec += bytes([CHANNELS.index(c)])
                    else:
                        rec += b"\xff" + str16(c)
            out.append(rec)
        return b"".join(out)

    def rest_rotation(self, j):
        """Joint j's rest rotation as a reader has it (divided by its norm)."""
        fl = self.joint_flags[j] if self.joint_flags is not None else self._default_flags(j)
        return (1.0, 0.0, 0.0, 0.0) if fl & 64 else qnormalize(self.rest[j][3:7])

    def rest_scale(self, j):
        fl = self.joint_flags[j] if self.joint_flags is not None else self._default_flags(j)
        return (1.0, 1.0, 1.0) if fl & 128 else tuple(float(x) for x in self.rest[j][7:10])

    def _default_flags(self, j):
        fl = 0
        if isinstance(self.rots[j], RotKeyed):
            fl |= 1
        if isinstance(self.trans[j], VecKeyed):
            fl |= 2
        if self.scales is not None and isinstance(self.scales[j], VecKeyed):
            fl |= 4
        if j in self.end_sites:
            fl |= 8
        if j in self.nodes:
            fl |= 16
        if j in self.channels:
            fl |= 32
        if self.compact and tuple(self.rest[j][3:7]) == (1, 0, 0, 0):
            fl |= 64
        if self.compact and tuple(self.rest[j][7:10]) == (1, 1, 1):
            fl |= 128
        return fl

    def metr(self) -> bytes:
        return b"".join(struct.pack("<ddB", b, g, s) for b, g, s in self.metrics)

    def keys(self) -> bytes:
        out = [struct.pack("<I", len(self.lists))]
        for kl in self.lists:
            out.append(struct.pack("<IIB", len(kl.codes), kl.dmin, kl.dbits))
            out.append(pack_bits([(c, kl.dbits) for c in kl.codes]))
        return b"".join(out)

    def rots_body(self) -> bytes:
        modes = bytes(1 if isinstance(t, RotKeyed) else 2 if t == REST else 0 for t in self.rots)
        out = [modes]
        for t in self.rots:
            if isinstance(t, RotConst):
                out.append(bytes([t.qbits]) + pack_bits([(t.i, 2)] + [(c, t.qbits) for c in t.abc]))
        for t in self.rots:
            if isinstance(t, RotKeyed):
                out.append(struct.pack("<IBf", t.list, t.qbits, t.vstep))
                fields = [(t.i, 2)] + [(c, t.qbits) for c in t.abc]
                for k, sk in enumerate(t.s):
                    w = t.widths[k // 16]
                    if k % 16 == 0:
                        fields += [(b, 5) for b in w]
                    fields += [(signed_code(v, b), b) for v, b in zip(sk, w)]
                out.append(pack_bits(fields))
        return b"".join(out)

    @staticmethod
    def vec_body(tracks) -> bytes:
        modes = bytes(1 if isinstance(t, VecKeyed) else 2 if t == REST else 0 for t in tracks)
        out = [modes]
        for t in tracks:
            if not isinstance(t, VecKeyed) and t != REST:
                out.append(struct.pack("<3d", *t))
        for t in tracks:
            if isinstance(t, VecKeyed):
                out.append(struct.pack("<I3Bf3f", t.list, *t.bits, t.step, *t.base))
                out.append(pack_bits([(v, b) for uk in t.u for v, b in zip(uk, t.bits)]))
        return b"".join(out)

    def sections(self):
        """``[(tag, flags, body)]`` in writing order."""
        secs = {b"HEAD": (1, self.head()), b"SKEL": (1, self.skel()), b"METR": (1, self.metr()),
                b"KEYS": (1, self.keys()), b"ROTS": (1, self.rots_body()),
                b"TRAN": (1, self.vec_body(self.trans))}
        if self.scales is not None:
            secs[b"SCAL"] = (1, self.vec_body(self.scales))
        if self.xtra is not None:
            secs[b"XTRA"] = (0, json.dumps(self.xtra, sort_keys=True).encode())
        out = [(t, f, b) for t, (f, b) in secs.items()]
        out += list(self.extra_sections)
        if self.order is not None:
            rank = {t: i for i, t in enumerate(self.order)}
            out.sort(key=lambda s: rank.get(s[0], len(rank)))
        return out

    def payload(self) -> bytes:
        return join_payload(self.sections())

    def file(self, compression: int = 0, minor: int = 0) -> bytes:
        return container(self.payload(), compression=compression, minor=minor)


# ---------------------------------------------------------------------------
# the model of decoding (spec 3.4 - 3.6, 5, 6)
# ---------------------------------------------------------------------------

def qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def qnormalize(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def expq(x):
    th = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    if th < 1e-3:
        t2 = th * th
        t4 = t2 * t2
        s = 0.5 - t2 / 48.0 + t4 / 3840.0
        c = 1.0 - t2 / 8.0 + t4 / 384.0
    else:
        s = math.sin(th / 2.0) / th
        c = math.cos(th / 2.0)
    return (c, s * x[0], s * x[1], s * x[2])


def geodesic_g(beta, gamma, u):
    """G(u) of spec 5."""
    if beta == gamma:
        d, iperp, id_ = 0, beta, 1.0
    elif gamma == 1.0:
        d, iperp, id_ = 1, 1.0, beta
    else:
        d, iperp, id_ = 2, 1.0, gamma
    M = (u[0], beta * u[1], gamma * u[2])
    A = expq((M[0] / iperp, M[1] / iperp, M[2] / iperp))
    w = (1.0 / id_ - 1.0 / iperp) * M[d]
    e = [0.0, 0.0, 0.0]
    e[d] = w
    return qmul(A, expq(e))


def metric_exp(beta, gamma, side, p, v):
    """EXP(p, v) of spec 5."""
    if side == 0:
        return qmul(p, geodesic_g(beta, gamma, v))
    return qmul(qconj(geodesic_g(beta, gamma, (-v[0], -v[1], -v[2]))), p)


def first_key(qbits, i, abc):
    N = float((1 << qbits) - 1)
    other = [(2.0 * c / N - 1.0) / math.sqrt(2.0) for c in abc]
    sq = 1.0 - other[0] * other[0] - other[1] * other[1] - other[2] * other[2]
    q, o = [], 0
    for m in range(4):
        if m == i:
            q.append(math.sqrt(max(0.0, sq)))
        else:
            q.append(other[o])
            o += 1
    return qnormalize(q)


def list_frames(kl: KeyList):
    f = [0]
    for c in kl.codes:
        f.append(f[-1] + kl.dmin + c)
    return f


class Model:
    """The pose of a valid :class:`ClipSpec` at any time, per spec 6."""

    def __init__(self, spec: ClipSpec):
        self.spec = spec
        self.frames = [list_frames(kl) for kl in spec.lists]
        self.rot_keys = []
        for j, t in enumerate(spec.rots):
            if t == REST:
                self.rot_keys.append(spec.rest_rotation(j))
            elif isinstance(t, RotConst):
                self.rot_keys.append(first_key(t.qbits, t.i, t.abc))
            elif isinstance(t, RotKeyed):
                b, g, s = spec.metrics[j]
                keys = [first_key(t.qbits, t.i, t.abc)]
                for sk in t.s:
                    v = tuple(t.vstep * float(c) for c in sk)
                    keys.append(qnormalize(metric_exp(b, g, s, keys[-1], v)))
                self.rot_keys.append(keys)

    def _segment(self, li, x):
        f = self.frames[li]
        if x >= f[-1]:
            return len(f) - 1, None
        k = max(m for m in range(len(f) - 1) if f[m] <= x)
        return k, (x - f[k]) / (f[k + 1] - f[k])

    def _vec(self, t, x, rest):
        if t == REST:
            return rest
        if not isinstance(t, VecKeyed):
            return tuple(t)
        k, u = self._segment(t.list, x)
        a = tuple(t.base[i] + t.step * float(t.u[k][i]) for i in range(3))
        if u is None:
            return a
        b = tuple(t.base[i] + t.step * float(t.u[k + 1][i]) for i in range(3))
        return tuple(a[i] + u * (b[i] - a[i]) for i in range(3))

    def sample(self, t):
        """``(rotations, translations, scales)`` at time t: lists of J tuples."""
        sp = self.spec
        x = t * sp.fps
        x = 0.0 if not x > 0.0 else min(x, float(sp.F - 1))
        rots, trans, scales = [], [], []
        for j in range(sp.J):
            tr = sp.rots[j]
            if isinstance(tr, RotKeyed):
                k, u = self._segment(tr.list, x)
                keys = self.rot_keys[j]
                if u is None:
                    rots.append(keys[k])
                else:
                    b, g, s = sp.metrics[j]
                    v = tuple(u * (tr.vstep * float(c)) for c in tr.s[k])
                    rots.append(metric_exp(b, g, s, keys[k], v))
            else:
                rots.append(self.rot_keys[j])
            trans.append(self._vec(sp.trans[j], x, sp.offset_value(sp.rest[j][:3])))
            scales.append(self._vec(sp.scales[j], x, sp.rest_scale(j)) if sp.scales is not None
                          else (1.0, 1.0, 1.0))
        return rots, trans, scales


# ---------------------------------------------------------------------------
# the geodesic by integration (independent of the closed form of spec 5)
# ---------------------------------------------------------------------------

def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def geodesic_rk4(beta, gamma, side, p, v, T, steps=4000):
    """The point at time T of the geodesic from p with initial velocity v (body for
    side 0, spatial for side 1) of the left- or right-invariant metric with inertia
    diag(1, beta, gamma), by RK4 on Euler's equations of the free rigid body
    (``I w' = (I w) x w``, ``q' = q (0, w) / 2``).  A right-invariant geodesic is the
    inverse of a left-invariant one: ``q(t)* `` starts at ``p*`` with body velocity
    ``-v``."""
    inertia = (1.0, beta, gamma)
    if side == 1:
        q0, w0 = qconj(p), (-v[0], -v[1], -v[2])
    else:
        q0, w0 = tuple(p), tuple(v)
    M0 = tuple(inertia[i] * w0[i] for i in range(3))

    def deriv(q, M):
        w = tuple(M[i] / inertia[i] for i in range(3))
        dM = _cross(M, w)
        dq = qmul(q, (0.0, w[0], w[1], w[2]))
        return tuple(0.5 * c for c in dq), dM

    def add(a, b, h):
        return tuple(x + h * y for x, y in zip(a, b))

    q, M = q0, M0
    h = T / steps
    for _ in range(steps):
        k1q, k1M = deriv(q, M)
        k2q, k2M = deriv(add(q, k1q, h / 2), add(M, k1M, h / 2))
        k3q, k3M = deriv(add(q, k2q, h / 2), add(M, k2M, h / 2))
        k4q, k4M = deriv(add(q, k3q, h), add(M, k3M, h))
        q = tuple(q[i] + h / 6 * (k1q[i] + 2 * k2q[i] + 2 * k3q[i] + k4q[i]) for i in range(4))
        M = tuple(M[i] + h / 6 * (k1M[i] + 2 * k2M[i] + 2 * k3M[i] + k4M[i]) for i in range(3))
        q = qnormalize(q)
    return qconj(q) if side == 1 else q


def rotation_angle(q, r):
    """The rotation angle between quaternions q and r, ``2 acos(|<q, r>| / (|q| |r|))``
    (the formula of spec 7 before it changed to an atan2 form)."""
    dot = abs(sum(a * b for a, b in zip(q, r)))
    nq = math.sqrt(sum(a * a for a in q))
    nr = math.sqrt(sum(a * a for a in r))
    return 2.0 * math.acos(min(1.0, dot / (nq * nr)))


def precise_angle(q, r):
    """The same angle from the chord between the normalized quaternions (on the same
    side): ``4 asin(|q - r| / 2)``, accurate for tiny angles where the acos of
    :func:`rotation_angle` resolves only about 3e-8 rad."""
    q = qnormalize(q)
    r = qnormalize(r)
    if sum(a * b for a, b in zip(q, r)) < 0:
        r = tuple(-c for c in r)
    chord = math.sqrt(sum((a - b) ** 2 for a, b in zip(q, r)))
    return 4.0 * math.asin(min(1.0, chord / 2.0))


# ---------------------------------------------------------------------------
# random valid clips
# ---------------------------------------------------------------------------

def random_quat(rng: random.Random):
    q = [rng.gauss(0, 1) for _ in range(4)]
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)


def quantize_quat(q, qbits):
    """``(i, abc)`` of a unit quaternion: the largest component's index and the codes
    of the others (sign chosen so that component i is positive)."""
    i = max(range(4), key=lambda m: abs(q[m]))
    if q[i] < 0:
        q = tuple(-c for c in q)
    N = (1 << qbits) - 1
    abc = tuple(min(N, max(0, round((q[m] * math.sqrt(2.0) + 1.0) / 2.0 * N)))
                for m in range(4) if m != i)
    return i, abc


def random_metric(rng: random.Random):
    kind = rng.randrange(5)
    b = math.exp(rng.uniform(math.log(1e-2), math.log(1e2)))
    side = rng.randrange(2)
    if kind == 0:
        return (1.0, 1.0, side)
    if kind == 1:
        return (b, b, side)
    if kind == 2:
        return (b, 1.0, side)
    if kind == 3:
        return (1.0, b, side)
    return (rng.choice([1e-6, 1e6]), 1.0, side) if rng.random() < 0.5 else (1.0, rng.choice([1e-6, 1e6]), side)


def random_list(rng: random.Random, F: int) -> KeyList:
    last = F - 1
    if rng.random() < 0.3:
        divisors = [d for d in range(1, last + 1) if last % d == 0]
        d = rng.choice(divisors)
        return KeyList(dmin=d, dbits=0, codes=[0] * (last // d))
    n = rng.randint(1, last)
    inner = sorted(rng.sample(range(1, last), n - 1)) if n > 1 else []
    frames = [0] + inner + [last]
    deltas = [b - a for a, b in zip(frames, frames[1:])]
    dmin = rng.randint(1, min(deltas))
    codes = [d - dmin for d in deltas]
    dbits = max(c.bit_length() for c in codes) + rng.choice([0, 0, 1, 5])
    return KeyList(dmin=dmin, dbits=min(dbits, 28), codes=codes)


def random_rot_const(rng: random.Random):
    qbits = rng.choice([4, 8, 12, 16, 20, 24, 31])
    i, abc = quantize_quat(random_quat(rng), qbits)
    return RotConst(qbits=qbits, i=i, abc=abc)


def random_rot_track(rng: random.Random, lists, li, max_width=20):
    n = len(lists[li].codes)
    qbits = rng.choice([4, 8, 12, 16, 20, 24, 31])
    vstep = f32(math.exp(rng.uniform(math.log(1e-6), math.log(0.05))))
    i, abc = quantize_quat(random_quat(rng), qbits)
    widths = []
    for _ in range((n + 15) // 16):
        if rng.random() < 0.1:
            widths.append((0, 0, 0))
        else:
            widths.append(tuple(rng.choice([w for w in (0, 1, 3, 8, 12, 16, 20, 31) if w <= max_width])
                                for _ in range(3)))
    s = []
    for k in range(n):
        sk = []
        for b in widths[k // 16]:
            if b == 0:
                sk.append(0)
            else:
                lim = 1 << (b - 1)
                sk.append(rng.choice([-lim, lim - 1, 0, rng.randrange(-lim, lim)]))
        s.append(tuple(sk))
    return RotKeyed(list=li, qbits=qbits, vstep=vstep, i=i, abc=abc, s=s, widths=widths)


def random_vec_track(rng: random.Random, lists, li, scale=False):
    n = len(lists[li].codes)
    bits = tuple(rng.choice([0, 1, 7, 12, 16, 24, 32]) for _ in range(3))
    step = f32(math.exp(rng.uniform(math.log(1e-6), math.log(1e-2))))
    base = tuple(f32(rng.uniform(0.5, 1.5) if scale else rng.uniform(-50, 50)) for _ in range(3))
    u = [tuple(rng.randrange(1 << b) if b else 0 for b in bits) for _ in range(n + 1)]
    return VecKeyed(list=li, bits=bits, step=step, base=base, u=u)


def random_spec(rng: random.Random, J: int | None = None, F: int | None = None) -> ClipSpec:
    J = rng.randint(1, 6) if J is None else J
    F = rng.choice([1, 2, 3, rng.randint(2, 80)]) if F is None else F
    names = [f"joint{j}" if rng.random() < 0.8 else f"j\u00e9{j}\u4e2d" for j in range(J)]
    parents = [-1 if j == 0 or rng.random() < 0.15 else rng.randrange(j) for j in range(J)]
    rest = []
    for _ in range(J):
        nrm = rng.uniform(0.6, 1.9)
        q = random_quat(rng) if rng.random() < 0.7 else (1.0, 0.0, 0.0, 0.0)
        sc = tuple(rng.uniform(0.5, 2) for _ in range(3)) if rng.random() < 0.5 else (1.0, 1.0, 1.0)
        rest.append(tuple(rng.uniform(-3, 3) for _ in range(3)) + tuple(c * nrm for c in q) + sc)
    metrics = [random_metric(rng) for _ in range(J)]
    L = 0 if F == 1 else rng.randint(1, min(3, 3 * J))
    lists = [random_list(rng, F) for _ in range(L)]

    def rot(j):
        if L and rng.random() < 0.7:
            return random_rot_track(rng, lists, rng.randrange(L))
        return REST if rng.random() < 0.4 else random_rot_const(rng)

    def vec(scale):
        if L and rng.random() < 0.5:
            return random_vec_track(rng, lists, rng.randrange(L), scale)
        if rng.random() < 0.3:
            return REST
        return tuple(rng.uniform(0.5, 2) if scale else rng.uniform(-5, 5) for _ in range(3))

    rots = [rot(j) for j in range(J)]
    trans = [vec(False) for _ in range(J)]
    scales = [vec(True) for _ in range(J)] if rng.random() < 0.5 else None
    spec = ClipSpec(fps=rng.choice([24.0, 30.0, 29.97, 120.0, 7.5]), F=F, names=names,
                    parents=parents, rest=rest, metrics=metrics, lists=lists, rots=rots,
                    trans=trans, scales=scales, source=rng.randrange(5),
                    anim_name=rng.choice(["clip", "", "Take \u00e9"]),
                    decimals=rng.choice([255, 255, 0, 3, 6, 8]), compact=rng.random() < 0.5)
    if rng.random() < 0.3:
        spec.skel_flags = 1
        spec.channels = {j: ["Xrotation", "Yrotation", "Zrotation"] + (["Wfoo\u00e9"] if j == 0 else [])
                         for j in range(J)}
    if rng.random() < 0.3:
        spec.skel_flags |= 2
        spec.nodes = {j: 10 + j for j in range(J)}
    if rng.random() < 0.3:
        spec.end_sites = {J - 1: (0.0, 1.0, 0.0)}
    if rng.random() < 0.5:
        spec.xtra = {"bvh_rotation_orders": ["ZXY"] * J}
    if rng.random() < 0.3:
        spec.extra_sections = [(b"ZZZZ", 0, bytes(rng.randrange(256) for _ in range(5)))]
    if rng.random() < 0.3:
        order = [b"HEAD", b"SKEL", b"METR", b"KEYS", b"ROTS", b"TRAN", b"SCAL", b"XTRA", b"ZZZZ"]
        rng.shuffle(order)
        spec.order = order
    return spec


def three_joint_spec() -> ClipSpec:
    """A fixed 3-joint clip: a root with keyed rotation (right-invariant, beta = gamma
    case), translation and scale; a child with a left-invariant gamma == 1 metric and
    a constant translation; a leaf with a beta == 1 metric, its rest rotation and rest
    translation (track mode 2) and a keyed scale on a second, non-uniform key list."""
    rng = random.Random(3)
    F = 31
    lists = [KeyList(dmin=5, dbits=0, codes=[0] * 6),
             KeyList(dmin=2, dbits=4, codes=[0, 3, 1, 2, 2, 0, 1, 2, 1])]
    assert list_frames(lists[1])[-1] == F - 1
    rots = [random_rot_track(rng, lists, 0), random_rot_track(rng, lists, 1), REST]
    rots[0].widths = [(10, 10, 10)]
    rots[0].s = [(rng.randrange(-512, 512), rng.randrange(-512, 512), rng.randrange(-512, 512))
                 for _ in range(6)]
    rots[0].vstep = f32(0.002)
    trans = [random_vec_track(rng, lists, 0), (0.0, 1.5, 0.0), REST]
    scales = [random_vec_track(rng, lists, 0, True), (1.0, 1.0, 1.0),
              random_vec_track(rng, lists, 1, True)]
    return ClipSpec(fps=30.0, F=F, names=["root", "spine", "head"], parents=[-1, 0, 1],
                    rest=[(0, 0, 0, 1, 0, 0, 0, 1, 1, 1), (0, 1.5, 0, 1, 0, 0, 0, 1, 1, 1),
                          (0, 1, 0, 0.8, 0, 0.6, 0, 1, 1, 1)],
                    metrics=[(2.5, 2.5, 1), (0.3, 1.0, 0), (1.0, 4.0, 0)],
                    lists=lists, rots=rots, trans=trans, scales=scales, source=1,
                    anim_name="three", skel_flags=1,
                    channels={0: ["Xposition", "Yposition", "Zposition", "Zrotation",
                                  "Xrotation", "Yrotation"],
                              1: ["Zrotation", "Xrotation", "Yrotation"],
                              2: ["Zrotation", "Xrotation", "Yrotation"]},
                    end_sites={2: (0.0, 0.5, 0.0)},
                    xtra={"bvh_rotation_orders": ["ZXY", "ZXY", "ZXY"]})
