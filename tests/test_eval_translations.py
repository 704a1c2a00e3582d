"""Each row's own translations in ``geoanim eval`` (``translations="own"``), the shared
linear convention (``translations="linear"``) and the ``exact`` reference row."""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, RotationSpline

from geoanim.encoder import encode as codec
from geoanim.evaluate import methods as E
from geoanim.curves import interpolation as I
from geoanim.core import quaternion as qm
from geoanim.curves import smooth as S
from geoanim.encoder import smooth_fit
from geoanim.cli import main
from geoanim.clip import Clip, Skeleton
from geoanim.errors import GeoanimError
from geoanim.core.kinematics import forward
from geoanim.curves import smooth_vectors as SV


def one_axis_keys(K=7, seed=0):
    rng = np.random.default_rng(seed)
    kt = np.cumsum(rng.uniform(0.5, 1.5, K))
    th = np.cumsum(rng.normal(0.0, 0.4, K))
    ax = np.array([0.3, -0.5, 0.8])
    return kt, th, ax / np.linalg.norm(ax)


@pytest.mark.parametrize("method", ["step", "squad", "spline"])
def test_vector_rule_is_the_rotation_method_about_one_axis(method):
    # rotations about one fixed axis add like numbers: the rotation method's angle curve
    # must be the vector rule applied to the key angles
    kt, th, ax = one_axis_keys()
    t = np.linspace(kt[0] - 0.3, kt[-1] + 0.3, 211)
    kq = qm.from_rotvec(th[:, None] * ax)[:, None]
    ang = qm.to_rotvec(I.interpolate(method, kt, kq, t)[:, 0]) @ ax
    vec = I.interpolate_vectors(kt, th[:, None], t, method=method)[:, 0]
    assert np.max(np.abs(ang - vec)) < 1e-12


def test_spline_rule_is_scipy_rotation_spline_directly():
    kt, th, ax = one_axis_keys(K=9, seed=3)
    t = np.linspace(kt[0], kt[-1], 157)
    ref = RotationSpline(kt, Rotation.from_rotvec(th[:, None] * ax))(t).as_rotvec() @ ax
    got = I.interpolate_vectors(kt, th[:, None, None] * ax, t, method="spline")[:, 0] @ ax
    assert np.max(np.abs(ref - got)) < 1e-12


def test_vector_rules_pass_through_keys_and_small_cases():
    rng = np.random.default_rng(5)
    kt = np.array([0.0, 0.7, 1.1, 2.5, 3.0])
    kv = rng.normal(size=(5, 2, 3))
    for m in I.VECTOR_METHODS:
        out = I.interpolate_vectors(kt, kv, kt, method=m)
        assert np.array_equal(out, kv), m
        # two keys: every smooth rule is linear (as squad / RotationSpline with two keys)
        two = I.interpolate_vectors(kt[:2], kv[:2], [0.35], method=m)
        want = kv[0] if m == "step" else 0.5 * (kv[0] + kv[1])
        assert np.allclose(two[0], want), m
    # squad's slope at an inner key is the Catmull-Rom one (per unit segment parameter)
    h = 1e-6
    a = I.interpolate_vectors([0.0, 1.0, 2.0], kv[:3], [1.0 + h], method="squad")[0]
    b = I.interpolate_vectors([0.0, 1.0, 2.0], kv[:3], [1.0 - h], method="squad")[0]
    assert np.allclose((a - b) / (2 * h), (kv[2] - kv[0]) / 2, atol=1e-5)
    with pytest.raises(GeoanimError):
        I.interpolate_vectors(kt, kv, kt, method="cubic")


def walking_clip(F=49, seed=2):
    """A 3-joint chain whose root moves on a curve and whose joints rotate."""
    rng = np.random.default_rng(seed)
    sk = Skeleton(names=["root", "a", "b"], parents=[-1, 0, 1],
                  offsets=[[0, 0, 0], [0, 1, 0], [0, 1, 0]])
    t = np.arange(F) / 30.0
    tra = np.broadcast_to(sk.offsets, (F, 3, 3)).copy()
    tra[:, 0] = np.stack([np.sin(3 * t), 0.2 * np.cos(5 * t), t], axis=1)
    rv = np.cumsum(np.cumsum(rng.normal(scale=0.01, size=(F, 3, 3)), axis=0), axis=0)
    return Clip(skeleton=sk, fps=30.0, rotations=qm.from_rotvec(rv), translations=tra, name="walking")


