"""Issue 9: error-bounded encoding (``geoanim encode --max-error E``, geoanim.encoder.keyselect).

The guarantee is checked independently of the encoder: the container is decoded with
``decode_bytes`` at the source rate and measured with ``metrics.compare_clips`` over
every frame.  Long corpus clips are cut to windows of WINDOW frames (speed).
"""

import json

import numpy as np
import pytest

from conftest import SAMPLES, corpus_dir, corpus_files, run_cli
from geoanim.encoder import encode as codec
from geoanim.encoder import keyselect as ks
from geoanim.encoder import key_problem as kp
from geoanim.format import container as ct
from geoanim.format import v3
from geoanim.core import quaternion as qm
from geoanim.clip import Clip
from geoanim.errors import GeoanimError
from geoanim.metrics import compare_clips
from geoanim.io.formats import read_clip, write_clip
from geoanim.decode import container_info, decode_bytes
from geoanim import metrics

WINDOW = 100
CLIPS = (corpus_files("bvh", "*.bvh") + corpus_files("gltf", "*.glb")
         + [p for p in corpus_files("gltf", "*.gltf") if "SimpleSkin" in str(p)][:1])


def window(clip, n=WINDOW):
    """Frames [m, m + n) around the middle of a long clip (the clip itself if short)."""
    if clip.frames <= n:
        return clip
    a = (clip.frames - n) // 2
    return clip.window(a, a + n)


def measured(clip, data, metric, shell=None):
    dec = decode_bytes(data, "<test>", fps=clip.fps)
    assert dec.frames == clip.frames
    if metric == "vv":        # the transform error: joint origin and three shell points
        return metrics.clip_transform_error(clip, dec, shell)["error_max"]
    return compare_clips(clip, dec, shell=shell)[metrics.REPORT_KEY[metric]]


@pytest.mark.parametrize("path", CLIPS, ids=lambda p: p.name)
def test_corpus_bound_holds(path):
    """At 2 % (full encoder, metric fit included) and 0.5 % of the skeleton height (same
    selection, verification and packing with the metrics fitted at 2 %, to keep the test fast)."""
    corpus_dir()
    clip = window(read_clip(str(path)))
    h = clip.skeleton.height()
    metrics = None
    for pct in (2.0, 0.5):
        E = pct / 100.0 * h
        if metrics is None:
            data, rep = codec.encode_clip(clip, max_error=f"{pct}%", version=1)
            m = rep["metrics"]
            metrics = (np.array([x["beta"] for x in m]), np.array([x["gamma"] for x in m]),
                       np.array([0 if x["side"] == "left" else 1 for x in m]))
        else:
            data, rep = ks.encode_bounded(clip, f"{pct}%", metrics=metrics)
        got = measured(clip, data, "vv")
        assert got <= E, f"{path.name} at {pct}%: vv_max {got} > {E}"
        me = rep["bounded"]
        assert me["bound"] == pytest.approx(E) and me["within_bound"]
        assert me["achieved"] == pytest.approx(got, rel=1e-9, abs=1e-12)
        c = ct.unpack(data)
        assert rep["keyframes"] == c.keyframes == me["keyframes"]
        assert rep["bytes"] == len(data)
        # the chosen key set is the smallest file among the candidates (SLERP among them)
        chosen = [x for x in me["candidates"] if x["metrics_from"] == me["metrics_from"]][0]
        def smallest(x):
            return min(x["bytes"], x["bytes_per_bone"] or x["bytes"])
        assert smallest(chosen) == min(smallest(x) for x in me["candidates"])
        assert me["candidates"][0]["metrics_from"] == "slerp"
        if me["verify_rounds"] == 0:
            assert me["bytes_per_clip"] == chosen["bytes"] and me["keyframes"] == chosen["keyframes"]
        # per-bone key times (KMSK) only when the verified per-bone container is smaller
        assert c.version == ((1, 1) if me["key_times"] == "per-bone" else (1, 0))
        assert (c.key_mask is not None) == (me["key_times"] == "per-bone")
        if me["key_times"] == "per-bone":
            assert len(data) < me["bytes_per_clip"]
            assert me["key_tracks"]["per-bone"] == int(c.key_mask[:, ~c.rot_const].sum()) \
                < me["key_tracks"]["per-clip"]
        else:
            assert len(data) == me["bytes_per_clip"]


