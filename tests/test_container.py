"""The .geoanim container: round trip, quantization bounds, versioning, corruption."""

import math
import struct
import zlib

import numpy as np
import pytest

from geoanim.format import container as ct
from geoanim.format import quantize
from geoanim.core import quaternion as qm
from geoanim.clip import Skeleton
from geoanim.errors import FormatError, GeoanimError


def build_contents(K=5, J=4, bits=16, scales=True, seed=0, filt=1, extra=None, compression="auto"):
    rng = np.random.default_rng(seed)
    F = 3 * (K - 1) + 1
    kf = np.arange(K) * 3
    sk = Skeleton(names=[f"j{i}" for i in range(J)], parents=[-1] + list(range(J - 1)),
                  offsets=rng.normal(size=(J, 3)),
                  rest_rotations=qm.normalize(rng.normal(size=(J, 4))),
                  rest_scales=np.ones((J, 3)) * 1.5,
                  bvh_channels=[("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation",
                                 "Yrotation")] + [("Zrotation", "Xrotation", "Yrotation")] * (J - 1),
                  end_sites=[None] * (J - 1) + [np.array([0.0, 1.0, 0.25])],
                  gltf_nodes=list(range(3, 3 + J)))
    rot = qm.make_continuous(qm.normalize(rng.normal(size=(K, J, 4))), axis=0)
    rc = np.zeros(J, dtype=bool)
    rc[1] = True
    rot[:, 1] = rot[0, 1]
    tr = rng.normal(size=(K, J, 3)) * 10
    tc = np.ones(J, dtype=bool)
    tc[0] = False
    tr[:, 1:] = tr[0, 1:]
    sc = sconst = None
    if scales:
        sc = 1.0 + 0.1 * rng.normal(size=(K, J, 3))
        sconst = np.zeros(J, dtype=bool)
        sconst[2] = True
        sc[:, 2] = sc[0, 2]
    return ct.Contents(
        fps=30.0, frames=F, key_frames=kf, skeleton=sk,
        animated_rotation=np.ones(J, bool), animated_translation=~tc,
        animated_scale=np.zeros(J, bool) if sc is None else ~sconst,
        beta=np.linspace(0.05, 20, J), gamma=np.linspace(20, 0.05, J),
        side=(np.arange(J) % 2).astype(np.int8), rotations=rot, rot_const=rc,
        translations=tr, trans_const=tc, scales=sc, scale_const=sconst, bits=bits,
        interp="geodesic", objective="hybrid", name="Take ünïcode", source_format="bvh",
        extra=extra if extra is not None else {"bvh_rotation_orders": ["ZXY"] * J, "gltf_time_offset": 0.5},
        filter=filt, compression=compression)


def _rebuild(payload: bytes, major=1, minor=0, method=0) -> bytes:
    """A container with a given (uncompressed) payload and a valid checksum."""
    stored = payload if method == 0 else zlib.compress(payload)
    head = ct.MAGIC + struct.pack("<HHB3xQQ", major, minor, method, len(stored), len(payload))
    body = head + stored
    return body + struct.pack("<I", zlib.crc32(body))


def _payload(data: bytes) -> bytes:
    return ct.peek(data)[2]