def loc_error(clip, rot, tra, ki):
    pos, _, _ = forward(clip.skeleton.parents, rot, tra)
    src, _, _ = forward(clip.skeleton.parents, clip.rotations, clip.translations)
    inb = np.setdiff1d(np.arange(clip.frames), ki)
    return float(np.linalg.norm(pos - src, axis=-1)[inb].mean())


def row(res, method):
    (r,) = [r for r in res["results"] if r["method"] == method]
    return r


def test_own_rows_use_their_rule_and_linear_rows_share_one():
    clip = walking_clip()
    ki = I.keyframe_indices(clip.frames, step=4)
    kt = clip.times[ki]
    own = E.evaluate_clip(clip, steps=(4,), methods=["step", "slerp", "squad", "spline", "exact"])
    lin = E.evaluate_clip(clip, steps=(4,), methods=["step", "slerp", "squad", "spline", "exact"],
                          translations="linear")
    assert own["translations"] == "own" and lin["translations"] == "linear"
    for m, rule in (("step", "step"), ("slerp", "linear"), ("squad", "squad"), ("spline", "spline"),
                    ("exact", "linear")):
        rot = clip.rotations if m == "exact" else I.interpolate(m, kt, clip.rotations[ki], clip.times)
        for res, r in ((own, rule), (lin, "linear")):
            tra = I.interpolate_vectors(kt, clip.translations[ki], clip.times, method=r)
            assert row(res, m)["q_loc"] == pytest.approx(loc_error(clip, rot, tra, ki), rel=1e-12), (m, r)
        # rotations do not depend on the translation rule
        assert row(own, m)["q_rot_deg"] == row(lin, m)["q_rot_deg"]
    assert row(own, "exact")["q_rot_deg"] < 1e-12
    # a curved root path: the cubic rules beat linear translations by far
    assert row(own, "spline")["q_loc"] < 0.75 * row(lin, "spline")["q_loc"]
    # under the shared rule the exact rotations are the floor of every row on this clip
    assert row(lin, "exact")["q_loc"] <= min(row(lin, m)["q_loc"] for m in ("slerp", "squad", "spline"))


def test_smooth_rows_translations_are_the_containers(tmp_path):
    # still rotations: the smooth row's position error is its translations' error alone, and
    # it matches the decoded container's (the same fit, quantized by TRAT's step)
    clip = walking_clip()
    clip = clip.copy_with(rotations=np.broadcast_to(qm.identity((1, 3)), clip.rotations.shape).copy())
    ki = I.keyframe_indices(clip.frames, step=4)
    kt = clip.times[ki]
    inb = np.setdiff1d(np.arange(clip.frames), ki)
    path = tmp_path / "w.geoanim"
    path.write_bytes(codec.encode_clip(clip, step=4, interp="smooth")[0])
    res = E.evaluate_clip(clip, steps=(4,), methods=["slerp", "smooth", "smooth:1,1,left"],
                          against=str(path))
    o = SV.fit_vector_offsets(kt, clip.translations[ki][:, :1], clip.times[inb],
                             clip.translations[inb][:, :1])
    tra = clip.translations.copy()
    tra[:, :1] = SV.smooth_vectors(kt, clip.translations[ki][:, :1], clip.times, o)
    want = loc_error(clip, clip.rotations, tra, ki)
    for m in ("smooth", "smooth:1,1,left"):
        assert row(res, m)["q_loc"] == pytest.approx(want, rel=1e-9)
    assert row(res, "container")["q_loc"] == pytest.approx(want, rel=0.25)   # keys quantized too
    assert want < 0.1 * row(res, "slerp")["q_loc"]


def test_bad_translation_rule():
    with pytest.raises(GeoanimError, match="translations"):
        E.evaluate_clip(walking_clip(), steps=(4,), methods=["slerp"], translations="cubic")


def run_cli(capsysbinary, *args):
    rc = main([str(a) for a in args])
    out, err = capsysbinary.readouterr()
    return rc, out, err


