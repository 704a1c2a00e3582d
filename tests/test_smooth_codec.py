"""Tests of the smooth mode as the codec writes it (issue 10): the C¹ translation curve
(smooth_vectors / fit_vector_offsets), the TRAT section (version 1.2), the smooth default
of encode, the memory chunking (same results), the encode report's bi-invariant row, the
eval ``smooth:1,1,left`` row and ``info``'s key-velocity summary.  Rotation rates (VRAT)
are tested in tests/test_rates.py."""

import json
import math
import struct

import numpy as np
import pytest

from geoanim.encoder import encode as codec
from geoanim.format import container as ct
from geoanim.evaluate import methods as evaluate
from geoanim.io import formats
from geoanim.curves import interpolation as ip
from geoanim.core import quaternion as qm
from geoanim.curves import smooth
from geoanim.errors import FormatError, GeoanimError
from geoanim.curves.sampling import sample_vectors
from geoanim.decode import decode_bytes, decode_contents
from geoanim.encoder import contents
from geoanim.format import quantize
from geoanim.encoder import bone_curves, smooth_fit
from geoanim.curves import smooth_vectors as SV

from conftest import (SAMPLES, assert_refused_by_cli, chain_clip, perturbations, rebuild_container,
                      run_cli, with_sections)

WALK = SAMPLES / "walk.bvh"


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------

def _clip(F=41, J=4, seed=7, move_root=True, const=(2,)):
    """The chain clip with a moving root; joint ``const`` has no rotation animation."""
    return chain_clip(F, J, seed, const=const, move_root=move_root)


def _vec_keys(K=8, J=3, seed=0, uniform=False):
    rng = np.random.default_rng(seed)
    kt = np.arange(K) * 0.1 if uniform else np.cumsum(np.r_[0.0, rng.uniform(0.05, 0.2, K - 1)])
    kv = np.cumsum(rng.normal(size=(K, J, 3)), axis=0)
    return kt, kv


@pytest.fixture(scope="module")
def encoded():
    clip = _clip()
    data, report = codec.encode_clip(clip, step=4)          # smooth by default
    return clip, data, report


# ---------------------------------------------------------------------------
# 1. smooth_vectors
# ---------------------------------------------------------------------------

def test_smooth_vectors_passes_through_keys_and_is_c1():
    kt, kv = _vec_keys()
    K, J = kv.shape[:2]
    o = np.random.default_rng(1).normal(size=(K, J, 3)) * 0.3
    for off in (None, o):
        assert np.array_equal(SV.smooth_vectors(kt, kv, kt, off), kv)
        near = SV.smooth_vectors(kt, kv, kt[1:] - 1e-10, off)
        np.testing.assert_allclose(near, kv[1:], atol=1e-7)
        h = 1e-6
        inner = kt[1:-1]
        f = lambda T: SV.smooth_vectors(kt, kv, T, off)
        left = (f(inner) - f(inner - h)) / h
        right = (f(inner + h) - f(inner)) / h
        scale = np.abs(left).max()
        assert scale > 1.0
        assert np.max(np.abs(left - right)) < 1e-4 * scale      # O(h) one-sided differences
    # linear interpolation has corners at those keys (the test can tell)
    lin = lambda T: sample_vectors(kt, kv, T)
    assert np.max(np.abs((lin(inner) - lin(inner - h)) - (lin(inner + h) - lin(inner)))) / h > 0.1


def test_smooth_vectors_c1_tight():
    """Central second-order one-sided differences: the slope jump at inner keys is ~1e-6 relative."""
    kt, kv = _vec_keys(seed=3)
    K, J = kv.shape[:2]
    o = np.random.default_rng(2).normal(size=(K, J, 3)) * 0.3
    f = lambda T: SV.smooth_vectors(kt, kv, T, o)
    t0 = kt[1:-1]
    h = 1e-5
    dl = (3 * f(t0) - 4 * f(t0 - h) + f(t0 - 2 * h)) / (2 * h)
    dr = (-3 * f(t0) + 4 * f(t0 + h) - f(t0 + 2 * h)) / (2 * h)
    assert np.max(np.abs(dl - dr)) < 1e-6 * np.abs(dl).max()
    # and the slope is vector_rates + o / span
    m = SV.vector_rates(kt, kv) + o / smooth.key_spans(kt)[:, None, None]
    np.testing.assert_allclose(dr, m[1:-1], atol=1e-6 * np.abs(m).max())


