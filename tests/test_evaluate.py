"""Error metrics and the method comparison (geoanim.evaluate.methods)."""

import json
import math

import numpy as np
import pytest

from conftest import corpus_dir
from geoanim.evaluate import methods as E
from geoanim.curves import interpolation as I
from geoanim.core import quaternion as qm
from geoanim.clip import Clip, Skeleton
from geoanim.errors import GeoanimError
from geoanim.core.kinematics import forward
from geoanim import metrics

S2 = math.sqrt(2.0)


def rz(deg):
    h = math.radians(deg) / 2
    return np.array([math.cos(h), 0, 0, math.sin(h)])


def rx(deg):
    h = math.radians(deg) / 2
    return np.array([math.cos(h), math.sin(h), 0, 0])


def chain_skeleton():
    # root at the origin, joint 1 one unit up y, joint 2 two units along z
    return Skeleton(names=["root", "j1", "j2"], parents=[-1, 0, 1],
                    offsets=[[0, 0, 0], [0, 1, 0], [0, 0, 2]])


def chain_clip(root_rots, translations=None, animated=(True, False, False), fps=10.0):
    sk = chain_skeleton()
    F = len(root_rots)
    rot = np.tile(qm.identity((3,)), (F, 1, 1))
    rot[:, 0] = root_rots
    tra = np.broadcast_to(sk.offsets, (F, 3, 3)).copy() if translations is None else translations
    return Clip(skeleton=sk, fps=fps, rotations=rot, translations=tra,
                animated_rotation=np.array(animated))


def row(res, method, keyset):
    (r,) = [r for r in res["results"] if r["method"] == method and r["keyset"] == keyset]
    return r


# --- forward kinematics and the hand-made metric cases ------------------------

def test_forward_kinematics_three_joint_chain():
    parents = [-1, 0, 1]
    rot = np.array([rz(90), rx(90), rz(30)])[None]
    tra = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 2]])[None]
    pos, wrot, _ = forward(parents, rot, tra)
    # j1 = (1,0,0) + Rz90 (0,1,0) = (0,0,0); j2 = j1 + Rz90 Rx90 (0,0,2) = Rz90 (0,-2,0) = (2,0,0)
    assert np.allclose(pos[0], [[1, 0, 0], [0, 0, 0], [2, 0, 0]], atol=1e-12)
    assert qm.angle(wrot[0, 2], qm.mul(qm.mul(rz(90), rx(90)), rz(30))) < 1e-12


def test_rotation_location_and_vv_metrics_by_hand():
    # frame 1 (the only in-between at step 2) has the root turned 90° about z;
    # step and slerp both reconstruct the identity there.
    clip = chain_clip([rz(0), rz(90), rz(0)])
    res = E.evaluate_clip(clip, steps=(2,), methods=["step", "slerp"], shell=0.5)
    assert res["height"] == 2.0 and res["shell"] == 0.5
    for m in ("step", "slerp"):
        r = row(res, m, "step 2")
        assert r["keys"] == 2 and r["inbetween"] == 1
        assert r["q_rot_deg"] == pytest.approx(90.0)          # only the root rotates
        assert r["max_rot_deg"] == pytest.approx(90.0)
        # source j1 = Rz90 (0,1,0) = (-1,0,0), j2 = (-1,0,2); reconstructed (0,1,0), (0,1,2)
        assert r["q_loc"] == pytest.approx(2 * S2 / 3)
        assert r["max_loc"] == pytest.approx(S2)
        assert r["q_loc_rel"] == pytest.approx(2 * S2 / 3 / 2.0)
        assert r["q_hyb"] == pytest.approx((math.pi / 2 + S2 / 3) / 2)
        # j1's vertex along y: (-1,0,0)+(-.5,0,0) vs (0,1,0)+(0,.5,0): |(-1.5,-1.5,0)|
        assert r["vv_max"] == pytest.approx(1.5 * S2)
        assert r["vv_max_rel"] == pytest.approx(1.5 * S2 / 2.0)


def test_vv_uses_plus_axes_at_shell_distance():
    # a single joint rotated 180° about x at the in-between frame: the +y and +z
    # vertices move by 2 * shell, the +x vertex not at all
    sk = Skeleton(names=["a"], parents=[-1], offsets=[[0, 0, 0]])
    rot = np.array([[rx(0)], [rx(180)], [rx(0)]])
    clip = Clip(skeleton=sk, fps=1.0, rotations=rot, translations=np.zeros((3, 1, 3)))
    r = row(E.evaluate_clip(clip, steps=(2,), methods=["slerp"], shell=0.3), "slerp", "step 2")
    assert r["vv_max"] == pytest.approx(0.6)
    assert r["q_loc"] == pytest.approx(0.0)