def test_cli_translations_flag_exact_row_and_csv(tmp_path, capsysbinary):
    from geoanim.io import bvh
    path = tmp_path / "w.bvh"
    path.write_bytes(bvh.write_bvh(walking_clip()))
    rc, so, err = run_cli(capsysbinary, "eval", str(path), "--step", "4", "--methods",
                          "squad,exact", "--translations", "linear", "--json")
    assert rc == 0, err
    d = json.loads(so.decode().splitlines()[0])
    assert d["translations"] == "linear"
    assert [r["method"] for r in d["results"]] == ["squad", "exact"]
    assert d["results"][1]["q_rot_deg"] < 1e-9
    rc, so, err = run_cli(capsysbinary, "eval", str(path), "--step", "4", "--methods", "smooth,slerp")
    assert rc == 0, err
    assert "translations own" in so.decode().splitlines()[0]
    assert "moving translations: a slope too" in so.decode()
    rc, so, err = run_cli(capsysbinary, "eval", str(path), "--step", "4", "--methods", "smooth", "--csv")
    assert rc == 0, err
    head, line = so.decode().splitlines()[:2]
    cols = dict(zip(head.split(","), line.split(",")))
    assert cols["translations"] == "own" and float(cols["values_per_key"]) > 3.0
    rc, so, err = run_cli(capsysbinary, "eval", str(path), "--translations", "cubic")
    assert rc == 2 and b"cubic" in err


def test_slerp_and_geodesic_rows_stay_linear_under_own():
    kt, th, ax = one_axis_keys(K=6, seed=4)
    t = np.linspace(kt[0], kt[-1], 97)
    kq = qm.from_rotvec(th[:, None] * ax)[:, None]
    ang = qm.to_rotvec(I.interpolate("slerp", kt, kq, t)[:, 0]) @ ax
    assert np.max(np.abs(ang - I.interpolate_vectors(kt, th, t))) < 1e-12    # 1-D values too
    clip = walking_clip()
    methods = ["slerp", "geodesic", "geodesic:1,1,left"]
    own = E.evaluate_clip(clip, steps=(4,), methods=methods)
    lin = E.evaluate_clip(clip, steps=(4,), methods=methods, translations="linear")
    for m in methods:
        assert row(own, m)["q_loc"] == row(lin, m)["q_loc"], m
    assert row(own, "geodesic:1,1,left")["q_loc"] == pytest.approx(row(own, "slerp")["q_loc"], rel=1e-9)


def test_vector_rules_with_one_key_hold_it():
    kv = np.array([[1.0, -2.0, 3.0]])
    for m in I.VECTOR_METHODS:
        out = I.interpolate_vectors([0.5], kv, [0.0, 0.5, 2.0], method=m)
        assert np.array_equal(out, np.repeat(kv, 3, axis=0)), m


def test_smooth_row_choice_is_judged_with_its_own_translations(monkeypatch):
    # the smooth row's per-bone choice (choose_bone_curves) must see the row's translations
    clip = walking_clip(F=65, seed=7)
    ki = I.keyframe_indices(clip.frames, step=4)
    inb = np.ones(clip.frames, dtype=bool)
    inb[ki] = False
    want = E._translations(clip, ki, "smooth")[inb]
    seen = []
    real = smooth_fit.choose_bone_curves

    def spy(*a, **k):
        seen.append(k.get("t_hat"))
        return real(*a, **k)

    monkeypatch.setattr(smooth_fit, "choose_bone_curves", spy)
    E.evaluate_clip(clip, steps=(4,), methods=["smooth"])
    E.evaluate_clip(clip, steps=(4,), methods=["smooth"], translations="linear")
    assert len(seen) == 2
    np.testing.assert_array_equal(seen[0], want)
    lin = I.interpolate_vectors(clip.times[ki], clip.translations[ki], clip.times)[inb]
    np.testing.assert_array_equal(seen[1], lin)
    assert not np.allclose(seen[0], seen[1])


def test_note_names_translation_slopes_only_under_own():
    clip = walking_clip()
    own = E.format_table(E.evaluate_clip(clip, steps=(4,), methods=["smooth:1,1,left"]))
    lin = E.format_table(E.evaluate_clip(clip, steps=(4,), methods=["smooth:1,1,left"],
                                         translations="linear"))
    assert "a slope too" in own and "note:" in lin and "a slope too" not in lin
    assert "translations own" in own and "translations linear" in lin