def test_rot_and_pos_metrics():
    corpus_dir()
    clip = window(read_clip(str(corpus_dir("bvh") / "games-105" / "walk60.bvh")), 120)
    data, rep = codec.encode_clip(clip, max_error=0.5, error_metric="rot")
    assert measured(clip, data, "rot") <= 0.5
    assert rep["bounded"]["units"] == "degrees"
    k_rot = rep["keyframes"]
    data2, rep2 = codec.encode_clip(clip, max_error=2.0, error_metric="rot")
    assert measured(clip, data2, "rot") <= 2.0
    assert rep2["keyframes"] <= k_rot          # a looser bound never needs more keys here
    E = 0.005 * clip.skeleton.height()
    data3, rep3 = codec.encode_clip(clip, max_error="0.5%", error_metric="pos")
    assert measured(clip, data3, "pos") <= E
    assert 2 <= rep3["keyframes"] < clip.frames


def test_shell_changes_the_vv_metric():
    clip = window(read_clip(str(SAMPLES / "walk.bvh")), 120)
    h = clip.skeleton.height()
    E = 0.01 * h
    data, rep = codec.encode_clip(clip, max_error=E, shell="10%")
    assert rep["bounded"]["shell"] == pytest.approx(0.1 * h)
    assert measured(clip, data, "vv", shell=0.1 * h) <= E


# (corpus clip, window, bound in % of the height): the metric-aware selection is compared with
# the SLERP selection on each; at least one must need fewer keys (measured, docs/max-error.md)
METRIC_CASES = [("games-105/run_forward.bvh", 45, 2.0), ("games-105/run_forward.bvh", 45, 0.5),
                ("games-105/walk60.bvh", 150, 2.0), ("pymo/AV_8Walk_Meredith_HVHA_Rep1.bvh", 150, 0.5)]


def test_metric_aware_selection_never_needs_more_keys_than_slerp():
    """select_metric_aware (metrics chosen per bone for the maximum error, with the keys) vs
    select_keys with SLERP, same target: never more keys, its own segments within the target
    under the metrics it returns, and strictly fewer keys on at least one corpus window."""
    corpus_dir()
    fewer = []
    for rel, n, pct in METRIC_CASES:
        clip = window(read_clip(str(corpus_dir("bvh") / rel)), n)
        prob = ks.Problem(clip, "vv", None, 16)
        E = pct / 100 * clip.skeleton.height()
        target = prob.target(E)
        assert 0.5 * E <= target < E
        k_s, _ = ks.select_keys(prob, target)
        k_m, (b, g, s), info = ks.select_metric_aware(prob, target, k_s)
        assert len(k_m) <= len(k_s), (rel, pct, len(k_m), len(k_s))
        assert k_m[0] == 0 and k_m[-1] == clip.frames - 1 and np.all(np.diff(k_m) > 0)
        err, _ = prob.segment_errors(k_m[:-1], k_m[1:], b, g, s)
        assert err.max() <= target
        if len(k_m) < len(k_s):
            assert info["bones_non_slerp"] > 0 and np.any((b != 1.0) | (g != 1.0))
            fewer.append((rel, pct, len(k_s), len(k_m)))
    assert fewer, "the metric-aware selection never needed fewer keys than SLERP"


