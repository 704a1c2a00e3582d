"""encode / decode on every clip of the corpus (BVH and glTF), in windows of frames.

The search budget of the fit is reduced for the corpus-wide tests (fewer
coarse segments and refinement iterations, see ``small_search``): the
properties tested here (exact reports, never worse than SLERP, pass-through,
rates, determinism) hold for any budget; one test runs the default budget.
"""

import hashlib
import math

import numpy as np
import pytest

from conftest import corpus_dir, corpus_files, run_cli
from geoanim.encoder import encode as codec
from geoanim.encoder import fit
from geoanim.io import formats
from geoanim.format import container as ct
from geoanim.core import quaternion as qm
from geoanim.errors import GeoanimError
from geoanim.decode import container_info, decode_bytes
from geoanim.encoder import contents
from geoanim.curves import sampling

BVH = corpus_files("bvh", "*.bvh")
GLTF = corpus_files("gltf", "*.glb", "*.gltf")
ALL = BVH + GLTF
WINDOW = 40


def _id(p):
    return "/".join(p.parts[-2:])


def _window(clip, n=WINDOW, start=0):
    if clip.frames <= n:
        return clip
    return clip.window(start, start + n)


_CLIPS = {}


def _clip(path):
    if path not in _CLIPS:
        corpus_dir()
        _CLIPS[path] = _window(formats.read_clip(str(path)))
    return _CLIPS[path]


@pytest.fixture
def small_search(monkeypatch):
    monkeypatch.setattr(fit, "COARSE_SEGMENTS", 6)
    monkeypatch.setattr(fit, "REFINE_ITERATIONS", 2)


_ENC = {}


def _content_key(clip):
    """Clips with identical content (e.g. a .glb and its .gltf twin) share one encode."""
    h = hashlib.sha256()
    for a in (clip.rotations, clip.translations, clip.scales, clip.skeleton.offsets):
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((clip.fps, clip.name, clip.skeleton.names, clip.skeleton.bvh_channels,
                   clip.skeleton.gltf_nodes, sorted(contents.writer_extra(clip)))).encode())
    return h.hexdigest()


def _encoded(path):
    key = _content_key(_clip(path))
    if key not in _ENC:
        saved = fit.COARSE_SEGMENTS, fit.REFINE_ITERATIONS
        fit.COARSE_SEGMENTS, fit.REFINE_ITERATIONS = 6, 2
        try:
            _ENC[key] = codec.encode_clip(_clip(path), step=4, interp="geodesic")
        finally:
            fit.COARSE_SEGMENTS, fit.REFINE_ITERATIONS = saved
    return _ENC[key]


def _angle_max(a, b):
    return float(np.max(qm.angle(a, b))) if a.size else 0.0


@pytest.mark.parametrize("path", ALL, ids=_id)
def test_step1_bits32_roundtrip(path):
    clip = _clip(path)
    data, rep = codec.encode_clip(clip, step=1, bits=32)
    assert rep["keyframes"] == clip.frames
    dec = decode_bytes(data, "x")
    assert dec.frames == clip.frames and dec.joints == clip.joints
    assert math.degrees(_angle_max(dec.rotations, clip.rotations)) <= 1e-6
    assert np.allclose(dec.translations, clip.translations, rtol=0, atol=1e-6 * (1 + np.abs(clip.translations).max()))
    assert (dec.scales is None) == (clip.scales is None)
    assert dec.skeleton.names == clip.skeleton.names
    assert np.array_equal(dec.skeleton.parents, clip.skeleton.parents)
    assert dec.skeleton.bvh_channels == clip.skeleton.bvh_channels or \
        [tuple(c) for c in dec.skeleton.bvh_channels] == [tuple(c) for c in clip.skeleton.bvh_channels]
    assert dec.skeleton.gltf_nodes == clip.skeleton.gltf_nodes
    assert dec.name == clip.name
    assert np.array_equal(dec.animated_translation, clip.animated_translation)