def test_smooth_vectors_zero_offsets_uniform_is_catmull_rom():
    kt, kv = _vec_keys(uniform=True)
    d = 0.1
    cr = (kv[2:] - kv[:-2]) / (2 * d)
    m = SV.vector_rates(kt, kv)
    np.testing.assert_allclose(m[1:-1], cr, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m[0], (kv[1] - kv[0]) / d, rtol=1e-12)
    np.testing.assert_allclose(m[-1], (kv[-1] - kv[-2]) / d, rtol=1e-12)
    # the curve's slope at inner keys is Catmull-Rom's, and its segment is the Hermite cubic
    f = lambda T: SV.smooth_vectors(kt, kv, T, np.zeros_like(kv))
    h = 1e-5
    t0 = kt[1:-1]
    dr = (-3 * f(t0) + 4 * f(t0 + h) - f(t0 + 2 * h)) / (2 * h)       # second-order one-sided
    dl = (3 * f(t0) - 4 * f(t0 - h) + f(t0 - 2 * h)) / (2 * h)
    np.testing.assert_allclose(dr, cr, atol=1e-6 * np.abs(cr).max())
    np.testing.assert_allclose(dl, cr, atol=1e-6 * np.abs(cr).max())
    k, s = 2, 0.37
    p = kv[k] * (2 * s**3 - 3 * s**2 + 1) + kv[k + 1] * (3 * s**2 - 2 * s**3) \
        + d * ((s**3 - 2 * s**2 + s) * cr[k - 1] + (s**3 - s**2) * cr[k])
    np.testing.assert_allclose(f(np.array([kt[k] + s * d]))[0], p, atol=1e-12)
    assert np.array_equal(f(kt[:3] + 0.03), SV.smooth_vectors(kt, kv, kt[:3] + 0.03))


def test_smooth_vectors_is_linear_in_offsets():
    kt, kv = _vec_keys(seed=5)
    rng = np.random.default_rng(3)
    o1, o2 = rng.normal(size=(2,) + kv.shape)
    t = np.linspace(kt[0], kt[-1], 57)
    c0 = SV.smooth_vectors(kt, kv, t, np.zeros_like(kv))
    c1 = SV.smooth_vectors(kt, kv, t, o1)
    c2 = SV.smooth_vectors(kt, kv, t, o2)
    c12 = SV.smooth_vectors(kt, kv, t, o1 + o2)
    np.testing.assert_allclose(c12 - c0, (c1 - c0) + (c2 - c0), atol=1e-12)
    assert np.abs(c1 - c0).max() > 1e-2                       # the offsets are not ignored


def test_smooth_vectors_reproduces_a_cubic_with_its_slopes():
    rng = np.random.default_rng(4)
    kt = np.cumsum(np.r_[0.0, rng.uniform(0.3, 1.2, 6)])
    a = rng.normal(size=(4, 2, 3))
    P = lambda t: a[0] + a[1] * t[..., None, None] + a[2] * t[..., None, None] ** 2 \
        + a[3] * t[..., None, None] ** 3
    dP = lambda t: a[1] + 2 * a[2] * t[..., None, None] + 3 * a[3] * t[..., None, None] ** 2
    kv = P(kt)
    span = smooth.key_spans(kt)[:, None, None]
    o = dP(kt) * span - SV.vector_rates(kt, kv) * span
    t = np.linspace(kt[0], kt[-1], 101)
    np.testing.assert_allclose(SV.smooth_vectors(kt, kv, t, o), P(t), atol=1e-10)
    # without the right slopes it does not (the test can fail)
    assert np.abs(SV.smooth_vectors(kt, kv, t) - P(t)).max() > 1e-3


# ---------------------------------------------------------------------------
# 2. fit_vector_offsets
# ---------------------------------------------------------------------------

def _traj(t):
    return np.stack([np.sin(1.7 * t) + 0.3 * t, np.cos(2.3 * t) * np.exp(-0.2 * t),
                     0.5 * np.sin(0.9 * t + 1.0) * t], -1)


def _vec_objective(kt, kv, t, target, o, ridge):
    """Σ |curve − target|² over frames not at key times + ridge Σ |o|² (independent:
    evaluates smooth_vectors)."""
    inner = ~np.isin(t, kt)
    c = SV.smooth_vectors(kt, kv, t[inner], o)
    return float(np.sum((c - target[inner]) ** 2) + ridge * np.sum(o ** 2))


@pytest.mark.parametrize("ridge", [smooth.RATE_RIDGE, 0.1])
def test_fit_vector_offsets_is_least_squares(ridge):
    F, J = 49, 2
    t = np.arange(F) / 10.0
    tv = np.stack([_traj(t), _traj(1.3 * t + 0.5)], axis=1)
    gaps = np.random.default_rng(0).integers(2, 8, F)
    kf = np.cumsum(np.r_[0, gaps])
    kf = np.r_[kf[kf < F - 2], F - 1]
    kt, kv = t[kf], tv[kf]
    o = SV.fit_vector_offsets(kt, kv, t, tv, ridge=ridge)
    assert o.shape == kv.shape and np.all(np.isfinite(o)) and np.abs(o).max() > 1e-3
    f = lambda oo: _vec_objective(kt, kv, t, tv, oo, ridge)
    f0 = f(o)
    rng = np.random.default_rng(1)
    for _, fp, fm in perturbations(f, o, rng, (1e-3, 1e-1), 5):
        assert fp > f0 and fm > f0
        assert abs(fp - fm) <= 1e-6 * (fp + fm - 2 * f0)        # zero gradient
    for k in range(len(kt)):                                     # key by key
        d = np.zeros_like(o)
        d[k] = 1e-2 * rng.normal(size=(J, 3))
        fp, fm = f(o + d), f(o - d)
        assert abs(fp - fm) <= 1e-6 * (fp + fm - 2 * f0)
    assert f0 < f(np.zeros_like(o))
    # in-between frames only: frames at key times change nothing
    inb = np.setdiff1d(np.arange(F), kf)
    np.testing.assert_allclose(SV.fit_vector_offsets(kt, kv, t[inb], tv[inb], ridge=ridge), o,
                               atol=1e-12)


