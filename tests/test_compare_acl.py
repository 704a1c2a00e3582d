"""benchmarks/compare_acl.py: the SJSON raw clip written for ACL (parsed back and
compared value by value), the SJSON reader, the summary, and -- when ACL is
configured (GEOANIM_ACL_COMPRESSOR, GEOANIM_ACL_SOURCE) -- one tiny end-to-end
point whose measured ACL error must match the error acl_compressor reports."""

import importlib.util
import math
import pathlib
import sys

import numpy as np
import pytest

# geoanim internals used here (one place, so a module move is a one-line change)
from geoanim.core import quaternion as qm
from geoanim.clip import Clip, Skeleton
from geoanim.io.formats import write_clip

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
_spec = importlib.util.spec_from_file_location("compare_acl", ROOT / "benchmarks" / "compare_acl.py")
ca = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ca)


def small_clip(frames=24, fps=30.0, scales=False):
    sk = Skeleton(names=["Hips", "Spine", "Head", "odd \"name\""], parents=[-1, 0, 1, 1],
                  offsets=[[0, 90, 0], [0, 10, 0], [0, 15, 0], [5, 10, 0]])
    t = np.arange(frames) / fps
    rv = np.stack([np.stack([0.3 * np.sin(2 * t), 0.1 * t, 0.2 * np.cos(t)], -1),
                   np.stack([0.8 * np.sin(3 * t), 0.2 * np.ones_like(t), 0 * t], -1),
                   np.stack([0 * t, 0.5 * np.sin(4 * t), 0.3 * t], -1),
                   np.stack([0.4 * t, 0 * t, 0.1 * np.sin(t)], -1)], axis=1)
    tra = np.repeat(sk.offsets[None], frames, axis=0).copy()
    tra[:, 0] = np.stack([5 * np.sin(t), 90 + t, -3 * np.cos(2 * t)], -1)
    sca = None
    if scales:
        sca = np.ones((frames, 4, 3))
        sca[:, 2] = (1 + 0.1 * np.sin(t))[:, None]
    return Clip(skeleton=sk, fps=fps, rotations=qm.from_rotvec(rv), translations=tra, scales=sca,
                animated_translation=[True, False, False, False])


@pytest.mark.parametrize("scales", [False, True])
def test_sjson_round_trip(scales):
    clip = small_clip(scales=scales)
    doc = ca.parse_sjson(ca.clip_to_sjson(clip, 0.03, 3.0))
    assert doc["version"] == 5
    assert doc["clip"]["num_samples"] == clip.frames
    assert doc["clip"]["sample_rate"] == clip.fps
    assert doc["clip"]["is_binary_exact"] is False
    assert doc["settings"]["error_threshold"] == 0.03
    assert doc["settings"]["level"] == "medium"
    names = [b["name"] for b in doc["bones"]]
    assert names[:3] == ["Hips", "Spine", "Head"] and names[3] == "j3"
    assert [b["parent"] for b in doc["bones"]] == ["", "Hips", "Spine", "Spine"]
    for j, b in enumerate(doc["bones"]):
        assert b["vertex_distance"] == 3.0
        assert b["bind_translation"] == list(clip.skeleton.offsets[j])
        assert b["bind_rotation"] == [0.0, 0.0, 0.0, 1.0]          # identity, w last
        assert b["bind_scale"] == [1.0, 1.0, 1.0]
    assert [t["name"] for t in doc["tracks"]] == names
    for j, tr in enumerate(doc["tracks"]):
        rot = np.array(tr["rotations"])
        assert rot.shape == (clip.frames, 4)
        np.testing.assert_array_equal(rot[:, 3], clip.rotations[:, j, 0])   # w last in ACL
        np.testing.assert_array_equal(rot[:, :3], clip.rotations[:, j, 1:])
        np.testing.assert_array_equal(np.array(tr["translations"]), clip.translations[:, j])
        if scales:
            np.testing.assert_array_equal(np.array(tr["scales"]), clip.scales[:, j])
        else:
            assert "scales" not in tr


def test_parse_sjson_stats_shape():
    text = ('runs = [ \n\t{\n\t\tclip_name = "a b"\n\t\tcompressed_size = 4512\n'
            '\t\thas_scale = false\n\t\tsegmenting = {\n\t\t\tnum_segments = 11\n\t\t}\n'
            '\t\tmax_error = 0.13088950514793396\n\t\tworst_track = 4\n\t}\n]\n// comment\n')
    run = ca.parse_sjson(text)["runs"][0]
    assert run == {"clip_name": "a b", "compressed_size": 4512.0, "has_scale": False,
                   "segmenting": {"num_segments": 11.0}, "max_error": 0.13088950514793396,
                   "worst_track": 4.0}