def test_jerk_rel_by_hand():
    # root x = f^3 (third difference 6); keys 0, 2, 4 give 0, 4, 8, 36, 64 (third differences ±24)
    F = 5
    tra = np.broadcast_to(chain_skeleton().offsets, (F, 3, 3)).copy()
    tra[:, 0, 0] = np.arange(F) ** 3
    clip = chain_clip([rz(0)] * F, translations=tra)
    r = row(E.evaluate_clip(clip, steps=(2,), methods=["slerp"]), "slerp", "step 2")
    assert r["jerk_rel"] == pytest.approx(4.0)
    assert r["q_rot_deg"] == 0.0
    # source 0, 1, 8, 27, 64: frames 1 and 3 are off by 3 and 9 (j1, j2 follow the root)
    assert r["q_loc"] == pytest.approx(6.0)
    assert r["max_loc"] == pytest.approx(9.0)


def test_metrics_exclude_keyframes():
    rng = np.random.default_rng(0)
    rots = qm.from_rotvec(np.cumsum(rng.normal(scale=0.3, size=(9, 3)), axis=0))
    clip = chain_clip(rots)
    res = E.evaluate_clip(clip, steps=(1, 4), methods=["step", "linear", "slerp", "squad", "spline"])
    for r in res["results"]:
        if r["keyset"] == "step 1":                       # every frame is a key
            assert r["inbetween"] == 0 and r["q_rot_deg"] is None and r["vv_max"] is None
        else:
            assert r["keys"] == 3 and r["inbetween"] == 6 and r["q_rot_deg"] > 0


# --- methods on clips ---------------------------------------------------------

BVH = b"""HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 5 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.1
0 0 0 170 0 0 0 0 0
0 0 0 180 0 0 0 0 0
0 0 0 -170 0 0 0 0 0
"""


def test_linear_uses_the_bvh_channels():
    from geoanim.io.bvh import read_bvh
    clip = read_bvh(BVH, "t.bvh")
    res = E.evaluate_clip(clip, steps=(2,), methods=["linear", "slerp"])
    # lerp of the stored Zrotation 170 -> -170 gives 0 at frame 1 (source: 180)
    assert row(res, "linear", "step 2")["q_rot_deg"] == pytest.approx(180.0 / 2)   # 2 rotating joints
    assert row(res, "linear", "step 2")["max_rot_deg"] == pytest.approx(180.0)
    assert row(res, "slerp", "step 2")["q_rot_deg"] == pytest.approx(0.0, abs=1e-9)


def moving_clip(F=41, J=4, seed=1):
    rng = np.random.default_rng(seed)
    w = np.cumsum(rng.normal(scale=0.05, size=(F, J, 3)), axis=0)
    rv = np.cumsum(w, axis=0) * 0.3
    sk = Skeleton(names=[f"j{i}" for i in range(J)], parents=[-1] + list(range(J - 1)),
                  offsets=[[0, 0, 0]] + [[0, 1, 0]] * (J - 1))
    tra = np.broadcast_to(sk.offsets, (F, J, 3)).copy()
    tra[:, 0] = np.cumsum(rng.normal(scale=0.1, size=(F, 3)), axis=0)
    return Clip(skeleton=sk, fps=30.0, rotations=qm.from_rotvec(rv), translations=tra, name="moving")


def test_result_structure_json_and_determinism():
    clip = moving_clip()
    methods = ["step", "linear", "slerp", "squad", "spline"]
    calls = []
    a = E.evaluate_clip(clip, methods=methods, progress=lambda d, t: calls.append((d, t)))
    b = E.evaluate_clip(clip, methods=methods)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert calls[-1] == (15, 15)
    assert {k: a[k] for k in ("clip", "frames", "fps", "joints")} == {
        "clip": "moving", "frames": 41, "fps": 30.0, "joints": 4}
    assert [(r["method"], r["step"]) for r in a["results"]] == [
        (m, s) for s in (2, 4, 8) for m in methods]
    for r in a["results"]:
        for k in metrics.METRICS:
            assert isinstance(r[k], float) and r[k] >= 0, (r["method"], k)
    # more keys, less error; step is the worst rotation error
    for m in methods:
        assert row(a, m, "step 2")["q_rot_deg"] < row(a, m, "step 8")["q_rot_deg"]
    for s in ("step 2", "step 4", "step 8"):
        assert max(a["results"], key=lambda r: r["q_rot_deg"] if r["keyset"] == s else -1)["method"] == "step"
    # the row values agree with a direct computation
    r = row(a, "squad", "step 4")
    ki = I.keyframe_indices(41, step=4)
    q = I.interpolate("squad", clip.times[ki], clip.rotations[ki], clip.times)
    inb = np.setdiff1d(np.arange(41), ki)
    assert r["q_rot_deg"] == pytest.approx(np.degrees(qm.angle(clip.rotations, q))[inb].mean())