def test_encoder_keeps_the_smaller_file_and_the_bound():
    """The encoder packs the SLERP and the metric-aware key sets and keeps the smaller file:
    never larger than the SLERP-only encoding; both within the bound."""
    corpus_dir()
    clip = read_clip(str(corpus_dir("bvh") / "games-105" / "run_forward.bvh"))
    for pct in ("2%", "0.5%"):
        d_g, r_g = ks.encode_bounded(clip, pct, fit=True)
        d_s, r_s = ks.encode_bounded(clip, pct, fit=False)
        assert len(d_g) <= len(d_s)
        assert r_s["bounded"]["metrics_from"] == "slerp" and len(r_s["bounded"]["candidates"]) == 1
        E = r_g["bounded"]["bound"]
        assert measured(clip, d_g, "vv") <= E and measured(clip, d_s, "vv") <= E
        names = [x["metrics_from"] for x in r_g["bounded"]["candidates"]]
        assert names[0] == "slerp"
        if r_g["bounded"]["metrics_from"] != "slerp":
            assert any((x["beta"], x["gamma"]) != (1.0, 1.0) for x in r_g["metrics"])
    # the optional mean-error fit candidate (one fit) joins the comparison
    short = window(clip, 30)
    d_f, r_f = ks.encode_bounded(short, "1%", mean_fit=True, fit=True)
    names = [x["metrics_from"] for x in r_f["bounded"]["candidates"]]
    assert "fit on slerp keys" in names
    assert len(d_f) == min(min(x["bytes"], x["bytes_per_bone"] or x["bytes"])
                           for x in r_f["bounded"]["candidates"]) or \
        r_f["bounded"]["verify_rounds"] > 0
    assert measured(short, d_f, "vv") <= r_f["bounded"]["bound"]


@pytest.mark.parametrize("name", ["walk.bvh", "CesiumMan.glb"])
def test_candidate_table_matches_the_segment_evaluation(name):
    """The batched candidate evaluation (every keyed bone x every candidate metric x every
    probe segment, subtrees moved rigidly, state updated in place) gives the same worst
    segment errors as the plain evaluation of the chosen metrics (exact arithmetic, no stride)."""
    if name == "walk.bvh":
        clip = window(read_clip(str(SAMPLES / "walk.bvh")), 90)
    else:
        corpus_dir()
        clip = read_clip(str(corpus_dir("gltf") / "khronos" / "CesiumMan" / "glTF-Binary" / name))
        assert clip.scales is not None            # the linear-map path
    for metric in ("vv", "pos", "rot"):
        prob = ks.Problem(clip, metric, None, 16)
        E = {"vv": 0.01 * clip.skeleton.height(), "pos": 0.01 * clip.skeleton.height(), "rot": 1.0}[metric]
        keys, _ = ks.select_keys(prob, prob.target(E))
        cands = ks.candidate_metrics()
        a, b, L, stride = ks._probe_segments(prob, keys, len(cands[0]))
        assert stride == 1
        tab = ks._CandidateTable(prob, a, b, cands, stride)
        sub = ks.subtrees(clip.skeleton.parents)
        rng = np.random.default_rng(3)
        T = len(prob.keyed)
        choice = np.zeros(T, dtype=np.int64)
        st = tab.state(choice)
        for t in rng.permutation(T)[:6]:
            es, s, A = tab.joint_errors(st, t, sub)
            c = int(rng.integers(1, len(cands[0])))
            choice[t] = c
            fresh = tab.state(choice)
            if len(s):
                np.testing.assert_allclose(es[:, c], tab.seg_max(fresh["ej"][:, s]), rtol=1e-9, atol=1e-9)
            tab.apply(st, t, c, A, sub)
            np.testing.assert_allclose(st["ej"], fresh["ej"], rtol=1e-9, atol=1e-9)
        m = ks._choice_metrics(prob, choice, cands)
        err, _ = prob.segment_errors(a, b, *m)
        np.testing.assert_allclose(tab.seg_max(st["ej"].max(axis=1)), err, rtol=1e-9, atol=1e-9)