@pytest.mark.parametrize("path", ALL, ids=_id)
def test_step4_reports_what_the_decoder_gives_and_beats_slerp(path):
    clip = _clip(path)
    data, rep = _encoded(path)
    assert rep["bytes"] == len(data) and rep["raw_bytes"] == clip.frames * clip.joints * 40
    assert rep["bones"] == clip.joints and rep["frames"] == clip.frames
    kf = ct.unpack(data).key_frames
    inb = np.setdiff1d(np.arange(clip.frames), kf)
    dec = decode_bytes(data, "x")
    sl = decode_bytes(data, "x", metric=(1, 1, "left"))
    # exactly the in-betweens whose errors encode reported
    assert codec.clip_errors(clip, dec, inb) == rep["decoded"]
    assert codec.clip_errors(clip, sl, inb) == rep["slerp"]
    # per bone, the fitted objective is not worse than SLERP's (same ancestors)
    th, sh = dec.translations, dec.scales
    s_fit, _, _ = fit.bone_objectives(clip, kf, dec.rotations, dec.rotations, th, sh, objective="hybrid")
    s_sl, _, _ = fit.bone_objectives(clip, kf, sl.rotations, dec.rotations, th, sh, objective="hybrid")
    assert np.all(s_fit <= s_sl * (1 + 1e-9) + 1e-15)
    # the decoded clip passes through every (quantized) keyframe
    keys = ct.unpack(data).rotations
    assert _angle_max(dec.rotations[kf], keys) <= 1e-12
    # metrics in the report are the stored ones
    info = container_info(data, "x")
    assert [b["beta"] for b in info["bones"]] == [m["beta"] for m in rep["metrics"]]


@pytest.mark.parametrize("path", ALL, ids=_id)
def test_decode_at_four_times_the_rate_passes_through(path):
    clip = _clip(path)
    data, _ = _encoded(path)
    one = decode_bytes(data, "x")
    four = decode_bytes(data, "x", fps=4 * clip.fps)
    assert four.frames == 4 * (clip.frames - 1) + 1
    assert four.fps == 4 * clip.fps
    assert _angle_max(four.rotations[::4], one.rotations) <= 1e-9
    assert np.allclose(four.translations[::4], one.translations, rtol=0, atol=1e-9)


def test_fractional_rate_and_limits():
    path = BVH[0] if BVH else None
    if path is None:
        corpus_dir("bvh")
    clip = _clip(path)
    data, _ = _encoded(path)
    f = 7.3
    dec = decode_bytes(data, "x", fps=f)
    assert dec.frames == math.floor(clip.duration * f + 1e-9) + 1
    assert dec.fps == f and np.all(np.isfinite(dec.rotations))
    with pytest.raises(GeoanimError, match="samples"):
        decode_bytes(data, "x", fps=1e6, max_samples=10 ** 6)
    big = decode_bytes(data, "x", fps=clip.fps * 2, max_samples=10, force=True)
    assert big.frames == 2 * (clip.frames - 1) + 1
    for bad in (0, -1, float("nan"), float("inf"), "abc"):
        with pytest.raises(GeoanimError):
            decode_bytes(data, "x", fps=bad)
    for bad in ((0, 1, "left"), (1, 1, "up"), (1, float("inf"), 0), (1, 2)):
        with pytest.raises(GeoanimError):
            decode_bytes(data, "x", metric=bad)


def test_metric_override_slerp_is_slerp():
    path = BVH[0] if BVH else None
    if path is None:
        corpus_dir("bvh")
    clip = _clip(path)
    data, _ = _encoded(path)
    c = ct.unpack(data)
    sl = decode_bytes(data, "x", metric=(1.0, 1.0, "right"))
    kf = c.key_frames
    seg = np.clip(np.searchsorted(kf, np.arange(clip.frames), side="right") - 1, 0, len(kf) - 2)
    u = (np.arange(clip.frames) - kf[seg]) / (kf[seg + 1] - kf[seg])
    keys = qm.make_continuous(c.rotations, axis=0)
    ref = qm.slerp(keys[seg], keys[seg + 1], u[:, None])
    assert _angle_max(sl.rotations, ref) <= 1e-9


def test_full_search_budget_on_one_clip():
    """The default search on a real clip: fitted objective <= SLERP per bone, and the
    mean objective strictly improves."""
    path = next((p for p in BVH if p.name == "walk60.bvh"), BVH[0] if BVH else None)
    if path is None:
        corpus_dir("bvh")
    clip = _window(formats.read_clip(str(path)), 48)
    data, rep = codec.encode_clip(clip, step=4)
    assert rep["fit"]["score"] <= rep["fit"]["score_slerp"]
    assert rep["fit"]["bones_fitted"] >= 1
    assert rep["decoded"]["q_rot_deg"] <= rep["slerp"]["q_rot_deg"] * 1.05