def test_fit_vector_offsets_beats_linear_on_dense_trajectory():
    F = 121
    t = np.arange(F) / 30.0
    tv = _traj(2.0 * t)[:, None]
    kf = ip.keyframe_indices(F, step=6)
    inb = np.setdiff1d(np.arange(F), kf)
    kt, kv = t[kf], tv[kf]
    o = SV.fit_vector_offsets(kt, kv, t[inb], tv[inb])
    fit = SV.smooth_vectors(kt, kv, t[inb], o)
    lin = sample_vectors(kt, kv, t[inb])
    e_fit = np.linalg.norm(fit - tv[inb], axis=-1).mean()
    e_lin = np.linalg.norm(lin - tv[inb], axis=-1).mean()
    e_bes = np.linalg.norm(SV.smooth_vectors(kt, kv, t[inb]) - tv[inb], axis=-1).mean()
    assert e_lin > 1e-4
    assert e_fit < 0.5 * e_lin
    assert e_fit <= e_bes


def test_fit_vector_offsets_without_inbetweens_is_zero():
    kt, kv = _vec_keys()
    o = SV.fit_vector_offsets(kt, kv, kt, kv)
    assert o.shape == kv.shape and np.all(o == 0)
    o = SV.fit_vector_offsets(kt, kv, np.zeros(0), np.zeros((0,) + kv.shape[1:]))
    assert np.all(o == 0)


# ---------------------------------------------------------------------------
# 3. the codec: TRAT
# ---------------------------------------------------------------------------

def test_smooth_encode_writes_trat(encoded):
    clip, data, report = encoded
    assert report["interp"] == "smooth"
    c = ct.unpack(data)
    assert c.interp == "smooth" and c.version == (1, 2)
    assert "TRAT" in ct.read_sections(ct.peek(data)[2])
    keyed_t = ~np.asarray(c.trans_const, dtype=bool)
    assert keyed_t[0] and not keyed_t[1:].any()
    K, J = c.keyframes, c.joints
    assert c.trate.shape == (K, J, 3) and c.trate.dtype == np.int64
    assert np.all(c.trate[:, ~keyed_t] == 0) and np.any(c.trate[:, keyed_t] != 0)
    assert c.trate_quantum == quantize.rate_quanta(c.key_frames, clip, c.translations, keyed_t)[1]
    # pack / unpack round trip, exactly
    c2 = ct.unpack(ct.pack(c))
    np.testing.assert_array_equal(c2.trate, c.trate)
    assert c2.trate_quantum == c.trate_quantum and c2.version == (1, 2)


def test_decoded_translations_are_the_stored_curve(encoded):
    clip, data, _ = encoded
    c = ct.unpack(data)
    kf = c.key_frames
    x = np.arange(clip.frames, dtype=float)
    keyed_t = ~np.asarray(c.trans_const, dtype=bool)
    dec = decode_contents(c)
    o = smooth.dequantize_rate_offsets(c.trate[:, keyed_t], c.trate_quantum)
    ref = SV.smooth_vectors(kf.astype(float), c.translations[:, keyed_t], x, o)
    np.testing.assert_allclose(dec.translations[:, keyed_t], ref, atol=1e-12, rtol=0)
    np.testing.assert_array_equal(dec.translations[kf], c.translations)       # through the keys
    lin = sample_vectors(kf, c.translations, x)
    assert np.abs(dec.translations - lin).max() > 1e-4                         # not linear
    # and closer to the source than linear on the in-between frames
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    e_s = np.abs(dec.translations[inb, 0] - clip.translations[inb, 0]).mean()
    e_l = np.abs(lin[inb, 0] - clip.translations[inb, 0]).mean()
    assert e_s < 0.5 * e_l
    # an interp="geodesic" override gives linear translations
    geo = decode_contents(c, interp="geodesic")
    np.testing.assert_allclose(geo.translations, lin, atol=1e-12, rtol=0)
    # non-source rates: the same curve at other times
    d2 = decode_contents(c, fps=47.0)
    x2 = np.minimum(np.arange(d2.frames) * 30.0 / 47.0, clip.frames - 1)
    ref2 = SV.smooth_vectors(kf.astype(float), c.translations[:, keyed_t], x2, o)
    np.testing.assert_allclose(d2.translations[:, keyed_t], ref2, atol=1e-12, rtol=0)


def test_trat_codes_are_the_quantized_fit(encoded):
    clip, data, _ = encoded
    c = ct.unpack(data)
    kf = c.key_frames
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    keyed_t = ~np.asarray(c.trans_const, dtype=bool)
    o = SV.fit_vector_offsets(kf.astype(float), c.translations[:, keyed_t], inb.astype(float),
                                  clip.translations[inb][:, keyed_t])
    back = smooth.dequantize_rate_offsets(c.trate[:, keyed_t], c.trate_quantum)
    assert np.max(np.abs(back - o)) <= c.trate_quantum / 2 * (1 + 1e-9)
    assert np.abs(o).max() > 10 * c.trate_quantum                 # a real fit, not zeros