# ---------------------------------------------------------------------------
# round trip
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("bits", [8, 11, 16, 32])
@pytest.mark.parametrize("filt", [0, 1])
def test_roundtrip_fields(bits, filt):
    c = build_contents(bits=bits, filt=filt)
    data = ct.pack(c)
    d = ct.unpack(data, "x.geoanim")
    assert d.fps == c.fps and d.frames == c.frames and d.bits == bits and d.filter == filt
    assert np.array_equal(d.key_frames, c.key_frames)
    assert d.name == c.name and d.source_format == "bvh" and d.interp == "geodesic"
    assert d.objective == "hybrid"
    assert d.extra == {"bvh_rotation_orders": ["ZXY"] * 4, "gltf_time_offset": 0.5}
    sk, s0 = d.skeleton, c.skeleton
    assert sk.names == s0.names
    assert np.array_equal(sk.parents, s0.parents)
    assert np.array_equal(sk.offsets, s0.offsets)
    assert np.allclose(sk.rest_rotations, s0.rest_rotations, atol=1e-15)
    assert np.array_equal(sk.rest_scales, s0.rest_scales)
    assert [tuple(x) for x in sk.bvh_channels] == [tuple(x) for x in s0.bvh_channels]
    assert sk.gltf_nodes == s0.gltf_nodes
    assert sk.end_sites[:3] == [None] * 3 and np.array_equal(sk.end_sites[3], s0.end_sites[3])
    assert np.array_equal(d.beta, c.beta) and np.array_equal(d.gamma, c.gamma)
    assert np.array_equal(d.side, c.side)
    assert np.array_equal(d.rot_const, c.rot_const)
    assert np.array_equal(d.animated_translation, c.animated_translation)
    # constant tracks are exact, keyed tracks within the quantization bounds
    assert np.array_equal(d.rotations[:, 1], c.rotations[:, 1])
    ang = qm.angle(d.rotations, c.rotations)
    assert ang.max() <= ct.rotation_error_bound(bits)
    assert np.array_equal(d.translations[:, 1:], c.translations[:, 1:])
    tb = ct.translation_bits(bits)
    span = c.translations[:, 0].max(0) - c.translations[:, 0].min(0)
    assert np.all(np.abs(d.translations[:, 0] - c.translations[:, 0]) <= span / (2 ** tb - 1) / 2 * 1.001 + 1e-12)
    assert np.array_equal(d.scales[:, 2], c.scales[:, 2])
    assert np.abs(d.scales - c.scales).max() < 1e-4
    # the key rotations are hemisphere-continuous along keys
    assert np.all(np.sum(d.rotations[1:] * d.rotations[:-1], axis=-1) >= 0)


def test_unpack_is_a_fixed_point():
    """Re-packing decoded contents gives the same decoded values (the encoder fits on these)."""
    c = build_contents()
    d1 = ct.roundtrip(c)
    d2 = ct.unpack(ct.pack(c))
    assert np.array_equal(d1.rotations, d2.rotations)
    assert np.array_equal(d1.translations, d2.translations)


def test_deterministic_and_compression_choice():
    a = ct.pack(build_contents())
    b = ct.pack(build_contents())
    assert a == b
    sizes = ct.payload_sizes(build_contents())
    assert len(a) == min(sizes.values())
    for m in ("none", "zlib", "xz"):
        d = ct.unpack(ct.pack(build_contents(compression=m)))
        assert d.stored_compression == m


def test_no_scales_and_single_key():
    c = build_contents(K=1, scales=False)
    c.frames = 1
    d = ct.unpack(ct.pack(c))
    assert d.scales is None and d.keyframes == 1 and d.frames == 1


@pytest.mark.parametrize("bits", list(range(2, 33)))
def test_bit_streams(bits):
    rng = np.random.default_rng(bits)
    v = rng.integers(0, 2 ** bits, size=37, dtype=np.uint64)
    v[0] = 2 ** bits - 1
    b = quantize.pack_bits(v, bits)
    assert len(b) == (37 * bits + 7) // 8
    assert np.array_equal(quantize.unpack_bits(b, 37, bits), v)
    d = quantize.delta_codes(v, bits, 1, 37)
    assert np.array_equal(quantize.undelta_codes(d, bits, 1, 37), v)


# ---------------------------------------------------------------------------
# quantization error bounds
# ---------------------------------------------------------------------------

def _hard_quaternions(n, seed):
    rng = np.random.default_rng(seed)
    q = [qm.normalize(rng.normal(size=(n, 4)))]
    # near the worst case: two or more components of equal magnitude
    q.append(qm.normalize(np.sign(rng.normal(size=(n, 4))) * (1 + 1e-3 * rng.normal(size=(n, 4)))))
    q.append(qm.normalize(np.array([[1, 1, 0, 0], [1, 1, 1, 0], [1, 0, 0, 0]], float)))
    return np.concatenate(q)


@pytest.mark.parametrize("bits", list(range(8, 17)) + [32])
def test_smallest_three_error_bound(bits):
    q = _hard_quaternions(20000, bits)
    idx, n = ct.quantize_quaternions(q, bits)
    r = ct.dequantize_quaternions(idx, n, bits)
    err = qm.angle(q, r)
    bound = ct.rotation_error_bound(bits)
    assert err.max() <= bound
    if bits <= 16:
        # the bound is tight: the measured worst case is within a factor of 1.5
        assert err.max() >= bound / 1.5
    assert np.all(n < 2 ** bits)