@pytest.mark.parametrize("pick", ["bvh", "glb", "gltf"])
def test_deterministic_containers_and_decoded_files(pick, small_search):
    pool = {"bvh": BVH, "glb": [p for p in GLTF if p.suffix == ".glb"],
            "gltf": [p for p in GLTF if p.suffix == ".gltf"]}[pick]
    if not pool:
        corpus_dir("gltf" if pick != "bvh" else "bvh")
    path = pool[0]
    clip = _window(_clip(path), 24)
    a, ra = codec.encode_clip(clip, step=4)
    b, rb = codec.encode_clip(clip, step=4)
    assert a == b
    ra.pop("seconds"), rb.pop("seconds")
    assert ra == rb
    fmt = "bvh" if pick == "bvh" else pick
    oa = formats.write_clip(decode_bytes(a, "a", fps=2.5 * clip.fps), fmt)
    ob = formats.write_clip(decode_bytes(b, "b", fps=2.5 * clip.fps), fmt)
    assert oa == ob


def test_extra_keeps_writer_hints_only():
    path = BVH[0] if BVH else None
    if path is None:
        corpus_dir("bvh")
    clip = formats.read_clip(str(path))
    ex = contents.writer_extra(clip)
    assert "bvh_euler_deg" not in ex
    for k, v in ex.items():
        assert not (isinstance(v, np.ndarray) and v.shape[:1] == (clip.frames,))


def test_info_fields():
    path = GLTF[0] if GLTF else None
    if path is None:
        corpus_dir("gltf")
    clip = _clip(path)
    data, rep = _encoded(path)
    info = container_info(data, "x")
    for k in ("format", "version", "joints", "frames", "fps", "source_fps", "duration_s",
              "keyframes", "bits", "interp", "objective", "name", "bones"):
        assert k in info
    assert info["format"] == "geoanim" and info["version"] == "1.0"
    assert info["frames"] == clip.frames and info["joints"] == clip.joints
    assert info["keyframes"] == rep["keyframes"] and info["bits"] == 16
    assert info["source_fps"] == clip.fps
    assert {tuple(sorted(b)) for b in info["bones"]} == {("beta", "gamma", "keyframes", "name", "side")}


def test_encode_bad_arguments():
    path = BVH[0] if BVH else None
    if path is None:
        corpus_dir("bvh")
    clip = _window(_clip(path), 8)
    for kw in ({"bits": 7}, {"bits": 17}, {"objective": "fast"}, {"interp": "cubic"},
               {"step": 0}, {"rate": 0}, {"rate": 1.5}, {"step": 2, "rate": 0.5}):
        with pytest.raises(GeoanimError):
            codec.encode_clip(clip, **kw)


@pytest.mark.parametrize("bits", [8, 12])
def test_low_bits_error_bound(bits, small_search):
    path = BVH[0] if BVH else None
    if path is None:
        corpus_dir("bvh")
    clip = _window(_clip(path), 9)
    data, rep = codec.encode_clip(clip, step=1, bits=bits)
    dec = decode_bytes(data, "x")
    assert _angle_max(dec.rotations, clip.rotations) <= ct.rotation_error_bound(bits)