def test_trat_layout_with_several_tracks(tmp_path):
    """Non-contiguous translation-keyed joints (and no rotation animation): each joint's
    stored codes are its own quantized fit, and the CLI decode writes that curve."""
    clip = _clip(F=41, J=5, const=(0, 1, 2, 3, 4))
    tr = clip.translations.copy()
    t = np.arange(41) / 30.0
    tr[:, 3, 0] += 0.4 * np.sin(5 * t)
    tr[:, 3, 2] += 0.2 * t * t
    tr[:, 1, 1] += 0.3 * np.cos(4 * t)
    clip = clip.copy_with(translations=tr)
    data, _ = codec.encode_clip(clip, step=4)
    c = ct.unpack(data)
    keyed_t = ~np.asarray(c.trans_const, dtype=bool)
    np.testing.assert_array_equal(np.nonzero(keyed_t)[0], [0, 1, 3])
    assert c.version == (1, 2) and c.trate is not None and c.vrate is None
    kf = c.key_frames
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    for j in (0, 1, 3):
        o = SV.fit_vector_offsets(kf.astype(float), c.translations[:, j:j + 1], inb.astype(float),
                                      clip.translations[inb][:, j:j + 1])[:, 0]
        back = c.trate[:, j] * c.trate_quantum
        assert np.max(np.abs(back - o)) <= c.trate_quantum / 2 * (1 + 1e-9), j
        assert np.abs(c.trate[:, j]).max() > 0
    f = tmp_path / "t.geoanim"
    f.write_bytes(data)
    bvh = tmp_path / "t.bvh"
    run_cli("decode", f, "-o", bvh, check=True)
    back = formats.read_clip(str(bvh))
    dec = decode_bytes(data)
    assert np.abs(back.translations[:, 0] - dec.translations[:, 0]).max() < 1e-4   # BVH text
    assert np.abs(dec.translations - sample_vectors(kf, c.translations,
                                                    np.arange(41.0))).max() > 1e-3


def test_pack_refuses_bad_translation_offsets(encoded):
    _, data, _ = encoded
    for label in ("quantum 0", "quantum nan", "quantum -1", "shape", "fraction", "nan", "big"):
        c = ct.unpack(data)
        v = c.trate.astype(np.float64)
        if label.startswith("quantum"):
            c.trate_quantum = {"quantum 0": 0.0, "quantum nan": math.nan, "quantum -1": -1.0}[label]
        elif label == "shape":
            c.trate = np.zeros((2, c.joints, 3), np.int64)
        else:
            v[0, 0, 0] = {"fraction": 0.5, "nan": math.nan, "big": 2.0 ** 40}[label]
            c.trate = v
        with pytest.raises(GeoanimError):
            ct.pack(c)


def test_smooth_file_without_trat_has_linear_translations(encoded):
    """docs/format.md: a smooth file without TRAT (as 1.0 / 1.1 writers made) decodes its
    translations linearly."""
    _, data, _ = encoded
    c = ct.unpack(data)
    c.trate = None
    c2 = ct.unpack(ct.pack(c))
    assert c2.trate is None and "TRAT" not in ct.read_sections(ct.peek(ct.pack(c))[2])
    dec = decode_contents(c2)
    lin = sample_vectors(c2.key_frames, c2.translations, np.arange(c2.frames, dtype=float))
    np.testing.assert_allclose(dec.translations, lin, atol=1e-12, rtol=0)


def test_smooth_encoding_is_deterministic(encoded):
    clip, data, _ = encoded
    again, _ = codec.encode_clip(clip, step=4)
    assert again == data


def test_constant_translations_write_no_trat():
    clip = _clip(move_root=False)
    data, _ = codec.encode_clip(clip, step=4)
    c = ct.unpack(data)
    assert c.interp == "smooth"
    assert np.all(c.trans_const)
    assert c.trate is None
    assert "TRAT" not in ct.read_sections(ct.peek(data)[2])
    dec = decode_bytes(data)
    np.testing.assert_allclose(dec.translations, clip.translations, atol=1e-12)


# ---------------------------------------------------------------------------
# 4. malformed TRAT
# ---------------------------------------------------------------------------