def test_documented_bounds():
    """docs/format.md quotes these numbers."""
    assert math.isclose(math.degrees(ct.rotation_error_bound(16)), 0.00428, rel_tol=1e-2)
    assert ct.rotation_error_bound(16) < 1e-4
    assert math.degrees(ct.rotation_error_bound(32)) < 1e-6
    assert math.isclose(math.degrees(ct.rotation_error_bound(8)), 1.106, rel_tol=1e-2)


# ---------------------------------------------------------------------------
# refusal
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small():
    return ct.pack(build_contents(K=3, J=2, scales=False, extra={"a": 1}))


def test_small_container_is_small(small):
    assert len(small) < 1000


def test_wrong_magic(small):
    with pytest.raises(FormatError, match="magic"):
        ct.unpack(b"GEOANIX\x00" + small[8:])
    with pytest.raises(FormatError, match="magic"):
        ct.unpack(b"")


def test_unknown_major_version(small):
    data = _rebuild(_payload(small), major=2)
    with pytest.raises(FormatError, match="major version 2"):
        ct.unpack(data)


def test_newer_minor_version_and_unknown_optional_section_are_accepted(small):
    p = _payload(small)
    extra = ct.section(b"ZZZZ", b"future data" * 10, required=False)
    d = ct.unpack(_rebuild(p + extra, minor=7))
    ref = ct.unpack(small)
    assert np.array_equal(d.rotations, ref.rotations) and d.version == (1, 7)


def test_unknown_required_section_is_refused(small):
    p = _payload(small) + ct.section(b"ZZZZ", b"x", required=True)
    with pytest.raises(FormatError, match="ZZZZ"):
        ct.unpack(_rebuild(p))


def test_every_byte_flip_is_refused(small):
    for i in range(len(small)):
        for x in (0xFF, 0x01):
            bad = bytearray(small)
            bad[i] ^= x
            with pytest.raises(GeoanimError):
                ct.unpack(bytes(bad), "f.geoanim")


def test_every_truncation_is_refused(small):
    for n in range(len(small)):
        with pytest.raises(GeoanimError):
            ct.unpack(small[:n])
    with pytest.raises(GeoanimError):
        ct.unpack(small + b"\x00")


def test_lengths_claiming_more_than_the_file(small):
    p = _payload(small)
    # stored payload length in the header larger than the file
    bad = bytearray(small)
    bad[16:24] = struct.pack("<Q", 1 << 60)
    with pytest.raises(FormatError, match="truncated"):
        ct.unpack(bytes(bad))
    # decompressed length announced larger than the limit (checksum valid)
    head = ct.MAGIC + struct.pack("<HHB3xQQ", 1, 0, 1, len(zlib.compress(p)), 1 << 50)
    body = head + zlib.compress(p)
    with pytest.raises(FormatError):
        ct.unpack(body + struct.pack("<I", zlib.crc32(body)))
    # decompressed length announced smaller than the real one
    head = ct.MAGIC + struct.pack("<HHB3xQQ", 1, 0, 1, len(zlib.compress(p)), len(p) - 1)
    body = head + zlib.compress(p)
    with pytest.raises(FormatError, match="length"):
        ct.unpack(body + struct.pack("<I", zlib.crc32(body)))
    # a section claiming more than the payload holds
    q = bytearray(p)
    q[8:16] = struct.pack("<Q", 1 << 40)            # HEAD's length field
    with pytest.raises(FormatError, match="claims"):
        ct.unpack(_rebuild(bytes(q)))


def _replace_section(p: bytes, tag: bytes, body: bytes) -> bytes:
    secs = ct.read_sections(p)
    out = []
    for name, (flags, b) in secs.items():
        out.append(ct.section(name.encode(), body if name.encode() == tag else b, bool(flags & 1)))
    return b"".join(out)


def test_counts_larger_than_the_data_are_refused_before_allocating(small):
    p = _payload(small)
    head = ct.read_sections(p)["HEAD"][1]
    for field, value in ((2, 1 << 27), (3, 60000), (4, 3)):     # frames, joints, keys
        vals = list(struct.unpack("<dIIIBBBBB", head[:25]))
        vals[field] = value
        newhead = struct.pack("<dIIIBBBBB", *vals) + head[25:]
        with pytest.raises(FormatError):
            ct.unpack(_rebuild(_replace_section(p, b"HEAD", newhead)))
    # the ROTS section one byte short, or with a bad track mode
    rots = ct.read_sections(p)["ROTS"][1]
    with pytest.raises(FormatError, match="ROTS"):
        ct.unpack(_rebuild(_replace_section(p, b"ROTS", rots[:-1])))
    with pytest.raises(FormatError, match="ROTS"):
        ct.unpack(_rebuild(_replace_section(p, b"ROTS", rots[:1] + b"\x07" + rots[2:])))