def test_per_bone_removal_is_realizable():
    """The per-bone measurement (keyselect.per_bone_removal): each bone's keys are a subset of
    the common keys, never more key-tracks than per clip, and with every bone interpolated
    between its own keys the clip's error stays within the target on every frame."""
    corpus_dir()
    clip = window(read_clip(str(corpus_dir("bvh") / "games-105" / "walk60.bvh")), 120)
    prob = ks.Problem(clip, "vv", None, 16)
    target = prob.target(0.01 * clip.skeleton.height())
    k, _ = ks.select_keys(prob, target)
    cnt, own = ks.per_bone_removal(prob, k, target)
    assert cnt[prob.keyed].sum() < len(k) * len(prob.keyed)
    F = clip.frames
    rot = np.broadcast_to(clip.rotations[0], (F, clip.joints, 4)).copy()
    for t, j in enumerate(prob.keyed):
        kt = own[int(j)]
        assert set(kt.tolist()) <= set(k.tolist()) and kt[0] == 0 and kt[-1] == F - 1
        assert cnt[j] == len(kt)
        rot[:, j] = ks.bone_track(prob, t, kt, 1.0, 1.0, 0, np.arange(F))
        np.testing.assert_allclose(rot[kt, j], prob.qk[kt, t])
    i = np.clip(np.searchsorted(k, np.arange(F), side="right") - 1, 0, len(k) - 2)
    w = ((np.arange(F) - k[i]) / (k[i + 1] - k[i]))[:, None, None]
    tra = prob.tra[k[i]] + w * (prob.tra[k[i + 1]] - prob.tra[k[i]])
    e = metrics.frame_max_errors(prob.src, "vv", np.arange(F), rot, tra, None)
    assert e.max() <= target


def _piecewise_slerp_clip(breaks, F=97):
    """One joint whose rotation is exactly SLERP between rotations at ``breaks``."""
    from geoanim.clip import Skeleton
    rng = np.random.default_rng(9)
    kq = qm.make_continuous(qm.from_rotvec(rng.normal(size=(len(breaks), 1, 3)) * 0.8), axis=0)
    seg = np.clip(np.searchsorted(breaks, np.arange(F), side="right") - 1, 0, len(breaks) - 2)
    u = (np.arange(F) - np.asarray(breaks)[seg]) / np.diff(breaks)[seg]
    rot = qm.slerp(kq[seg], kq[seg + 1], u[:, None])
    sk = Skeleton(names=["a", "b"], parents=np.array([-1, 0]),
                  offsets=np.array([[0.0, 0, 0], [0, 1.0, 0]]),
                  rest_rotations=np.tile([1.0, 0, 0, 0], (2, 1)), rest_scales=np.ones((2, 3)),
                  end_sites=[None, np.array([0, 1.0, 0])])
    rots = np.concatenate([rot, np.tile([1.0, 0, 0, 0], (F, 1, 1))], axis=1)
    tr = np.zeros((F, 2, 3))
    tr[:, 1, 1] = 1.0
    return Clip(skeleton=sk, fps=30.0, rotations=rots, translations=tr, name="pw")


def test_reach_and_insertion_both_respect_the_target():
    clip = window(read_clip(str(SAMPLES / "walk.bvh")), 150)
    prob = ks.Problem(clip, "pos", None, 16)
    E = 0.004 * clip.skeleton.height()
    keys, info = ks.select_keys(prob, E, methods=("insertion", "reach"))
    assert info["method"] in ("reach", "insertion")
    assert len(keys) == min(info["keys_reach"], info["keys_insertion"])
    one = np.ones(clip.joints)
    kr = kp.reach(prob, E, one, one, np.zeros(clip.joints, dtype=np.int8))
    for k in (keys, kr):
        assert k[0] == 0 and k[-1] == clip.frames - 1 and np.all(np.diff(k) > 0)
        err, _ = prob.segment_errors(k[:-1], k[1:], one, one, np.zeros(clip.joints, dtype=np.int8))
        assert err.max() <= E