def _trat_cases(data, geo_data, still_data):
    p = ct.peek(data)[2]
    trat = ct.read_sections(p)["TRAT"][1]
    width = trat[8]
    q = trat[:8]
    geo_p = ct.peek(geo_data)[2]
    still_p = ct.peek(still_data)[2]
    assert "TRAT" not in ct.read_sections(geo_p) and "TRAT" not in ct.read_sections(still_p)
    n_codes = (len(trat) - 9) // width
    return [
        ("width 3", with_sections(p, {"TRAT": trat[:8] + b"\x03" + trat[9:]}), "width"),
        ("width 3 matching", with_sections(p, {"TRAT": q + b"\x03" + bytes(3 * n_codes)}), "width"),
        ("width 0", with_sections(p, {"TRAT": q + b"\x00" + trat[9:]}), "width"),
        ("width 8 matching", with_sections(p, {"TRAT": q + b"\x08" + bytes(8 * n_codes)}), "width"),
        ("byte short", with_sections(p, {"TRAT": trat[:-1]}), "TRAT has"),
        ("byte long", with_sections(p, {"TRAT": trat + b"\x00"}), "TRAT has"),
        ("key short", with_sections(p, {"TRAT": trat[:-3 * width]}), "TRAT has"),
        ("head only", with_sections(p, {"TRAT": trat[:9]}), "TRAT has"),
        ("truncated head", with_sections(p, {"TRAT": trat[:4]}), "TRAT has"),
        ("quantum 0", with_sections(p, {"TRAT": struct.pack("<d", 0.0) + trat[8:]}), "quantum"),
        ("quantum nan", with_sections(p, {"TRAT": struct.pack("<d", math.nan) + trat[8:]}), "quantum"),
        ("quantum inf", with_sections(p, {"TRAT": struct.pack("<d", math.inf) + trat[8:]}), "quantum"),
        ("quantum -1", with_sections(p, {"TRAT": struct.pack("<d", -1.0) + trat[8:]}), "quantum"),
        ("TRAT in a geodesic file", with_sections(geo_p, add={"TRAT": trat}), "smooth mode"),
        ("TRAT without keyed translation",
         with_sections(still_p, add={"TRAT": q + b"\x01"}), "keyed translation"),
    ]


@pytest.fixture(scope="module")
def trat_cases(encoded):
    clip, data, _ = encoded
    geo, _ = codec.encode_clip(clip, step=4, interp="geodesic")
    still, _ = codec.encode_clip(_clip(move_root=False), step=4)
    return _trat_cases(data, geo, still)


def test_malformed_trat_is_refused(encoded, trat_cases):
    _, data, _ = encoded
    ok = ct.unpack(rebuild_container(ct.peek(data)[2]))                  # the rebuilt control reads
    np.testing.assert_array_equal(ok.trate, ct.unpack(data).trate)
    for label, payload, msg in trat_cases:
        for minor in (2, 0):
            with pytest.raises(FormatError, match=msg):
                ct.unpack(rebuild_container(payload, minor=minor))


# Every case is refused by ct.unpack with its own message (test_malformed_trat_is_refused).
# `geoanim info` and `geoanim decode` reach ct.unpack the same way for each of them and turn its
# FormatError into the same one-line refusal, so through the CLI one damaged TRAT body and one
# TRAT that the header does not allow run that path.
CLI_CASES = ["byte short", "TRAT in a geodesic file"]


@pytest.mark.parametrize("label", CLI_CASES)
def test_malformed_trat_cli(trat_cases, tmp_path, label):
    payload = {lab: pl for lab, pl, _ in trat_cases}[label]
    bad = tmp_path / "bad.geoanim"
    bad.write_bytes(rebuild_container(payload))
    assert_refused_by_cli(bad, tmp_path)


# ---------------------------------------------------------------------------
# 5. defaults
# ---------------------------------------------------------------------------

def _info_json(path):
    r = run_cli("info", path, "--json", check=True)
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def walk_smooth(tmp_path_factory):
    if not WALK.is_file():
        pytest.skip(f"{WALK} missing (run samples/make_samples.py)")
    d = tmp_path_factory.mktemp("walk")
    out = d / "x.geoanim"
    run_cli("encode", WALK, "-o", out, "--step", "4", check=True)
    return out


def test_cli_default_is_bounded(tmp_path):
    """No key flags: keys chosen for the default bound (piecewise geodesic)."""
    if not WALK.is_file():
        pytest.skip(f"{WALK} missing")
    out = tmp_path / "b.geoanim"
    p = run_cli("encode", WALK, "-o", out, "--json", check=True)
    rec = json.loads(p.stdout.decode())
    h = formats.read_clip(str(WALK)).skeleton.height()
    assert rec["max_error"] == pytest.approx(codec.DEFAULT_MAX_ERROR_REL * h)
    assert rec["error_max"] <= rec["max_error"] and rec["interp"] == "geodesic"
    assert _info_json(out)["interp"] == "geodesic"


def test_cli_step_4_is_smooth(walk_smooth):
    info = _info_json(walk_smooth)
    assert info["interp"] == "smooth"
    assert info["version"] == "1.2"                  # TRAT (walk's root moves)
    c = ct.unpack(walk_smooth.read_bytes())
    assert c.trate is not None