def test_missing_and_duplicate_sections(small):
    p = _payload(small)
    secs = ct.read_sections(p)
    without = b"".join(ct.section(n.encode(), b, bool(f & 1)) for n, (f, b) in secs.items() if n != "METR")
    with pytest.raises(FormatError, match="METR"):
        ct.unpack(_rebuild(without))
    dup = p + ct.section(b"METR", secs["METR"][1])
    with pytest.raises(FormatError, match="duplicate"):
        ct.unpack(_rebuild(dup))


def test_bad_values_are_refused(small):
    p = _payload(small)
    metr = bytearray(ct.read_sections(p)["METR"][1])
    metr[0:8] = struct.pack("<d", -1.0)
    with pytest.raises(FormatError, match="metric"):
        ct.unpack(_rebuild(_replace_section(p, b"METR", bytes(metr))))
    metr = bytearray(ct.read_sections(p)["METR"][1])
    metr[16] = 2
    with pytest.raises(FormatError, match="side"):
        ct.unpack(_rebuild(_replace_section(p, b"METR", bytes(metr))))
    keys = np.frombuffer(ct.read_sections(p)["KEYS"][1], "<u4").copy()
    keys[1] = keys[0]
    with pytest.raises(FormatError, match="key frames"):
        ct.unpack(_rebuild(_replace_section(p, b"KEYS", keys.tobytes())))
    with pytest.raises(FormatError, match="XTRA"):
        ct.unpack(_rebuild(_replace_section(p, b"XTRA", b"{not json")))


def test_pack_refuses_bad_contents():
    c = build_contents()
    c.bits = 17
    with pytest.raises(GeoanimError, match="bits"):
        ct.pack(c)
    c = build_contents()
    c.beta = c.beta * 0
    with pytest.raises(GeoanimError, match="metric"):
        ct.pack(c)


def test_mutated_payloads_with_valid_checksums_raise_only_format_errors():
    """Random byte changes inside the payload, with the checksum recomputed (so the
    parser itself is exercised): unpack succeeds or raises GeoanimError, nothing else."""
    rng = np.random.default_rng(0)
    base = ct.peek(ct.pack(build_contents(K=4, J=3, compression="none")))[2]
    refused = 0
    for _ in range(3000):
        p = bytearray(base)
        for _ in range(rng.integers(1, 4)):
            p[rng.integers(0, len(p))] = rng.integers(0, 256)
        if rng.random() < 0.1:
            p = p[:rng.integers(0, len(p))]
        try:
            ct.unpack(_rebuild(bytes(p)))
        except GeoanimError:
            refused += 1
    assert refused > 1000


# ---------------------------------------------------------------------------
# issue 9: per-bone key mask (section KMSK, version 1.1)
# ---------------------------------------------------------------------------

def _masked(K=9, J=4, bits=16, filt=1, scales=False):
    c = build_contents(K=K, J=J, bits=bits, filt=filt, scales=scales)
    m = np.ones((K, J), dtype=bool)
    m[[2, 3, 5], 0] = False
    m[[1, 7], 2] = False
    m[4, 1] = False                 # joint 1 is constant: its column is ignored
    c.key_mask = m
    return c


@pytest.mark.parametrize("bits", [8, 11, 16, 32])
@pytest.mark.parametrize("filt", [0, 1])
def test_key_mask_roundtrip(bits, filt):
    c = _masked(bits=bits, filt=filt)
    data = ct.pack(c)
    d = ct.unpack(data)
    assert d.version == (1, 1) and "KMSK" in ct.read_sections(ct.peek(data)[2])
    keyed = ~c.rot_const
    assert np.array_equal(d.key_mask[:, keyed], c.key_mask[:, keyed])
    assert d.key_mask[:, ~keyed].all()
    # kept entries: the same values as the unmasked container's; masked entries are NaN
    ref = ct.unpack(ct.pack(build_contents(K=9, J=4, bits=bits, filt=filt, scales=False)))
    km = d.key_mask
    assert np.all(np.isnan(d.rotations[~km])) and np.all(np.isfinite(d.rotations[km]))
    assert qm.angle(d.rotations[km], ref.rotations[km]).max() <= 1e-12
    # hemisphere-continuous along each joint's own keys
    for j in range(4):
        q = d.rotations[km[:, j], j]
        assert np.all(np.sum(q[1:] * q[:-1], axis=-1) >= 0)
    # fewer stored rotations: smaller uncompressed ROTS
    assert len(ct.read_sections(ct.peek(ct.pack(_masked(bits=bits, filt=filt)))[2])["ROTS"][1]) < \
        len(ct.read_sections(ct.peek(ct.pack(build_contents(K=9, J=4, bits=bits, filt=filt, scales=False)))[2])["ROTS"][1])
    # re-packing the unpacked contents is a fixed point (the NaN entries are not stored)
    d2 = ct.unpack(ct.pack(d))
    assert np.array_equal(d2.key_mask, d.key_mask)
    assert np.array_equal(d2.rotations[km], d.rotations[km])