def test_piecewise_slerp_motion_needs_only_its_breakpoints():
    breaks = [0, 20, 55, 96]
    clip = _piecewise_slerp_clip(breaks)
    data, rep = codec.encode_clip(clip, max_error=1e-3, version=1)
    keys = ct.unpack(data).key_frames
    assert set(breaks) <= set(keys.tolist()) and len(keys) <= len(breaks) + 1, keys
    assert measured(clip, data, "vv") <= 1e-3
    # version 3 (the default): every keyed rotation track keeps at most the breakpoints
    data3, _ = codec.encode_clip(clip, max_error=1e-3)
    t = v3.unpack(data3)
    for r in t.rot_tracks.values():
        assert set(t.key_lists[r.key_list].tolist()) <= set(breaks) | {clip.frames - 1}
    assert measured(clip, data3, "vv") <= 1e-3


def test_verification_loop_restores_the_bound(monkeypatch):
    """With the selection aiming at 3 E, only the decode-and-measure loop can bring the
    error back under E: it must insert keys and end within the bound."""
    clip = window(read_clip(str(SAMPLES / "walk.bvh")), 120)
    E = 0.005 * clip.skeleton.height()
    monkeypatch.setattr(kp, "SELECTION_MARGIN", 3.0)
    data, rep = ks.encode_bounded(clip, E, fit=False)
    me = rep["bounded"]
    assert me["verify_rounds"] > 0
    assert me["keyframes"] > me["keyframes_before_verify"]
    assert measured(clip, data, "vv") <= E


def test_cli_max_error_json_and_summary(tmp_path):
    src = tmp_path / "walk80.bvh"          # a short fixture: the CLI path, not the selection, is tested
    src.write_bytes(write_clip(window(read_clip(str(SAMPLES / "walk.bvh")), 80), "bvh"))
    clip = read_clip(str(src))
    out = tmp_path / "w.geoanim"
    p = run_cli("encode", src, "-o", out, "--max-error", "1%", "--json")
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout.decode())
    me = rec["bounded"]
    E = 0.01 * clip.skeleton.height()
    assert me["bound"] == pytest.approx(E) and me["achieved"] <= E
    assert me["target"] < E and me["keyframes_slerp"] >= 2
    assert rec["keyframes"] == me["keyframes"] and rec["bytes"] == out.stat().st_size
    assert measured(clip, out.read_bytes(), "vv") <= E
    assert b"worst vv error" in p.stderr and b"mean" in p.stderr
    # deterministic
    out2 = tmp_path / "w2.geoanim"
    run_cli("encode", src, "-o", out2, "--max-error", "1%", check=True)
    assert out2.read_bytes() == out.read_bytes()


@pytest.mark.parametrize("args", [
    ["--max-error", "1%", "--step", "4"],
    ["--max-error", "abc"],
    ["--max-error", "-1"],
    ["--max-error", "2%", "--error-metric", "rot"],
    ["--max-error", "1%", "--interp", "smooth"],
    ["--max-error", "1e-12"],                       # below the 16-bit quantization floor
    ["--shell", "3", "--step", "4"],                # --shell without a bound
])
def test_cli_bad_max_error_arguments(tmp_path, args):
    out = tmp_path / "x.geoanim"
    p = run_cli("encode", SAMPLES / "walk.bvh", "-o", out, *args)
    assert p.returncode == 2, (args, p.stderr)
    assert not out.exists()


def test_uniform_encoding_unchanged():
    """Without --max-error the codec's uniform path and its containers are untouched:
    same bytes as before (no new section, version 1.0), and they decode."""
    clip = window(read_clip(str(SAMPLES / "walk.bvh")), 80)
    a, rep = codec.encode_clip(clip, step=4, interp="geodesic")
    b, _ = codec.encode_clip(clip, step=4, interp="geodesic", max_error=None)
    assert a == b and rep["max_error"] is None and "bounded" not in rep
    c = ct.unpack(a)
    assert c.version == (1, 0) and np.all(np.diff(c.key_frames[:-1]) == 4)
    assert decode_bytes(a).frames == clip.frames