def test_cli_interp_geodesic_and_max_error(tmp_path):
    if not WALK.is_file():
        pytest.skip(f"{WALK} missing")
    g = tmp_path / "g.geoanim"
    run_cli("encode", WALK, "-o", g, "--interp", "geodesic", check=True)
    info = _info_json(g)
    assert info["interp"] == "geodesic" and info["version"] == "1.0"
    assert "key_rates" not in info
    # byte-identical to the library's geodesic encode
    data, _ = codec.encode_clip(formats.read_clip(str(WALK)), interp="geodesic")
    assert g.read_bytes() == data
    m = tmp_path / "m.geoanim"
    run_cli("encode", WALK, "-o", m, "--max-error", "2%", check=True)
    assert _info_json(m)["interp"] == "geodesic"
    bad = tmp_path / "bad.geoanim"
    r = run_cli("encode", WALK, "-o", bad, "--max-error", "2%", "--interp", "smooth")
    err = r.stderr.decode(errors="replace").strip().splitlines()
    assert r.returncode == 2
    assert len(err) == 1 and err[0].startswith("geoanim: error:"), err
    assert not bad.exists()


def test_encode_clip_default_interp():
    clip = _clip(F=25, J=3, const=())
    data, rep = codec.encode_clip(clip)
    assert rep["interp"] == "smooth" and ct.unpack(data).interp == "smooth"
    data, rep = codec.encode_clip(clip, max_error=0.05)
    assert rep["interp"] == "geodesic" and rep["version"] == "3.0" and data[8] == 3
    data, rep = codec.encode_clip(clip, max_error=0.05, version=1)
    assert rep["interp"] == "geodesic" and ct.unpack(data).interp == "geodesic"


# ---------------------------------------------------------------------------
# 6. chunking gives the same results
# ---------------------------------------------------------------------------

def test_eval_chunk_same_values(monkeypatch):
    clip = _clip(F=61)
    kf = ip.keyframe_indices(clip.frames, step=5)
    kt = kf.astype(float)
    kq = clip.rotations[kf]
    J = clip.joints
    b, g, s = np.array([1.0, 0.6, 1.0, 1.8]), np.array([1.0, 1.5, 1.0, 0.7]), np.array([0, 1, 0, 0])
    o = np.random.default_rng(0).normal(size=(len(kf), J, 3)) * 0.05
    x = np.linspace(0, clip.frames - 1, 173)
    full = smooth.smooth_interpolate(kt, kq, x, b, g, s, rule=2, rate_offsets=o)
    monkeypatch.setattr(smooth, "EVAL_CHUNK", 7)
    assert 7 // J < len(x)                                          # it does chunk
    part = smooth.smooth_interpolate(kt, kq, x, b, g, s, rule=2, rate_offsets=o)
    np.testing.assert_allclose(part, full, atol=1e-15, rtol=0)


def test_rate_chunk_same_fits(monkeypatch):
    clip = _clip(F=61)
    kf = ip.keyframe_indices(clip.frames, step=5)
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    kt, x = kf.astype(float), inb.astype(float)
    J = clip.joints
    b, g, s = np.array([1.0, 0.6, 1.0, 1.8]), np.array([1.0, 1.5, 1.0, 0.7]), np.array([0, 1, 0, 0])
    ro, good = smooth.fit_rate_offsets(kt, clip.rotations[kf], x, clip.rotations[inb], b, g, s)
    vo = SV.fit_vector_offsets(kt, clip.translations[kf], x, clip.translations[inb])
    monkeypatch.setattr(smooth, "RATE_CHUNK", 9)
    monkeypatch.setattr(SV, "RATE_CHUNK", 9)          # the translations' fit reads its own copy
    assert 9 // J < len(inb)
    ro2, good2 = smooth.fit_rate_offsets(kt, clip.rotations[kf], x, clip.rotations[inb], b, g, s)
    vo2 = SV.fit_vector_offsets(kt, clip.translations[kf], x, clip.translations[inb])
    np.testing.assert_array_equal(good2, good)
    np.testing.assert_allclose(ro2, ro, atol=1e-10, rtol=0)
    np.testing.assert_allclose(vo2, vo, atol=1e-10, rtol=0)
    assert np.abs(ro).max() > 1e-3 and np.abs(vo[:, 0]).max() > 1e-3


def test_choice_frames_small(monkeypatch):
    clip = _clip(F=81)
    kf = ip.keyframe_indices(clip.frames, step=4)
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    monkeypatch.setattr(bone_curves, "CHOICE_FRAMES", 16)
    assert len(inb) > 16
    J = clip.joints
    b, g, s = np.full(J, 1.4), np.full(J, 0.7), np.zeros(J, int)
    r = bone_curves.choose_bone_curves(clip, kf, clip.rotations[kf], b, g, s, quantum=ct.RATE_QUANTUM)
    assert set(np.unique(r["rule"])) <= {0, 1, 2}
    assert np.all(np.isin(r["scale"], bone_curves.SCALE_GRID))
    assert np.all(r["score"] <= r["score_reference"] * (1 + 1e-12))
    for j in range(J):
        m = (r["beta"][j], r["gamma"][j], r["side"][j])
        assert m in ((1.0, 1.0, 0), (b[j], g[j], s[j]))
    assert r["rate_offsets"].shape == (len(kf), J, 3)
    # the codec with it still decodes its chosen curve at every frame
    data, rep = codec.encode_clip(clip, step=4)
    c = ct.unpack(data)
    dec = decode_contents(c)
    x = np.arange(clip.frames, dtype=float)
    vs = np.ones(J) if c.vscale is None else c.vscale
    vr = np.zeros(J, int) if c.vrule is None else c.vrule
    ro = None if c.vrate is None else smooth.dequantize_rate_offsets(c.vrate, c.vrate_quantum)
    ref = smooth.smooth_interpolate(c.key_frames.astype(float), c.rotations, x, c.beta, c.gamma,
                                    c.side, scale=vs, rule=vr, rate_offsets=ro)
    keyed = ~c.rot_const
    assert np.max(qm.angle(dec.rotations[:, keyed], ref[:, keyed])) < 1e-12
    assert np.all(np.isfinite(dec.rotations))
    assert rep["decoded"]["q_rot_deg"] < rep["slerp"]["q_rot_deg"]