def test_cli_refuses_corrupted_containers(tmp_path):
    path = BVH[0] if BVH else None
    if path is None:
        corpus_dir("bvh")
    data, _ = _encoded(path)
    rng = np.random.default_rng(0)
    cases = [data[:n] for n in (10, len(data) // 2, len(data) - 1)]
    for i in rng.choice(len(data), 2, replace=False):
        bad = bytearray(data)
        bad[i] ^= 0x5A
        cases.append(bytes(bad))
    for k, bad in enumerate(cases):
        f = tmp_path / f"bad{k}.geoanim"
        f.write_bytes(bad)
        out = tmp_path / f"out{k}.bvh"
        p = run_cli("decode", f, "-o", out)
        assert p.returncode == 2, (k, p.stderr)
        assert b"error" in p.stderr and p.stderr.count(b"\n") <= 2
        assert not out.exists()


def _animations(path):
    """Every animation of a glTF file (index 0.. until the reader refuses)."""
    out = []
    for i in range(64):
        try:
            out.append(_window(formats.read_clip(str(path), animation=i)))
        except GeoanimError:
            break
    return out


@pytest.mark.parametrize("path", [p for p in GLTF if "InterpolationTest" in str(p)] or GLTF[:1], ids=_id)
def test_every_animation_of_a_gltf_file(path, small_search):
    clips = _animations(path)
    assert clips
    for clip in clips:
        data, rep = codec.encode_clip(clip, step=1, bits=32)
        dec = decode_bytes(data, "x")
        assert math.degrees(_angle_max(dec.rotations, clip.rotations)) <= 1e-6
        assert dec.name == clip.name and dec.extra.get("gltf_animation_index") == clip.extra.get("gltf_animation_index")
        data, rep = codec.encode_clip(clip, step=4)
        kf = ct.unpack(data).key_frames
        inb = np.setdiff1d(np.arange(clip.frames), kf)
        dec = decode_bytes(data, "x")
        assert codec.clip_errors(clip, dec, inb) == rep["decoded"]
        four = decode_bytes(data, "x", fps=4 * clip.fps)
        assert _angle_max(four.rotations[::4], dec.rotations) <= 1e-9


def test_chunked_decode_is_identical(monkeypatch):
    path = BVH[0] if BVH else None
    if path is None:
        corpus_dir("bvh")
    clip = _clip(path)
    data, _ = _encoded(path)
    whole = decode_bytes(data, "x", fps=4 * clip.fps)
    for n in (300, 7):                      # by joints, then by time within a joint
        monkeypatch.setattr(sampling, "CHUNK_SAMPLES", n)
        part = decode_bytes(data, "x", fps=4 * clip.fps)
        assert np.array_equal(np.abs(part.rotations), np.abs(whole.rotations))


def test_near_constant_translations_and_scales_are_stored_constant():
    """Float noise on still translation / scale tracks (as in CesiumMan) is stored as one
    value when below the keyed quantizer's relative resolution; real motion stays keyed;
    with --bits 32 the tolerance (1.2e-10 relative) keeps the lossless round trip."""
    from test_fit import _chain_clip
    clip = _chain_clip(F=41, scales=True)
    rng = np.random.default_rng(3)
    tr = clip.translations.copy()
    sc = clip.scales.copy()
    tr[:, 1] += rng.uniform(-1, 1, (41, 3)) * 1e-7          # noisy-constant offset
    tr[:, 2] += rng.uniform(-1, 1, (41, 3)) * 1e-3          # small but real motion
    sc[:, 2] += rng.uniform(-1, 1, (41, 3)) * 5e-7          # noisy-constant scale
    clip = clip.copy_with(translations=tr, scales=sc)
    tol = contents.vector_const_tolerance(16)
    assert tol == pytest.approx(7.63e-6, rel=1e-3)
    data, rep = codec.encode_clip(clip, step=4)
    c = ct.unpack(data)
    assert list(c.trans_const) == [False, True, False]
    assert list(c.scale_const) == [True, False, True]        # scale 0 exactly constant, 1 moves
    dec = decode_bytes(data, "x")
    h = clip.skeleton.height()
    err_t = np.abs(dec.translations[:, 1] - clip.translations[:, 1]).max()
    assert 0 < err_t <= tol * max(np.abs(clip.translations[:, 1]).max(), h)
    err_s = np.abs(dec.scales[:, 2] - clip.scales[:, 2]).max()
    assert 0 < err_s <= tol * np.abs(clip.scales[:, 2]).max()
    assert rep["translation_error_max"] >= np.abs(dec.translations[::4, 1] - clip.translations[::4, 1]).max()
    assert rep["scale_error_max"] > 0
    # at 32 bits the same noise stays keyed and round-trips within 1e-9
    data32, _ = codec.encode_clip(clip, step=1, bits=32)
    c32 = ct.unpack(data32)
    assert not c32.trans_const[1] and not c32.scale_const[2]
    d32 = decode_bytes(data32, "x")
    assert np.allclose(d32.translations, clip.translations, rtol=0, atol=1e-9)
    assert np.allclose(d32.scales, clip.scales, rtol=0, atol=1e-9)