def test_parse_helpers():
    assert ks.parse_max_error("2%", "vv", 50.0) == pytest.approx(1.0)
    assert ks.parse_max_error(0.3, "rot") == 0.3
    with pytest.raises(GeoanimError):
        ks.parse_max_error("1%", "rot")
    with pytest.raises(GeoanimError):
        ks.parse_max_error(float("nan"), "vv")
    with pytest.raises(GeoanimError):
        ks.parse_max_error(1.0, "angle")
    assert ks.parse_shell(None, 100.0) == pytest.approx(2.0)
    assert ks.parse_shell("5%", 100.0) == pytest.approx(5.0)


# ---------------------------------------------------------------------------
# per-bone key times (KMSK key mask over the common keys, container version 1.1)
# ---------------------------------------------------------------------------

PER_BONE_CASES = [("games-105/walk60.bvh", 100, "2%"), ("cmu-cgspeed/01_01.bvh", 100, "0.5%")]


def test_per_bone_key_times_chosen_smaller_and_within_the_bound():
    """On corpus windows the encoder compares the per-clip and the per-bone container and
    keeps the smaller verified one; per-bone must win (smaller than the same encode with
    per_bone=False) on at least one, and every result holds the bound when decoded and
    measured independently."""
    corpus_dir()
    won = []
    for rel, n, pct in PER_BONE_CASES:
        clip = window(read_clip(str(corpus_dir("bvh") / rel)), n)
        d_pb, r_pb = ks.encode_bounded(clip, pct)
        d_pc, r_pc = ks.encode_bounded(clip, pct, per_bone=False)
        E = r_pb["bounded"]["bound"]
        assert measured(clip, d_pb, "vv") <= E and measured(clip, d_pc, "vv") <= E
        me = r_pb["bounded"]
        assert r_pc["bounded"]["key_times"] == "per-clip" and ct.unpack(d_pc).version == (1, 0)
        # (the per-bone encoder may pick another metric candidate, whose per-clip file is larger)
        assert len(d_pb) <= len(d_pc) <= me["bytes_per_clip"]
        if me["key_times"] == "per-bone":
            c = ct.unpack(d_pb)
            assert c.version == (1, 1) and len(d_pb) < len(d_pc)
            kt = int(c.key_mask[:, ~c.rot_const].sum())
            assert kt == me["key_tracks"]["per-bone"] < me["key_tracks"]["per-clip"]
            assert container_info(d_pb)["key_times"] == "per-bone"
            won.append((rel, pct, len(d_pc), len(d_pb)))
    assert won, "per-bone key times never gave the smaller container"


def test_masked_container_decodes_to_the_per_bone_curve():
    """Filling the dropped keys (each joint's own geodesic between its kept keys, sampled at
    the dropped key times) and decoding the full key grid gives the per-bone curve itself:
    within 1e-9 rad of each joint interpolated directly between its own keys, for non-SLERP
    metrics of both sides, at the source rate and at another rate."""
    from geoanim.curves.interpolation import geodesic_interpolate
    clip = window(read_clip(str(SAMPLES / "walk.bvh")), 90)
    prob = ks.Problem(clip, "vv", None, 16)
    target = prob.target(0.01 * clip.skeleton.height())
    J = clip.joints
    rng = np.random.default_rng(5)
    b, g = np.exp(rng.uniform(-2, 2, J)), np.exp(rng.uniform(-2, 2, J))
    s = (np.arange(J) % 2).astype(np.int8)
    kf, _ = ks.select_keys(prob, target, b, g, s)
    _, own = ks.per_bone_removal(prob, kf, target, b, g, s)
    mask = ks.key_mask_from(prob, kf, own)
    assert not mask.all()
    _, data = ks._pack(clip, kf, 16, "geodesic", "hybrid", b, g, s, mask)
    c = ct.unpack(data)
    assert c.version == (1, 1) and np.array_equal(c.key_mask[:, prob.keyed], mask[:, prob.keyed])
    for fps in (clip.fps, 0.37 * clip.fps):
        dec = decode_bytes(data, fps=fps)
        x = np.arange(dec.frames) * clip.fps / fps
        worst = 0.0
        for j in prob.keyed:
            kk = c.key_mask[:, j]
            q = geodesic_interpolate(c.key_frames[kk].astype(np.float64), c.rotations[kk, j:j + 1],
                                     x, c.beta[j:j + 1], c.gamma[j:j + 1], c.side[j:j + 1])[:, 0]
            worst = max(worst, float(qm.angle(q, dec.rotations[:, j]).max()))
        assert worst <= 1e-9, worst
    # and the selection's own view of the per-bone curve (keyselect._bone_track) agrees
    dec = decode_bytes(data)
    for t, j in enumerate(prob.keyed):
        r = ks.bone_track(prob, t, own[int(j)], b[j], g[j], s[j], np.arange(clip.frames))
        assert qm.angle(r, dec.rotations[:, j]).max() <= 1e-8