def test_rate_replaces_steps_and_key_sets():
    clip = moving_clip()
    res = E.evaluate_clip(clip, rate=0.25, methods=["slerp"], key_sets=[("mine", [10, 20])])
    assert [r["keyset"] for r in res["results"]] == ["rate 0.25", "mine"]
    assert res["results"][0]["keys"] == 10
    assert res["results"][1]["keys"] == 4          # 0 and 40 added


@pytest.mark.parametrize("side", ["left", "right"])
def test_fixed_bi_invariant_geodesic_equals_slerp(side):
    pytest.importorskip("geoanim.core.geodesic")
    clip = moving_clip()
    res = E.evaluate_clip(clip, steps=(4,), methods=["slerp", f"geodesic:1,1,{side}"])
    a, b = row(res, "slerp", "step 4"), row(res, f"geodesic:1,1,{side}", "step 4")
    assert b["log_fallbacks"] == 0
    for k in metrics.METRICS:
        assert b[k] == pytest.approx(a[k], rel=1e-6, abs=1e-9), k


def test_fixed_geodesic_differs_from_slerp():
    pytest.importorskip("geoanim.core.geodesic")
    clip = moving_clip()
    res = E.evaluate_clip(clip, steps=(4,), methods=["slerp", "geodesic:0.9,1.2,right"])
    assert row(res, "geodesic:0.9,1.2,right", "step 4")["q_rot_deg"] != pytest.approx(
        row(res, "slerp", "step 4")["q_rot_deg"], rel=1e-6)


def test_fitted_geodesic_row():
    pytest.importorskip("geoanim.encoder.fit")
    clip = moving_clip()
    res = E.evaluate_clip(clip, steps=(4,), methods=["slerp", "geodesic"])
    r = row(res, "geodesic", "step 4")
    assert r["sides"]["left"] + r["sides"]["right"] == clip.joints
    assert r["q_rot_deg"] > 0 and r["log_fallbacks"] >= 0


@pytest.mark.parametrize("bad", ["cubic", "geodesic:1,2", "geodesic:a,1,left", "geodesic:1,1,up",
                                 "geodesic:0,1,left"])
def test_bad_methods(bad):
    with pytest.raises(GeoanimError):
        E.evaluate_clip(moving_clip(), methods=[bad])


def test_split_methods():
    assert E.split_methods("slerp, geodesic:1,1,left,squad") == ["slerp", "geodesic:1,1,left", "squad"]
    res = E.evaluate_clip(moving_clip(), steps=4, methods="step,slerp")
    assert [r["method"] for r in res["results"]] == ["step", "slerp"]


def test_parse_method_normalises():
    assert E.parse_method("geodesic:1.50, 2 ,Left")["name"] == "geodesic:1.5,2,left"
    assert E.parse_method("squad") == {"name": "squad", "kind": "basic"}
    assert "geodesic" in E.default_methods() and E.default_methods()[:5] == list(E.BASIC_METHODS)


# --- aggregation and output -------------------------------------------------------

def fake_result(name, vals):
    rows = []
    for (m, ks), v in vals.items():
        r = {"method": m, "keyset": ks, "step": int(ks.split()[1])}
        for k in metrics.METRICS:
            r[k] = v
        r["jerk_rel"] = 1.0 + v
        rows.append(r)
    return {"clip": name, "frames": 10, "fps": 30.0, "joints": 2, "animated_joints": 2,
            "height": 1.0, "shell": 0.02, "results": rows}