def test_key_mask_all_true_writes_version_1_0_unchanged():
    c = build_contents()
    ref = ct.pack(c)
    c.key_mask = np.ones((c.keyframes, c.joints), dtype=bool)
    c.key_mask[2, 1] = False        # a constant joint's bits do not count
    assert ct.pack(c) == ref
    d = ct.unpack(ref)
    assert d.version == (1, 0) and d.key_mask is None


def test_pack_refuses_bad_key_masks():
    c = _masked()
    c.key_mask[0, 0] = False
    with pytest.raises(GeoanimError, match="first and the last key"):
        ct.pack(c)
    c = _masked()
    c.key_mask = c.key_mask[:-1]
    with pytest.raises(GeoanimError, match="key mask"):
        ct.pack(c)
    c = _masked()
    c.interp = "smooth"
    with pytest.raises(GeoanimError, match="piecewise geodesic"):
        ct.pack(c)


def test_malformed_key_masks_are_refused():
    c = _masked(filt=0)
    c.compression = "none"
    p = _payload(ct.pack(c))
    secs = ct.read_sections(p)
    kmsk = secs["KMSK"][1]
    T, row = 3, 2                    # 3 keyed joints, 9 keys -> 2 bytes per joint
    assert len(kmsk) == T * row
    assert ct.unpack(_rebuild(p, minor=1)).key_mask is not None
    for body, msg in ((kmsk[:-1], "KMSK has"), (kmsk + b"\x00", "KMSK has"),
                      (bytes([kmsk[0] & 0xFE]) + kmsk[1:], "first or last"),         # first key
                      (kmsk[:1] + bytes([kmsk[1] & 0xFE]) + kmsk[2:], "first or last"),  # key 8
                      (kmsk[:1] + bytes([kmsk[1] | 0x02]) + kmsk[2:], "padding"),
                      (bytes([kmsk[0] | 0x0C]) + kmsk[1:], "ROTS has")):             # popcount
        with pytest.raises(FormatError, match=msg):
            ct.unpack(_rebuild(_replace_section(p, b"KMSK", body), minor=1))
    # ROTS one byte short of the popcount, and KMSK in a smooth-mode file
    with pytest.raises(FormatError, match="ROTS"):
        ct.unpack(_rebuild(_replace_section(p, b"ROTS", secs["ROTS"][1][:-1]), minor=1))
    head = bytearray(secs["HEAD"][1])
    head[21] = 1                     # interp = smooth
    with pytest.raises(FormatError, match="KMSK"):
        ct.unpack(_rebuild(_replace_section(p, b"HEAD", bytes(head)), minor=1))
    # without KMSK the shorter ROTS does not match the full key count either
    without = b"".join(ct.section(n.encode(), b, bool(f & 1)) for n, (f, b) in secs.items() if n != "KMSK")
    with pytest.raises(FormatError, match="ROTS"):
        ct.unpack(_rebuild(without))


def test_key_mask_cli_exit_status(tmp_path):
    """A corrupt mask through the CLI: exit status 2 with a message."""
    from conftest import run_cli
    c = _masked(filt=0)
    c.compression = "none"
    p = _payload(ct.pack(c))
    kmsk = ct.read_sections(p)["KMSK"][1]
    bad = tmp_path / "bad.geoanim"
    bad.write_bytes(_rebuild(_replace_section(p, b"KMSK", bytes([kmsk[0] & 0xFE]) + kmsk[1:]), minor=1))
    r = run_cli("info", bad)
    assert r.returncode == 2 and b"KMSK" in r.stderr