def test_per_bone_verification_restores_the_bound(monkeypatch):
    """With the per-bone removal aiming above the target, only the decode-and-measure loop
    of the per-bone container (restoring mask bits) or the fallback to the per-clip
    container can keep the bound: it must run, and the result must hold the bound."""
    clip = window(read_clip(str(SAMPLES / "walk.bvh")), 120)
    E = 0.005 * clip.skeleton.height()
    real = ks.per_bone_removal
    for factor in (1.1, 1.6):
        monkeypatch.setattr(ks, "per_bone_removal",
                            lambda prob, keys, target, *a: real(prob, keys, factor * target, *a))
        data, rep = ks.encode_bounded(clip, E, fit=False)
        me = rep["bounded"]
        pb = me["per_bone"]
        assert pb is not None and (pb["verify_rounds"] is None or pb["verify_rounds"] > 0)
        c = ct.unpack(data)
        if me["key_times"] == "per-bone":
            assert pb["key_tracks"] > pb["key_tracks_before_verify"]
            assert pb["key_tracks"] == int(c.key_mask[:, ~c.rot_const].sum())
        else:
            assert c.key_mask is None and len(data) == me["bytes_per_clip"]
        assert measured(clip, data, "vv") <= E


@pytest.mark.parametrize("extra", [[], ["--max-error", "0.01"], ["--interp", "geodesic"]])
def test_zero_frame_clip_is_refused_in_every_mode(tmp_path, extra):
    src = tmp_path / "z.bvh"
    src.write_bytes(b"HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
                    b" End Site\n {\n  OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 0\nFrame Time: 0.0333333\n")
    out = tmp_path / "z.geoanim"
    p = run_cli("encode", src, "-o", out, *extra)
    assert p.returncode == 2
    lines = p.stderr.decode().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("geoanim: error: ") and "frame count 0" in lines[0]
    assert not out.exists()


def test_report_errors_with_stored_metrics_and_a_key_mask():
    """The report's ``decoded`` and ``slerp`` blocks (measured on the verification's decoded
    rows) equal clip_errors of the decoded container and of its SLERP decode, also with
    non-SLERP stored metrics and a per-bone key mask (the two fills of the masked keys apart)."""
    from geoanim.decode import decode_contents
    clip = read_clip(str(SAMPLES / "walk.bvh")).window(0, 90)
    J = clip.joints
    b = np.where(np.arange(J) % 2 == 0, 0.5, 1.0)      # (these metrics give the smaller file)
    s = (np.arange(J) % 3 == 0).astype(np.int8)
    data, rep = ks.encode_bounded(clip, 0.01 * clip.skeleton.height(), metrics=(b, b.copy(), s))
    c = ct.unpack(data)
    assert c.key_mask is not None and not np.all(c.beta == 1.0)
    inb = np.setdiff1d(np.arange(clip.frames), c.key_frames)
    want = metrics.clip_errors(clip, decode_bytes(data), inb)
    slerp = metrics.clip_errors(clip, decode_contents(ct.unpack(data), metric=(1.0, 1.0, 0), interp="geodesic"), inb)
    for k in want:
        assert rep["decoded"][k] == pytest.approx(want[k], rel=1e-12, abs=1e-15), k
        assert rep["slerp"][k] == pytest.approx(slerp[k], rel=1e-12, abs=1e-15), k