# ---------------------------------------------------------------------------
# 7. the encode report
# ---------------------------------------------------------------------------

def test_report_rows(encoded):
    clip, data, rep = encoded
    c = ct.unpack(data)
    kf = c.key_frames
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    dec = decode_bytes(data)
    own = codec.clip_errors(clip, dec, inb)
    for k, v in own.items():
        assert rep["decoded"][k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
    # the bi-invariant row, rebuilt independently: (1, 1, left), rule 2, offsets fitted on
    # the decoded keys against the source in-betweens, quantized with the VRAT quantum
    keyed = np.nonzero(~c.rot_const)[0]
    n = len(keyed)
    kt, x = kf.astype(float), inb.astype(float)
    o, _ = smooth.fit_rate_offsets(kt, c.rotations[:, keyed], x, clip.rotations[inb][:, keyed],
                                   np.ones(n), np.ones(n), np.zeros(n, int))
    o = smooth.dequantize_rate_offsets(smooth.quantize_rate_offsets(o, ct.RATE_QUANTUM),
                                       ct.RATE_QUANTUM)
    xa = np.arange(clip.frames, dtype=float)
    rot = np.array(dec.rotations)
    rot[:, keyed] = smooth.smooth_interpolate(kt, c.rotations[:, keyed], xa, np.ones(n), np.ones(n),
                                              np.zeros(n, int), rule=2, rate_offsets=o)
    bi = dec.copy_with(rotations=rot)
    ref = codec.clip_errors(clip, bi, inb)
    for k, v in ref.items():
        assert rep["smooth_bi_invariant"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    # the guarantee: the stored curve is no worse than the mode's own bi-invariant case
    # in the clip objective, and here below slerp in angle
    g, r = rep["decoded"], rep["smooth_bi_invariant"]
    assert g["q_rot_deg"] / r["q_rot_deg"] + g["q_loc_rel"] / r["q_loc_rel"] <= 2.0 * (1 + 1e-9)
    assert g["q_rot_deg"] < rep["slerp"]["q_rot_deg"]
    assert r["q_rot_deg"] < rep["slerp"]["q_rot_deg"]
    # the slerp row is slerp of the keys with linear translations
    sl = decode_contents(c, metric=(1.0, 1.0, 0), interp="geodesic")
    assert rep["slerp"]["q_rot_deg"] == pytest.approx(codec.clip_errors(clip, sl, inb)["q_rot_deg"],
                                                      rel=1e-12)


# ---------------------------------------------------------------------------
# 8. eval
# ---------------------------------------------------------------------------

def test_eval_smooth_rows(tmp_path):
    assert "smooth:1,1,left" in evaluate.default_methods()
    assert "smooth" in evaluate.default_methods()
    clip = _clip(F=41)
    ev = evaluate.evaluate_clip(clip, methods=["slerp", "smooth:1,1,left", "smooth"], steps=(4,))
    rows = {r["method"]: r for r in ev["results"]}
    assert rows["smooth:1,1,left"]["values_per_key"] == 6
    assert rows["smooth:1,1,left"]["q_rot_deg"] < rows["slerp"]["q_rot_deg"]
    # the fixed row is smooth_fit.fixed_rows: rule 2 with the rates fitted to the clip
    kf = ip.keyframe_indices(clip.frames, step=4)
    J = clip.joints
    rot, good = smooth_fit.fixed_rows(clip, kf, np.ones(J), np.ones(J), np.zeros(J, int))
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    anim = np.asarray(clip.animated_rotation, dtype=bool)
    e = np.degrees(qm.angle(rot[inb][:, anim], clip.rotations[inb][:, anim])).mean()
    assert rows["smooth:1,1,left"]["q_rot_deg"] == pytest.approx(e, rel=1e-6)
    src = tmp_path / "syn.bvh"
    src.write_bytes(formats.write_clip(clip, "bvh"))
    r = run_cli("eval", src, "--step", "4", check=True)
    out = r.stdout.decode()
    lines = out.splitlines()
    assert any(ln.startswith("note:") for ln in lines), out
    names = [ln.split()[2] for ln in lines if ln.startswith("step ")]     # keys, step, method
    assert "smooth" in names and "smooth:1,1,left" in names, out


# ---------------------------------------------------------------------------
# 9. info
# ---------------------------------------------------------------------------

def test_info_key_velocities(encoded, tmp_path):
    clip, data, _ = encoded
    f = tmp_path / "s.geoanim"
    f.write_bytes(data)
    r = run_cli("info", f, check=True)
    kv = [ln for ln in r.stdout.decode().splitlines() if "key velocities:" in ln]
    assert len(kv) == 1, r.stdout
    c = ct.unpack(data)
    keyed = int(np.count_nonzero(~c.rot_const))
    info = _info_json(f)
    kr = info["key_rates"]
    assert set(kr) == {"spline", "bessel", "fitted"}
    assert sum(kr.values()) == keyed
    rules = np.zeros(clip.joints, int) if c.vrule is None else c.vrule
    assert kr["fitted"] == int(np.count_nonzero((rules == 2) & ~c.rot_const))
    for name, cnt in kr.items():
        if cnt:
            assert f"{name} {cnt}" in kv[0]
    assert kv[0].rstrip().endswith("(keyed bones)")


def test_huge_translation_range_clamps_the_quantum():
    """A clip whose root travels millions of file units (within the 1e12 coordinate range) is
    encoded by default: the TRAT step is clamped to the largest a reader accepts, and the decoded
    translations follow the stored curve."""
    base = _clip()
    tr = base.translations.copy()
    tr[:, 0] *= 5e6                                   # root range ~ several million units
    clip = base.copy_with(translations=tr)
    data, _ = codec.encode_clip(clip, step=4)
    c = ct.unpack(data)
    assert c.trate is not None and c.trate_quantum == ct.TRAT_QUANTUM_MAX
    dec = decode_bytes(data)
    kf = c.key_frames
    tk = np.nonzero(~np.asarray(c.trans_const))[0]
    x = np.arange(clip.frames, dtype=float)
    want = SV.smooth_vectors(kf.astype(float), c.translations[:, tk], x,
                                 smooth.dequantize_rate_offsets(c.trate[:, tk], c.trate_quantum))
    np.testing.assert_allclose(dec.translations[:, tk], want, rtol=1e-12, atol=0)


def test_constant_joints_store_rule_zero():
    """Joints the decoder holds constant have no curve: they are stored with rule 0, so a clip
    without any moving rotation is written without VRUL/VRAT."""
    clip = _clip()
    J = clip.joints
    still = clip.copy_with(rotations=np.broadcast_to(clip.rotations[:1], clip.rotations.shape).copy())
    c = ct.unpack(codec.encode_clip(still, step=4)[0])
    assert c.vrule is None and c.vrate is None
    c = ct.unpack(codec.encode_clip(clip, step=4)[0])
    rules = np.zeros(J, dtype=np.int64) if c.vrule is None else c.vrule
    assert np.all(rules[np.asarray(c.rot_const, dtype=bool)] == 0)


@pytest.mark.parametrize("kw,spacing", [({"step": 8}, 8.0), ({"step": 2}, 2.0), ({"rate": 0.1}, None)])
def test_rate_steps_grow_with_the_key_spacing(kw, spacing):
    clip = _clip(F=81)
    data, _ = codec.encode_clip(clip, **kw)
    c = ct.unpack(data)
    kf = c.key_frames
    s = (kf[-1] - kf[0]) / (len(kf) - 1)
    if spacing is not None:
        assert s == spacing
    keyed_t = ~np.asarray(c.trans_const, dtype=bool)
    assert c.vrate is not None and c.trate is not None
    np.testing.assert_allclose(c.vrate_quantum, ct.RATE_QUANTUM * s / 4, rtol=1e-15)
    np.testing.assert_allclose(c.trate_quantum, quantize.TRANSLATION_RATE_QUANTUM * s / 4
                               * quantize.translation_scale(clip, c.translations, keyed_t), rtol=1e-15)
    assert (c.vrate_quantum, c.trate_quantum) == quantize.rate_quanta(kf, clip, c.translations, keyed_t)
    # the decoder uses the stored steps: its error is the encoder's report
    dec = decode_contents(c)
    o = smooth.dequantize_rate_offsets(c.trate[:, keyed_t], c.trate_quantum)
    ref = SV.smooth_vectors(kf.astype(float), c.translations[:, keyed_t],
                                np.arange(clip.frames, dtype=float), o)
    np.testing.assert_allclose(dec.translations[:, keyed_t], ref, atol=1e-12, rtol=0)


def test_rate_step_is_clamped_to_what_readers_accept():
    clip = _clip(F=1201)
    kf = np.array([0, 600, 1200])
    keyed = np.ones(clip.joints, dtype=bool)
    q_r, q_t = quantize.rate_quanta(kf, clip, clip.translations[kf], keyed)
    assert q_r == 1.0                                       # 2^-7 * 600 / 4 > 1 rad
    assert 0 < q_t <= ct.TRAT_QUANTUM_MAX
    data, _ = codec.encode_clip(clip, step=600)
    c = ct.unpack(data)
    assert c.vrate_quantum == 1.0 and ct.unpack(ct.pack(c)).vrate_quantum == 1.0
    assert quantize.rate_quanta(np.array([0]), clip, clip.translations[:1], keyed)[0] == ct.RATE_QUANTUM