def test_aggregate_means_and_wins():
    a = fake_result("a", {("slerp", "step 2"): 1.0, ("squad", "step 2"): 2.0, ("slerp", "step 4"): 5.0,
                          ("squad", "step 4"): 4.0})
    b = fake_result("b", {("slerp", "step 2"): 3.0, ("squad", "step 2"): 2.0, ("slerp", "step 4"): 7.0,
                          ("squad", "step 4"): 6.0})
    agg = E.aggregate([a, b])
    assert agg["clips"] == 2
    means = {(r["method"], r["keyset"]): r["q_rot_deg"] for r in agg["rows"]}
    assert means == {("slerp", "step 2"): 2.0, ("squad", "step 2"): 2.0,
                     ("slerp", "step 4"): 6.0, ("squad", "step 4"): 5.0}
    assert agg["wins"]["q_rot_deg"] == {"step 2": {"slerp": 1, "squad": 1}, "step 4": {"slerp": 0, "squad": 2}}
    assert agg["wins_total"]["q_rot_deg"] == {"slerp": 1, "squad": 3}
    txt = E.format_aggregate(agg)
    assert "slerp" in txt and "squad" in txt and "*" in txt


def test_format_table_marks_best_and_csv():
    clip = moving_clip()
    res = E.evaluate_clip(clip, steps=(4,), methods=["step", "slerp", "squad"])
    txt = E.format_table(res)
    best = min(res["results"], key=lambda r: r["q_rot_deg"])
    line = [l for l in txt.splitlines() if l.startswith("step 4") and f" {best['method']} " in l][0]
    assert f"{best['q_rot_deg']:.4f}*" in line
    assert txt.count("*") >= len(metrics.METRICS)
    rows = E.csv_rows([res, res])
    assert len(rows) == 6 and rows[0]["clip"] == "moving" and rows[0]["method"] == "step"
    assert set(rows[0]) >= {"clip", "method", "keyset", "q_rot_deg", "vv_max", "jerk_rel"}


def test_plot_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    res = E.evaluate_clip(moving_clip(), steps=(2, 8), methods=["step", "slerp", "squad"])
    out = tmp_path / "p.png"
    E.plot(res, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_without_matplotlib(monkeypatch, tmp_path):
    import builtins
    real = builtins.__import__

    def fake(name, *a, **k):
        if name.startswith("matplotlib"):
            raise ImportError("no")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(GeoanimError, match="matplotlib"):
        E.plot(E.evaluate_clip(moving_clip(), steps=(4,), methods=["slerp"]), tmp_path / "p.png")


# --- real files ---------------------------------------------------------------

def test_corpus_bvh_window():
    from geoanim.io.formats import read_clip
    path = corpus_dir("bvh") / "games-105" / "walk60.bvh"
    clip = read_clip(str(path))
    F = min(clip.frames, 120)
    clip = clip.copy_with(rotations=clip.rotations[:F], translations=clip.translations[:F],
                          extra={k: (v[:F] if k == "bvh_euler_deg" else v) for k, v in clip.extra.items()})
    res = E.evaluate_clip(clip, steps=(2, 8), methods=["step", "linear", "slerp", "squad", "spline"])
    for m in ("linear", "slerp", "squad", "spline"):
        a, b = row(res, m, "step 2"), row(res, m, "step 8")
        assert 0 < a["q_rot_deg"] < b["q_rot_deg"] < row(res, "step", "step 8")["q_rot_deg"]
        assert a["jerk_rel"] > 0 and a["q_loc_rel"] < 0.05


def test_against_container_row(tmp_path):
    codec = pytest.importorskip("geoanim.encoder.encode")
    clip = moving_clip()
    data, report = codec.encode_clip(clip, step=4, interp="geodesic")
    path = tmp_path / "m.geoanim"
    path.write_bytes(data)
    res = E.evaluate_clip(clip, steps=(4,), methods=["slerp", "geodesic"], against=str(path))
    c = row(res, "container", "container")
    assert c["bytes"] == len(data) and c["keys"] == 11 and c["step"] == 4
    assert c["frames_evaluated"] == "inbetween" and c["inbetween"] == 30
    # quantisation: close to the unquantised fitted geodesic row, not identical
    g = row(res, "geodesic", "step 4")
    assert c["q_rot_deg"] == pytest.approx(g["q_rot_deg"], rel=0.2, abs=0.05)
    agg = E.aggregate([res])
    assert "container" not in agg["wins"]["q_rot_deg"]
    # a container of another clip is refused
    other = moving_clip(F=30)
    with pytest.raises(GeoanimError):
        E.evaluate_clip(other, steps=(4,), methods=["slerp"], against=str(path))
