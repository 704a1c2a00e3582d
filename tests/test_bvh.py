"""BVH reader/writer: corpus round trips, independent checks of the channel and
position conventions, robust reading of odd but valid files, and the odd corpus
through the CLI."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoanim.core import quaternion as qm
from geoanim.io.bvh import read_bvh, write_bvh
from geoanim.clip import Clip, Skeleton
from geoanim.errors import GeoanimError, set_quiet
from geoanim.io.formats import read_clip
from geoanim.core.kinematics import forward

from conftest import corpus_dir, corpus_files, run_cli

CORPUS_BVH = corpus_files("bvh", "*.bvh")
ODD_BVH = corpus_files("odd", "*.bvh")


@pytest.fixture(autouse=True)
def _quiet():
    set_quiet(True)
    yield
    set_quiet(False)


def _ids(paths):
    return [f"{p.parent.name}/{p.name}" for p in paths]


def _assert_same_clip(a: Clip, b: Clip, rot_deg=1e-6, trans_rel=1e-6):
    assert a.skeleton.names == b.skeleton.names
    assert np.array_equal(a.skeleton.parents, b.skeleton.parents)
    assert a.frames == b.frames
    h = a.skeleton.height()
    if a.frames:
        ang = np.degrees(qm.angle(a.rotations, b.rotations))
        assert ang.max() <= rot_deg, f"rotation differs by {ang.max()} degrees"
        dt = np.abs(a.translations - b.translations).max()
        assert dt <= trans_rel * h, f"translation differs by {dt} (height {h})"
    assert np.abs(a.skeleton.offsets - b.skeleton.offsets).max() <= trans_rel * h
    assert abs(a.fps / b.fps - 1) <= 1e-9


# ---------------------------------------------------------------------------
# corpus round trips
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("path", CORPUS_BVH, ids=_ids(CORPUS_BVH))
def test_corpus_round_trip(path):
    corpus_dir("bvh")
    clip = read_bvh(path.read_bytes(), str(path))
    assert clip.source_format == "bvh"
    assert clip.name == path.stem
    assert clip.frames > 0 and clip.joints > 1
    out = write_bvh(clip)
    assert b"\r" not in out
    assert write_bvh(clip) == out  # deterministic
    back = read_bvh(out, "back.bvh")
    _assert_same_clip(clip, back)
    assert back.skeleton.bvh_channels == clip.skeleton.bvh_channels
    assert back.extra["bvh_rotation_orders"] == clip.extra["bvh_rotation_orders"]


@pytest.mark.parametrize("path", CORPUS_BVH[::3], ids=_ids(CORPUS_BVH[::3]))
def test_corpus_round_trip_recomputed_euler(path):
    """Without the stored Euler angles the writer converts quaternions (to_euler +
    unwrap); with no bvh_channels it uses its default layout.  Both round trip."""
    corpus_dir("bvh")
    clip = read_bvh(path.read_bytes(), str(path))
    clip = clip.copy_with(rotations=clip.rotations[:200], translations=clip.translations[:200],
                          extra={})
    back = read_bvh(write_bvh(clip), "x.bvh")
    _assert_same_clip(clip, back)
    assert back.skeleton.bvh_channels == clip.skeleton.bvh_channels
    sk = clip.skeleton
    plain = clip.copy_with(skeleton=Skeleton(names=sk.names, parents=sk.parents, offsets=sk.offsets,
                                             end_sites=sk.end_sites))
    back = read_bvh(write_bvh(plain), "y.bvh")
    _assert_same_clip(clip, back)
    assert back.skeleton.bvh_channels[0] == ("Xposition", "Yposition", "Zposition",
                                             "Zrotation", "Yrotation", "Xrotation")
    assert back.skeleton.bvh_channels[1] == ("Zrotation", "Yrotation", "Xrotation")
    # Euler curves written by the converter are continuous (unwrapped)
    e = back.extra["bvh_euler_deg"]
    assert np.abs(np.diff(e, axis=0)).max() < 180


def test_corpus_boxing_extra_line_warns(capsys):
    """Boxing_Toes declares 3069 frames and holds 3070: accepted with a warning,
    the declared count is used."""
    path = corpus_dir("bvh") / "assimp" / "Boxing_Toes.bvh"
    if not path.exists():
        pytest.skip("Boxing_Toes.bvh not in the corpus")
    set_quiet(False)
    clip = read_bvh(path.read_bytes(), str(path))
    assert clip.frames == 3069
    assert "3070" in capsys.readouterr().err


def test_corpus_fps_and_mixed_orders():
    d = corpus_dir("bvh")
    p = d / "animated-drawings" / "fair1_jumping.bvh"
    if not p.exists():
        pytest.skip("fair1_jumping.bvh not in the corpus")
    clip = read_bvh(p.read_bytes(), str(p))
    assert clip.fps == pytest.approx(1 / 0.008342, rel=1e-12)
    orders = clip.extra["bvh_rotation_orders"]
    assert set(orders) == {"XYZ", "YXZ"}


# ---------------------------------------------------------------------------
# independent checks
# ---------------------------------------------------------------------------

TINY = b"""HIERARCHY
ROOT Hips
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    JOINT Head
    {
      OFFSET 0 5 0
      CHANNELS 3 Yrotation Zrotation Xrotation
      End Site
      {
        OFFSET 0 2 0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 0 0 0 0 0 0 0 0 0 0 0
5 6 7 30 -20 45 10 80 -33 -120 15 60
"""


def test_tiny_angles_against_scipy():
    clip = read_bvh(TINY, "tiny.bvh")
    assert clip.skeleton.names == ["Hips", "Chest", "Head"]
    assert list(clip.skeleton.parents) == [-1, 0, 1]
    assert clip.fps == pytest.approx(25.0)
    assert clip.name == "tiny"
    assert clip.skeleton.bvh_channels[2] == ("Yrotation", "Zrotation", "Xrotation")
    assert clip.extra["bvh_rotation_orders"] == ["ZXY", "XYZ", "YZX"]
    assert np.allclose(clip.skeleton.end_sites[2], [0, 2, 0]) and clip.skeleton.end_sites[0] is None
    # scipy: uppercase = intrinsic, so "ZXY" is Rz @ Rx @ Ry
    expect = [Rotation.from_euler("ZXY", [30, -20, 45], degrees=True),
              Rotation.from_euler("XYZ", [10, 80, -33], degrees=True),
              Rotation.from_euler("YZX", [-120, 15, 60], degrees=True)]
    for j, r in enumerate(expect):
        got = qm.to_scipy(clip.rotations[1, j])
        assert np.allclose(got.as_matrix(), r.as_matrix(), atol=1e-12)
    # and the explicit matrix product for the root
    def R(axis, deg):
        return Rotation.from_euler(axis.lower(), deg, degrees=True).as_matrix()
    m = R("Z", 30) @ R("X", -20) @ R("Y", 45)
    assert np.allclose(qm.to_matrix(clip.rotations[1, 0]), m, atol=1e-12)
    assert np.allclose(clip.rotations[0], [1, 0, 0, 0])
    # raw Euler values in channel order
    assert np.allclose(clip.extra["bvh_euler_deg"][1, 2], [-120, 15, 60])
    # root position channels replace the OFFSET (Blender convention)
    assert np.allclose(clip.translations[1, 0], [5, 6, 7])
    assert np.allclose(clip.translations[0, 0], [0, 0, 0])
    assert np.allclose(clip.translations[:, 1], [0, 10, 0])
    assert list(clip.animated_translation) == [True, False, False]
    assert list(clip.animated_rotation) == [True, True, True]


def test_forward_kinematics_hand_computed():
    """3-joint chain: root at channel position, 90 degrees about Z at the root,
    90 degrees about X at the chest."""
    data = b"""HIERARCHY
ROOT A
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT B
  {
    OFFSET 0 1 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT C
    {
      OFFSET 0 0 2
      CHANNELS 3 Zrotation Yrotation Xrotation
      End Site
      {
        OFFSET 1 0 0
      }
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.1
10 0 0 90 0 0 0 0 90 0 0 0
"""
    clip = read_bvh(data, "chain.bvh")
    pos, rot, _ = clip.world()
    # A at (10,0,0).  Rz(90) maps B's offset (0,1,0) to (-1,0,0): B at (9,0,0).
    # B's world rotation Rz(90) Rx(90) maps C's offset (0,0,2): Rx(90)(0,0,2) = (0,-2,0),
    # then Rz(90)(0,-2,0) = (2,0,0): C at (11,0,0).
    assert np.allclose(pos[0], [[10, 0, 0], [9, 0, 0], [11, 0, 0]], atol=1e-12)
    pos2, _, _ = forward(clip.skeleton.parents, clip.rotations, clip.translations)
    assert np.allclose(pos, pos2)
    # End Site of C, C's world rotation is Rz(90) Rx(90): (1,0,0) -> (0,1,0)
    tip = pos[0, 2] + qm.rotate(rot[0, 2], clip.skeleton.end_sites[2])
    assert np.allclose(tip, [11, 1, 0], atol=1e-12)


def test_position_channels_on_non_root_replace_offset():
    """As in Blender's importer: a joint's position channels are its local
    translation; an absent component is 0, not the OFFSET's."""
    data = b"""HIERARCHY
ROOT R
{
  OFFSET 0 0 0
  CHANNELS 3 Xposition Yposition Zposition
  JOINT S
  {
    OFFSET 4 5 6
    CHANNELS 4 Yposition Zrotation Xposition Yrotation
    End Site
    {
      OFFSET 0 1 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.5
1 2 3 7 90 8 0
"""
    clip = read_bvh(data, "p.bvh")
    assert np.allclose(clip.translations[0, 1], [8, 7, 0])
    assert clip.extra["bvh_rotation_orders"] == ["XYZ", "ZYX"]
    assert np.allclose(clip.extra["bvh_euler_deg"][0, 1], [90, 0, 0])
    assert np.allclose(qm.to_matrix(clip.rotations[0, 1]),
                       Rotation.from_euler("z", 90, degrees=True).as_matrix())
    assert not clip.animated_rotation[0] and clip.animated_translation.all()
    pos, _, _ = clip.world()
    assert np.allclose(pos[0, 1], [9, 9, 3])
    back = read_bvh(write_bvh(clip), "p2.bvh")
    assert back.skeleton.bvh_channels == clip.skeleton.bvh_channels
    _assert_same_clip(clip, back)


def test_channels_after_children_keep_file_order():
    """Motion columns follow the order of the CHANNELS lines in the file (as in
    Blender's importer), even when a joint's CHANNELS come after its children."""
    data = b"""HIERARCHY
ROOT R
{
  OFFSET 0 0 0
  JOINT S
  {
    CHANNELS 1 Xrotation
    OFFSET 0 1 0
    End Site
    {
      OFFSET 0 1 0
    }
  }
  CHANNELS 1 Zrotation
}
MOTION
Frames: 1
Frame Time: 1
10 20
"""
    clip = read_bvh(data, "o.bvh")
    e = clip.extra["bvh_euler_deg"][0]
    assert e[1, 0] == 10 and e[0, 0] == 20
    back = read_bvh(write_bvh(clip), "o2.bvh")
    _assert_same_clip(clip, back)


def test_writer_adds_missing_axes():
    """A joint with a single rotation channel gets the other axes when the clip
    rotates about them; a joint without position channels gets them when its
    translation differs from the OFFSET."""
    data = b"""HIERARCHY
ROOT R
{
  OFFSET 0 0 0
  CHANNELS 1 Zrotation
  JOINT S
  {
    OFFSET 0 1 0
    End Site
    {
      OFFSET 0 1 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
10
20
"""
    clip = read_bvh(data, "z.bvh")
    assert clip.extra["bvh_rotation_orders"] == ["ZXY", "XYZ"]
    assert clip.skeleton.bvh_channels == [("Zrotation",), ()]
    # unchanged clip: layout kept
    same = read_bvh(write_bvh(clip), "z2.bvh")
    assert same.skeleton.bvh_channels == clip.skeleton.bvh_channels
    _assert_same_clip(clip, same)
    rot = clip.rotations.copy()
    rot[:, 0] = qm.from_euler("ZXY", np.array([[10, 5, 0], [20, 0, -7]]))
    rot[:, 1] = qm.from_euler("XYZ", np.array([[0, 0, 3], [0, 0, 0]]))
    tr = clip.translations.copy()
    tr[1, 1] = [0, 2, 0]
    edited = clip.copy_with(rotations=rot, translations=tr, extra={})
    back = read_bvh(write_bvh(edited), "z3.bvh")
    assert back.skeleton.bvh_channels == [
        ("Zrotation", "Xrotation", "Yrotation"),
        ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")]
    _assert_same_clip(edited, back)


def test_writer_from_non_bvh_clip_end_sites_and_names():
    """A glTF-like clip: default layout, leaf End Sites continue the bone, odd names."""
    sk = Skeleton(names=["root node", "child{1}", ""], parents=[-1, 0, 1],
                  offsets=[[0, 0, 0], [0, 2, 0], [0, 0, 4]])
    F = 5
    rng = np.random.default_rng(1)
    rot = qm.normalize(rng.normal(size=(F, 3, 4)))
    tr = np.broadcast_to(sk.offsets, (F, 3, 3)).copy()
    tr[:, 0] = rng.normal(size=(F, 3))
    clip = Clip(skeleton=sk, fps=24.0, rotations=rot, translations=tr,
                animated_translation=[True, False, False], source_format="gltf")
    text = write_bvh(clip)
    back = read_bvh(text, "g.bvh")
    assert back.skeleton.names == ["root_node", "child_1_", "joint2"]
    assert back.fps == 24.0
    assert back.skeleton.bvh_channels == [
        ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"),
        ("Zrotation", "Yrotation", "Xrotation"), ("Zrotation", "Yrotation", "Xrotation")]
    assert np.allclose(back.skeleton.end_sites[2], [0, 0, 1])
    ang = np.degrees(qm.angle(back.rotations, clip.rotations)).max()
    assert ang < 1e-6
    assert np.abs(back.translations - clip.translations).max() < 1e-9


def test_writer_depth_first_order_and_multiple_roots():
    # parents before children but not depth-first; two roots
    sk = Skeleton(names=["a", "b", "a1", "b1", "a2"], parents=[-1, -1, 0, 1, 0],
                  offsets=np.arange(15.0).reshape(5, 3))
    F = 3
    rot = qm.from_euler("ZYX", np.arange(F * 5 * 3, dtype=float).reshape(F, 5, 3))
    tr = np.broadcast_to(sk.offsets, (F, 5, 3)).copy()
    clip = Clip(skeleton=sk, fps=10.0, rotations=rot, translations=tr)
    back = read_bvh(write_bvh(clip), "m.bvh")
    assert back.skeleton.names == ["a", "a1", "a2", "b", "b1"]
    perm = [0, 2, 4, 1, 3]
    assert np.degrees(qm.angle(back.rotations, rot[:, perm])).max() < 1e-6
    assert np.allclose(back.translations, tr[:, perm])


def test_frame_time_digits_and_write_format():
    clip = read_bvh(TINY.replace(b"0.04", b"0.008342"), "t.bvh")
    text = write_bvh(clip).decode()
    assert "\nFrame Time: 0.008342\n" in text
    assert text.startswith("HIERARCHY\nROOT Hips\n{\n")
    assert read_bvh(text.encode(), "t").fps == 1 / 0.008342
    for fps in (60.0, 119.875, 29.97, 1 / 0.0083333):
        c = clip.copy_with(fps=fps)
        assert read_bvh(write_bvh(c), "f").fps == pytest.approx(fps, rel=1e-11)


# ---------------------------------------------------------------------------
# robust reading of valid but odd files
# ---------------------------------------------------------------------------


def _simple(frames_line=b"Frames: 2", time_line=b"Frame Time: 0.5", data=b"1 2 3 4 5 6\n7 8 9 10 11 12\n",
            root=b"ROOT Hips", channels=b"CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"):
    return (b"HIERARCHY\n" + root + b"\n{\n\tOFFSET 0 0 0\n\t" + channels +
            b"\n\tEnd Site\n\t{\n\t\tOFFSET 0 1 0\n\t}\n}\nMOTION\n" + frames_line + b"\n" +
            time_line + b"\n" + data)


@pytest.mark.parametrize("variant", ["lf", "crlf", "cr", "tabs", "lower", "oneline"])
def test_whitespace_and_case_variants(variant):
    base = _simple()
    ref = read_bvh(base, "a.bvh")
    if variant == "crlf":
        data = base.replace(b"\n", b"\r\n")
    elif variant == "cr":
        data = base.replace(b"\n", b"\r")
    elif variant == "tabs":
        data = base.replace(b" ", b" \t  ")
    elif variant == "lower":
        data = base.lower().replace(b"hips", b"Hips")
    elif variant == "oneline":
        data = b" ".join(base.split())
    else:
        data = base
    clip = read_bvh(data, "a.bvh")
    _assert_same_clip(ref, clip, rot_deg=1e-12, trans_rel=0)
    assert clip.skeleton.bvh_channels == ref.skeleton.bvh_channels
    assert clip.skeleton.bvh_channels[0][0] == "Xposition"


def test_wrapped_lines_numbers_and_fps():
    data = _simple(time_line=b"Frame Time:\t0.0083420", data=b"1 2 3\n4 5 6 7\n8 9 10 11 12\n")
    clip = read_bvh(data, "w.bvh")
    assert clip.frames == 2
    assert np.allclose(clip.translations[1, 0], [7, 8, 9])
    assert clip.fps == pytest.approx(119.875, abs=0.001)
    clip = read_bvh(_simple(data=b"1e-05 -0 +2.5E+1 .5 5. -0.0\n1 1 1 1 1 1"), "n.bvh")
    assert np.allclose(clip.translations[0, 0], [1e-5, 0, 25])
    assert np.allclose(clip.extra["bvh_euler_deg"][0, 0], [0.5, 5, 0])


def test_single_and_zero_frames():
    one = read_bvh(_simple(frames_line=b"Frames: 1", data=b"1 2 3 4 5 6"), "o.bvh")
    assert one.frames == 1
    zero = read_bvh(_simple(frames_line=b"Frames: 0", data=b""), "z.bvh")
    assert zero.frames == 0 and zero.joints == 1
    assert zero.rotations.shape == (0, 1, 4)
    back = read_bvh(write_bvh(zero), "z2.bvh")
    assert back.frames == 0 and back.skeleton.bvh_channels == zero.skeleton.bvh_channels


def test_odd_names():
    data = _simple(root=b"ROOT Left Upper  Arm:1 \xc3\xa9")
    clip = read_bvh(data, "n.bvh")
    assert clip.skeleton.names == ["Left_Upper_Arm:1_\u00e9"]
    back = read_bvh(write_bvh(clip), "n2.bvh")
    assert back.skeleton.names == clip.skeleton.names
    latin = read_bvh(_simple(root=b"ROOT caf\xe9"), "l.bvh")
    assert latin.skeleton.names == ["caf\u00e9"]
    brace = read_bvh(_simple(root=b"ROOT Hips{").replace(b"\n{\n\tOFFSET", b"\n\tOFFSET", 1), "b.bvh")
    assert brace.skeleton.names == ["Hips"]
    # words that spell keywords belong to the name (it runs to the end of the line or the brace)
    for words, want in ((b"Hips root", "Hips_root"), (b"Spine End", "Spine_End"),
                        (b"Offset Joint Channels", "Offset_Joint_Channels")):
        kw = read_bvh(_simple(root=b"ROOT " + words), "k.bvh")
        assert kw.skeleton.names == [want]
        assert read_bvh(write_bvh(kw), "k2.bvh").skeleton.names == [want]


def test_several_end_sites_keep_first():
    data = _simple().replace(b"\t}\n}\nMOTION", b"\t}\n\tEnd Site\n\t{\n\t\tOFFSET 9 9 9\n\t}\n}\nMOTION")
    clip = read_bvh(data, "e.bvh")
    assert np.allclose(clip.skeleton.end_sites[0], [0, 1, 0])


@pytest.mark.parametrize("declared,present,ok", [(300, 301, True), (300, 297, True),
                                                 (300, 304, False), (50, 51, False),
                                                 (100, 99, True), (3, 2, False)])
def test_frame_count_tolerance(declared, present, ok):
    rows = b"\n".join(b"%d 0 0 0 0 0" % i for i in range(present))
    data = _simple(frames_line=b"Frames: %d" % declared, data=rows)
    if ok:
        clip = read_bvh(data, "c.bvh")
        assert clip.frames == min(declared, present)
        assert clip.translations[-1, 0, 0] == min(declared, present) - 1
    else:
        with pytest.raises(GeoanimError, match="Frames"):
            read_bvh(data, "c.bvh")


def test_deep_hierarchy_reads_and_writes():
    depth = 3000
    parts = [b"HIERARCHY\n"]
    for i in range(depth):
        parts.append(b"%s j%d\n{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation\n" % (b"ROOT" if i == 0 else b"JOINT", i))
    parts.append(b"End Site\n{\nOFFSET 0 1 0\n}\n")
    parts.append(b"}\n" * depth)
    parts.append(b"MOTION\nFrames: 2\nFrame Time: 0.1\n" + b" ".join([b"1"] * depth) + b"\n"
                 + b" ".join([b"2"] * depth) + b"\n")
    clip = read_bvh(b"".join(parts), "deep.bvh")
    assert clip.joints == depth and clip.skeleton.parents[-1] == depth - 2
    back = read_bvh(write_bvh(clip), "deep2.bvh")
    assert back.joints == depth
    assert np.allclose(back.extra["bvh_euler_deg"][1, :, 0], 2)


# ---------------------------------------------------------------------------
# the odd corpus: read_clip and the CLI
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("path", ODD_BVH, ids=_ids(ODD_BVH))
def test_odd_corpus(path):
    corpus_dir("odd")
    if _invalid(path):
        with pytest.raises(GeoanimError) as e:
            read_clip(str(path))
        msg = str(e.value)
        assert "\n" not in msg and str(path) in msg
    else:
        clip = read_clip(str(path))
        assert clip.joints >= 2 and clip.frames >= 1
        back = read_bvh(write_bvh(clip), "x")
        _assert_same_clip(clip, back)


def _invalid(path):
    return path.name.startswith("test-invalid") or path.name == "test-empty.bvh"


def test_odd_corpus_cli():
    """All odd files in one ``geoanim info`` run (one error line per bad file, no
    traceback), then single-file runs of a few for their exit status."""
    d = corpus_dir("odd")
    files = sorted(d.rglob("*.bvh"))
    assert files
    p = run_cli("info", *files)
    err = p.stderr.decode(errors="replace")
    out = p.stdout.decode(errors="replace")
    assert "Traceback" not in err, err
    lines = err.splitlines()
    bad = [f for f in files if _invalid(f)]
    assert p.returncode == (2 if bad else 0)
    assert len(lines) == len(bad), err
    for f, line in zip(bad, lines):
        assert line.startswith(f"geoanim: error: {f}: "), line
    for f in files:
        if not _invalid(f):
            assert f"{f}: BVH" in out
    picks = [f for f in files if not _invalid(f)][:1] + bad[:1] + bad[-1:]
    for path in picks:
        p = run_cli("info", path)
        err = p.stderr.decode(errors="replace")
        assert "Traceback" not in err, err
        if _invalid(path):
            assert p.returncode == 2, (path, p.returncode, err)
            lines = err.splitlines()
            assert len(lines) == 1 and lines[0].startswith("geoanim: error: "), err
        else:
            assert p.returncode == 0, (path, err)
            assert b"BVH" in p.stdout