def test_exact_row_is_never_best_nor_a_winner():
    clip = walking_clip()
    res = E.evaluate_clip(clip, steps=(4,), methods=["slerp", "squad", "exact"], translations="linear")
    assert row(res, "exact")["q_rot_deg"] < row(res, "squad")["q_rot_deg"]
    line = [l for l in E.format_table(res).splitlines() if " exact " in l][0]
    assert "*" not in line
    agg = E.aggregate([res, res])
    assert "exact" not in agg["wins"]["q_rot_deg"]["step 4"]
    assert agg["wins"]["q_rot_deg"]["step 4"]["squad"] == 2


def load_fidelity():
    import importlib.util
    import pathlib
    path = pathlib.Path(__file__).resolve().parent.parent / "benchmarks" / "fidelity.py"
    spec = importlib.util.spec_from_file_location("fidelity_bench", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fidelity_issue10_tables_count_by_hand():
    F = load_fidelity()

    def clip_res(vals_own, vals_lin):
        mk = lambda vals: [{"method": m, "keyset": "step 4", "q_rot_deg": v[0], "q_loc_rel": v[1]}
                           for m, v in vals.items()]
        return {"translations": "own", "results": mk(vals_own), "linear_translations": mk(vals_lin)}

    a = clip_res({"slerp": (1, 1), "squad": (0.8, 0.8), "spline": (0.7, 0.7), "smooth": (0.2, 0.1)},
                 {"slerp": (1, 1), "squad": (0.8, 0.5), "spline": (0.7, 0.6), "smooth": (0.2, 0.55),
                  "exact": (0.0, 0.52)})        # smooth not below squad; exact not below squad
    b = clip_res({"slerp": (1, 1), "squad": (0.9, 0.9), "spline": (0.9, 0.9), "smooth": (0.5, 0.3)},
                 {"slerp": (1, 1), "squad": (0.9, 0.9), "spline": (0.9, 0.9), "smooth": (0.5, 0.8),
                  "exact": (0.0, 0.7)})
    c = clip_res({m: (0.0, 0.4) for m in ("slerp", "squad", "spline", "smooth")},   # all tied: left out
                 {m: (0.0, 0.4) for m in ("slerp", "squad", "spline", "smooth")} | {"exact": (0.0, 0.1)})
    lines = F.issue10_section([a, b, c], ["step 4"])
    rows = [l for l in lines if l.startswith("| step 4")]
    assert len(rows) == 4
    own_loc, lin_loc = rows[1], rows[3]
    cells = [x.strip() for x in own_loc.strip("|").split("|")]
    assert cells[:7] == ["step 4", "q_loc_rel", "2", "2", "2", "2", "yes"]
    assert float(cells[7]) == pytest.approx(math.sqrt(0.1 * 0.3), abs=1e-3)
    cells = [x.strip() for x in lin_loc.strip("|").split("|")]
    assert cells[:7] == ["step 4", "q_loc_rel", "2", "1", "2", "1", "no"]
    assert cells[-1] == "1"                     # exact below both on clip b only
    assert [x.strip() for x in rows[2].strip("|").split("|")][-1] == "–"


def test_fit_cache_is_shared_between_translation_rules(monkeypatch):
    clip = walking_clip()
    calls = []
    real = E._fit
    monkeypatch.setattr(E, "_fit", lambda *a: calls.append(a[2:]) or real(*a))
    fits = {}
    a = E.evaluate_clip(clip, steps=(4, 8), methods=["geodesic", "smooth"], fits=fits)
    n = len(calls)
    assert n == 4 and len(fits) == 4
    b = E.evaluate_clip(clip, steps=(4, 8), methods=["geodesic", "smooth"], fits=fits,
                        translations="linear")
    assert len(calls) == n                      # no fit the second time
    c = E.evaluate_clip(clip, steps=(4, 8), methods=["geodesic", "smooth"], translations="linear")
    assert json.dumps(b, sort_keys=True) == json.dumps(c, sort_keys=True)
    assert [r["q_rot_deg"] for r in a["results"] if r["method"] == "geodesic"] == \
        [r["q_rot_deg"] for r in b["results"] if r["method"] == "geodesic"]