def test_summary_flags_geoanim_above_acl():
    def row(p, gb, ge, core):
        return {"clip": "c", "precision": p, "frames": 1, "joints": 1,
                "acl": {"bytes": 100, "measured_error": 1.0, "measured_error_shell": 1.0,
                        "reported_max_error": 1.0, "compression_time": 0.01, "wall_stats": 0.02},
                "geoanim": {"bytes": gb, "bytes_core": core, "measured_error": ge, "wall": 1.0, "encode_s": 0.8,
                            "error": None}}
    rows = [row(0.1, 50, 0.9, 40), row(0.1, 200, 0.5, 90), row(1.0, 25, 1.5, 20)]
    s = ca.summary(rows, [0.1, 1.0])
    # without the skeleton section: the second row is ahead too, the third still above ACL's error
    assert s["per_precision"][0.1]["ahead_core"] == 2 and s["overall"]["ahead_core"] == 2
    assert s["per_precision"][0.1]["core_ratio"] == pytest.approx(0.6)
    assert s["per_precision"][0.1]["ahead"] == 1 and s["per_precision"][0.1]["behind"] == 1
    assert s["per_precision"][0.1]["bytes_ratio"] == pytest.approx(1.0)
    assert s["overall"]["err_over"] == 1 and s["overall"]["ahead"] == 1
    # in-process encode over ACL's compression_time; process wall over process wall
    assert s["overall"]["time_ratio"] == pytest.approx(80.0)
    assert s["overall"]["time_ratio_wall"] == pytest.approx(50.0)
    info = {"when": "d", "cores": 2, "geoanim": "x", "acl_version": "2.1.0", "command": "c",
            "shell": 3.0, "startup": 0.1}
    text = "\n".join(ca.table(rows, [0.1, 1.0], info))
    assert text.count("error above ACL's") == 2          # the flagged row and the closing sentence


def test_missing_configuration_names_the_variable(monkeypatch):
    monkeypatch.delenv(ca.ENV_COMPRESSOR, raising=False)
    with pytest.raises(ca.ConfigError, match=ca.ENV_COMPRESSOR):
        ca.acl_paths()


def _acl_or_skip():
    try:
        return ca.acl_paths()
    except ca.ConfigError as e:
        pytest.skip(f"{e} (set {ca.ENV_COMPRESSOR} and {ca.ENV_SOURCE} to run this test)")


def test_end_to_end_point(tmp_path):
    acl = _acl_or_skip()
    acl["bin_sha"] = ca.file_sha(acl["compressor"])
    dump = ca.build_dump(acl, tmp_path)
    clip = small_clip(frames=40)
    r = ca.run_acl(clip, "small", 0.01, 3.0, acl, dump, tmp_path, verbose=False)
    assert r["bytes"] > 0 and r["compression_time"] > 0
    assert r["measured_error_shell"] == pytest.approx(r["reported_max_error"], rel=1e-3, abs=1e-6)
    assert r["measured_error"] >= r["measured_error_shell"]
    again = ca.run_acl(clip, "small", 0.01, 3.0, acl, dump, tmp_path, verbose=False)
    assert again["cached"] and again["bytes"] == r["bytes"]
    src = tmp_path / "small.bvh"
    src.write_bytes(write_clip(clip, "bvh"))
    ref = ca.read_clip(str(src))
    g = ca.run_geoanim(ref, src, r["measured_error"], 3.0, tmp_path / "small.geoanim", verbose=False)
    assert g["error"] is None and g["bytes"] > 0 and math.isfinite(g["measured_error"])


def test_end_to_end_looping_clip(tmp_path):
    """A clip whose last frame equals its first: ACL stores one sample fewer and a
    looping clip; acl_dump still writes every source frame, the last decoded
    from the first, and the measure still matches ACL's report."""
    acl = _acl_or_skip()
    acl["bin_sha"] = ca.file_sha(acl["compressor"])
    dump = ca.build_dump(acl, tmp_path)
    F = 33
    clip = small_clip(frames=F)
    phase = 2 * np.pi * np.arange(F) / (F - 1)
    rv = np.stack([0.4 * np.sin(phase), 0.2 * np.sin(2 * phase), 0.1 * np.cos(phase) - 0.1], -1)
    rot = clip.rotations.copy()
    rot[:, 1] = qm.from_rotvec(rv)
    rot[-1] = rot[0]
    tra = clip.translations.copy()
    tra[:, 0] = np.stack([5 * np.sin(phase), 90 + np.cos(phase), 0 * phase], -1)
    tra[-1] = tra[0]
    clip = Clip(skeleton=clip.skeleton, fps=clip.fps, rotations=rot, translations=tra)
    r = ca.run_acl(clip, "loop", 0.01, 3.0, acl, dump, tmp_path, verbose=False)
    assert r["looping"] and r["acl_samples"] == F - 1
    assert r["measured_error_shell"] == pytest.approx(r["reported_max_error"], rel=1e-3, abs=1e-6)


def test_point_best_of_repeat(tmp_path):
    """--repeat 2: ACL and geoanim timed twice in turn, each keeping its best, the same bytes."""
    acl = _acl_or_skip()
    acl["bin_sha"] = ca.file_sha(acl["compressor"])
    dump = ca.build_dump(acl, tmp_path)
    clip = small_clip(frames=40)
    src = tmp_path / "small.bvh"
    src.write_bytes(write_clip(clip, "bvh"))
    r = ca.point(("small", src, 0.01, 3.0, acl, dump, tmp_path, 2))
    a, g = r["acl"], r["geoanim"]
    assert g["error"] is None and a["compression_time"] > 0 and g["encode_s"] > 0
    assert "stats_cmd" not in a                  # nothing of the runs' bookkeeping is reported
    once = ca.point(("small", src, 0.01, 3.0, acl, dump, tmp_path, 1))
    assert once["geoanim"]["bytes"] == g["bytes"] and once["acl"]["bytes"] == a["bytes"]
