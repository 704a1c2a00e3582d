"""The geoanim command line: info, encode, decode, eval; flags, output, errors.

Small clips are generated here (``make_bvh``); corpus files are used when the
corpus is present (tests skip otherwise).  Most tests call ``geoanim.cli.main``
in-process (fast); the ones about real streams run a subprocess.
"""

import io
import json
import math

import pytest

from conftest import corpus_dir, corpus_files, run_cli
from geoanim.cli import main
from geoanim.progress import Progress


# ---------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------

def make_bvh(frames: int = 40, joints: int = 4, fps: float = 30.0, phase: float = 0.0) -> bytes:
    """A BVH chain ``Hips -> J1 -> ...`` with smooth motion on every rotation channel.

    The root has 6 channels (position + ZXY rotation), the others 3 rotation channels.
    """
    lines = ["HIERARCHY", "ROOT Hips", "{", "  OFFSET 0.0 0.0 0.0",
             "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for j in range(1, joints):
        ind = "  " * j
        lines += [f"{ind}JOINT J{j}", f"{ind}{{", f"{ind}  OFFSET 0.0 10.0 0.0",
                  f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation"]
    ind = "  " * joints
    lines += [f"{ind}End Site", f"{ind}{{", f"{ind}  OFFSET 0.0 8.0 0.0", f"{ind}}}"]
    for j in range(joints - 1, -1, -1):
        lines.append("  " * j + "}")
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {1.0 / fps:.8f}"]
    for f in range(frames):
        t = f / fps
        vals = [3.0 * math.sin(t + phase), 90.0 + math.cos(2 * t), 20.0 * t]
        for j in range(joints):
            w = 1.0 + 0.3 * j
            vals += [25.0 * math.sin(w * t + phase + j), 15.0 * math.cos(0.7 * w * t + j),
                     10.0 * math.sin(1.3 * w * t + 0.5 * j)]
        lines.append(" ".join(f"{v:.6f}" for v in vals))
    return ("\n".join(lines) + "\n").encode()


@pytest.fixture
def bvh_file(tmp_path):
    p = tmp_path / "walk.bvh"
    p.write_bytes(make_bvh())
    return p


def run(capsysbinary, *args):
    """``geoanim ARGS`` in-process: (status, stdout bytes, stderr text)."""
    rc = main([str(a) for a in args])
    out, err = capsysbinary.readouterr()
    return rc, out, err.decode(errors="replace")


def one_error_line(err: str) -> str:
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _has(module: str) -> bool:
    try:
        __import__(f"geoanim.{module}")
        return True
    except ImportError:
        return False


needs_codec = pytest.mark.skipif(not _has("encoder.encode"), reason="geoanim.encoder.encode not there yet")
needs_gltf = pytest.mark.skipif(not _has("io.gltf"), reason="geoanim.io.gltf not there yet")
needs_eval = pytest.mark.skipif(not _has("evaluate.methods"), reason="geoanim.evaluate.methods not there yet")


# ---------------------------------------------------------------------------
# global flags
# ---------------------------------------------------------------------------

def test_version_and_help(capsysbinary):
    rc, out, err = run(capsysbinary, "--version")
    assert rc == 0 and b"0." in out and err == ""
    for cmd in ("info", "encode", "decode", "eval"):
        rc, out, err = run(capsysbinary, cmd, "--help")
        assert rc == 0 and out.startswith(b"Usage: geoanim " + cmd.encode()), (cmd, out[:80])


def test_usage_errors_exit_2_on_stderr(capsysbinary, bvh_file):
    for args in (("encode", bvh_file), ("encode", bvh_file, "-o"), ("nosuchcommand",),
                 ("encode", bvh_file, "-o", "x.geoanim", "--step", "4", "--rate", "0.5"),
                 ("encode", bvh_file, "-o", "x.geoanim", "--objective", "nope"),
                 ("decode", "x.geoanim", "-o", "-")):
        rc, out, err = run(capsysbinary, *args)
        assert rc == 2, args
        assert out == b"", args
        assert "Error" in err or "error" in err, (args, err)


# ---------------------------------------------------------------------------
# info
# ---------------------------------------------------------------------------

def test_info_generated_bvh_text(capsysbinary, bvh_file):
    rc, out, err = run(capsysbinary, "info", bvh_file)
    assert rc == 0, err
    text = out.decode()
    assert "BVH, 4 joints, 40 frames at 30 fps" in text
    assert "rotation 4, translation 1, scale 0" in text
    assert err == ""


def test_info_json_fields(capsysbinary, tmp_path):
    a, b = tmp_path / "a.bvh", tmp_path / "b.bvh"
    a.write_bytes(make_bvh(frames=25, joints=3, fps=60))
    b.write_bytes(make_bvh(frames=11, joints=5, fps=24))
    rc, out, err = run(capsysbinary, "info", "--json", a, b)
    assert rc == 0, err
    lines = out.decode().splitlines()
    assert len(lines) == 2
    ra, rb = (json.loads(l) for l in lines)
    assert ra["format"] == "bvh" and ra["joints"] == 3 and ra["frames"] == 25
    assert ra["fps"] == pytest.approx(60, rel=1e-6)
    assert ra["duration_s"] == pytest.approx(24 / 60, rel=1e-6)
    assert rb["joints"] == 5 and rb["frames"] == 11 and rb["fps"] == pytest.approx(24, rel=1e-6)
    assert ra["file"] == str(a)
    assert [j["name"] for j in ra["joint_list"]] == ["Hips", "J1", "J2"]
    assert ra["joint_list"][0]["channels"] == ["rotation", "translation"]
    assert ra["joint_list"][1]["channels"] == ["rotation"]
    assert ra["joint_list"][1]["parent"] == "Hips"
    assert ra["joint_list"][0]["bvh_channels"][:3] == ["Xposition", "Yposition", "Zposition"]
    assert ra["channels"] == {"rotation": 3, "translation": 1, "scale": 0}


def test_info_stdin_by_content():
    p = run_cli("info", "--json", "-", input=make_bvh(frames=7, joints=2))
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout)
    assert rec["format"] == "bvh" and rec["frames"] == 7 and rec["joints"] == 2


@pytest.mark.parametrize("path", corpus_files("bvh", "*.bvh")[:4], ids=lambda p: p.name)
def test_info_corpus_bvh(capsysbinary, path):
    corpus_dir("bvh")
    rc, out, err = run(capsysbinary, "info", "--json", path)
    assert rc == 0, err
    rec = json.loads(out)
    assert rec["format"] == "bvh" and rec["joints"] > 1 and rec["frames"] >= 1 and rec["fps"] > 0
    assert len(rec["joint_list"]) == rec["joints"]


def test_info_corpus_walk60_figures(capsysbinary):
    """Figures from the corpus PROVENANCE: walk60.bvh has 20 joints, 182 frames at ~60 fps."""
    d = corpus_dir("bvh")
    rc, out, err = run(capsysbinary, "info", "--json", d / "games-105" / "walk60.bvh")
    assert rc == 0, err
    rec = json.loads(out)
    assert (rec["joints"], rec["frames"]) == (20, 182)
    assert rec["fps"] == pytest.approx(60, abs=0.01)
    assert rec["channels"]["translation"] == 1


@needs_gltf
@pytest.mark.parametrize("rel", ["CesiumMan/glTF-Binary/CesiumMan.glb", "CesiumMan/glTF/CesiumMan.gltf",
                                 "RiggedSimple/glTF-Binary/RiggedSimple.glb"])
def test_info_corpus_gltf(capsysbinary, rel):
    path = corpus_dir("gltf/khronos") / rel
    rc, out, err = run(capsysbinary, "info", "--json", path)
    assert rc == 0, err
    rec = json.loads(out)
    assert rec["format"] == ("glb" if rel.endswith(".glb") else "gltf")
    assert len(rec["animations"]) == 1
    assert rec["frames"] >= 2 and rec["fps"] > 0 and rec["joints"] >= 2
    # PROVENANCE: CesiumMan 2 s long, 19 joints per skin; RiggedSimple 2.0833 s
    want = 2.0 if "Cesium" in rel else 2.0833
    assert rec["animations"][0]["end_s"] == pytest.approx(want, abs=0.01)
    assert rec["duration_s"] == pytest.approx(rec["animations"][0]["duration_s"], abs=0.05)
    rc, out, err = run(capsysbinary, "info", path)
    assert rc == 0 and b"animations: 1" in out


@needs_gltf
def test_info_gltf_several_animations(capsysbinary):
    path = corpus_dir("gltf/khronos") / "InterpolationTest/glTF-Binary/InterpolationTest.glb"
    rc, out, err = run(capsysbinary, "info", "--json", path)
    assert rc == 0, err
    rec = json.loads(out)
    names = [a["name"] for a in rec["animations"]]
    assert len(names) == 9 and "Step Rotation" in names
    rc, out, err = run(capsysbinary, "info", "--json", "--animation", "Linear Rotation", path)
    assert rc == 0, err
    rec = json.loads(out)
    assert rec["animation"] == "Linear Rotation" and rec["animation_index"] == 5
    rc, out, err = run(capsysbinary, "info", "--json", "--animation", "3", path)
    assert rc == 0 and json.loads(out)["animation"] == "Step Rotation"
    rc, out, err = run(capsysbinary, "info", "--animation", "nope", path)
    assert rc == 2 and one_error_line(err).startswith(f"geoanim: error: {path}: ")


# ---------------------------------------------------------------------------
# errors: one line, exit 2, no traceback
# ---------------------------------------------------------------------------

def test_info_missing_file(capsysbinary, tmp_path):
    rc, out, err = run(capsysbinary, "info", tmp_path / "nope.bvh")
    assert rc == 2 and out == b""
    line = one_error_line(err)
    assert line.startswith("geoanim: error: ") and "nope.bvh" in line and "no such file" in line


@pytest.mark.parametrize("content", [b"", b"hello world\n", b"HIERARCHY\nROOT a\n{\n OFFSET 0 0\n",
                                     b"glTF\x02\x00\x00\x00", b"{not json"])
def test_info_bad_content(capsysbinary, tmp_path, content):
    p = tmp_path / "bad.bvh"
    p.write_bytes(content)
    rc, out, err = run(capsysbinary, "info", p)
    assert rc == 2, err
    line = one_error_line(err)
    assert line.startswith(f"geoanim: error: {p}: ")


def test_info_continues_after_a_bad_file(capsysbinary, tmp_path, bvh_file):
    bad = tmp_path / "bad.bvh"
    bad.write_bytes(b"garbage")
    rc, out, err = run(capsysbinary, "info", "--json", bad, bvh_file)
    assert rc == 2
    assert json.loads(out)["frames"] == 40
    assert one_error_line(err).startswith(f"geoanim: error: {bad}")


@pytest.mark.parametrize("path", corpus_files("odd", "test-invalid-*.bvh", "test-empty.bvh"),
                         ids=lambda p: p.name)
def test_info_corpus_odd_files_never_crash(capsysbinary, path):
    corpus_dir("odd")
    rc, out, err = run(capsysbinary, "info", path)
    assert rc in (0, 2), err
    assert "Traceback" not in err and "internal error" not in err
    if rc == 2:
        assert one_error_line(err).startswith(f"geoanim: error: {path}: ")
    else:
        assert out.startswith(str(path).encode())


def test_quiet_keeps_errors(capsysbinary, tmp_path):
    rc, out, err = run(capsysbinary, "-q", "info", tmp_path / "nope.bvh")
    assert rc == 2 and "no such file" in err


# ---------------------------------------------------------------------------
# encode / decode / eval end to end
# ---------------------------------------------------------------------------

@needs_codec
def test_encode_decode_roundtrip(capsysbinary, tmp_path, bvh_file):
    out = tmp_path / "walk.geoanim"
    rc, so, err = run(capsysbinary, "encode", bvh_file, "-o", out, "--step", "4")
    assert rc == 0, err
    assert so == b""                               # summaries go to stderr
    assert out.read_bytes().startswith(b"GEOANIM\x00")
    line = one_error_line(err)                     # exactly one summary line
    assert line.startswith(f"{bvh_file} -> {out}: 4 bones, 40 -> ")
    assert " B (" in line and "deg smooth (slerp" in line     # the default mode (issue 10)
    back = tmp_path / "back.bvh"
    rc, so, err = run(capsysbinary, "decode", out, "-o", back)
    assert rc == 0, err
    rc, so, err = run(capsysbinary, "info", "--json", back)
    rec = json.loads(so)
    assert (rec["joints"], rec["frames"]) == (4, 40)
    assert rec["fps"] == pytest.approx(30, rel=1e-6)


@needs_codec
def test_encode_deterministic_and_flags(capsysbinary, tmp_path, bvh_file):
    a, b, c = tmp_path / "a.geoanim", tmp_path / "b.geoanim", tmp_path / "c.geoanim"
    for o in (a, b):
        rc, _, err = run(capsysbinary, "-q", "encode", bvh_file, "-o", o, "--step", "5")
        assert rc == 0 and err == "", err
    assert a.read_bytes() == b.read_bytes()
    rc, _, err = run(capsysbinary, "encode", bvh_file, "-o", c, "--step", "2", "--bits", "12", "-q")
    assert rc == 0, err
    assert c.read_bytes() != a.read_bytes()


@needs_codec
def test_encode_json_report(capsysbinary, tmp_path, bvh_file):
    out = tmp_path / "w.geoanim"
    rc, so, err = run(capsysbinary, "encode", bvh_file, "-o", out, "--json", "--step", "4",
                      "--objective", "rot")
    assert rc == 0, err
    rec = json.loads(so)
    assert rec["input"] == str(bvh_file) and rec["output"] == str(out)
    assert rec["source_bytes"] == bvh_file.stat().st_size
    assert rec["bones"] == 4 and rec["frames"] == 40
    assert rec["bytes"] == out.stat().st_size
    assert rec["objective"] == "rot"
    assert "q_rot_deg" in rec["decoded"] and "q_rot_deg" in rec["slerp"]


@needs_codec
def test_info_geoanim(capsysbinary, tmp_path, bvh_file):
    out = tmp_path / "w.geoanim"
    assert run(capsysbinary, "-q", "encode", bvh_file, "-o", out)[0] == 0
    rc, so, err = run(capsysbinary, "info", "--json", out)
    assert rc == 0, err
    rec = json.loads(so)
    assert rec["format"] == "geoanim" and rec["joints"] == 4 and rec["frames"] == 40
    rc, so, err = run(capsysbinary, "info", out)
    assert rc == 0 and b"geoanim, 4 joints, 40 frames" in so


@needs_codec
def test_decode_metric_and_format(capsysbinary, tmp_path, bvh_file):
    enc = tmp_path / "w.geoanim"
    assert run(capsysbinary, "-q", "encode", bvh_file, "-o", enc, "--step", "8")[0] == 0
    a, b = tmp_path / "fit.bvh", tmp_path / "slerp.bvh"
    assert run(capsysbinary, "-q", "decode", enc, "-o", a)[0] == 0
    rc, _, err = run(capsysbinary, "-q", "decode", enc, "-o", b, "--metric", "1,1,left")
    assert rc == 0, err
    assert a.read_bytes().startswith(b"HIERARCHY") and b.read_bytes().startswith(b"HIERARCHY")
    rc, _, err = run(capsysbinary, "decode", enc, "-o", tmp_path / "x.bvh", "--metric", "1,2")
    assert rc == 2 and "BETA,GAMMA,SIDE" in err
    rc, _, err = run(capsysbinary, "decode", enc, "-o", tmp_path / "x.txt")
    assert rc == 2 and "format" in err


@needs_codec
@needs_gltf
def test_decode_to_glb(capsysbinary, tmp_path, bvh_file):
    enc = tmp_path / "w.geoanim"
    assert run(capsysbinary, "-q", "encode", bvh_file, "-o", enc)[0] == 0
    rc, _, err = run(capsysbinary, "-q", "decode", enc, "-o", tmp_path / "w.glb")
    assert rc == 0, err
    assert (tmp_path / "w.glb").read_bytes()[:4] == b"glTF"
    rc, so, err = run(capsysbinary, "info", "--json", tmp_path / "w.glb")
    assert rc == 0, err
    assert json.loads(so)["frames"] == 40
    # a generated .gltf (JSON, buffers embedded or beside it), also by content from a BVH
    rc, _, err = run(capsysbinary, "-q", "decode", bvh_file, "-o", tmp_path / "conv.gltf")
    assert rc == 0, err
    rc, so, err = run(capsysbinary, "info", "--json", tmp_path / "conv.gltf")
    assert rc == 0, err
    rec = json.loads(so)
    assert rec["format"] == "gltf" and rec["joints"] == 4 and rec["frames"] == 40
    assert len(rec["animations"]) == 1 and rec["animations"][0]["duration_s"] == pytest.approx(39 / 30)


@needs_eval
def test_eval_outputs(capsysbinary, tmp_path, bvh_file):
    other = tmp_path / "run.bvh"
    other.write_bytes(make_bvh(frames=30, joints=3, phase=1.0))
    rc, so, err = run(capsysbinary, "eval", bvh_file, "--step", "4", "--methods", "slerp,squad")
    assert rc == 0, err
    assert b"slerp" in so and b"squad" in so
    rc, so, err = run(capsysbinary, "eval", bvh_file, other, "--step", "4", "--methods",
                      "slerp,squad", "--json")
    assert rc == 0, err
    lines = so.decode().splitlines()
    assert len(lines) == 3
    objs = [json.loads(l) for l in lines]
    assert "aggregate" in objs[-1] and "aggregate" not in objs[0]
    rc, so, err = run(capsysbinary, "eval", bvh_file, "--step", "4", "--methods", "slerp", "--csv")
    assert rc == 0, err
    rows = so.decode().splitlines()
    assert len(rows) == 2 and rows[0].split(",")[:2] == ["clip", "frames"] and "method" in rows[0]
    # several rates: one block of rows per rate; a fixed-metric method keeps its commas
    rc, so, err = run(capsysbinary, "eval", bvh_file, "--rate", "0.25,0.5", "--methods",
                      "slerp,geodesic:1,1,left", "--json")
    assert rc == 0, err
    rows = json.loads(so)["results"]
    assert sorted({r["keyset"] for r in rows}) == ["rate 0.25", "rate 0.5"]
    assert {r["method"] for r in rows} == {"slerp", "geodesic:1,1,left"}
    # SLERP and the bi-invariant geodesic are the same curve
    for r in rows:
        twin = [x for x in rows if x["keyset"] == r["keyset"] and x is not r][0]
        assert r["q_rot_deg"] == pytest.approx(twin["q_rot_deg"], rel=1e-6, abs=1e-9)
    rc, so, err = run(capsysbinary, "eval", bvh_file, "--methods", "nope")
    assert rc == 2 and one_error_line(err).startswith(f"geoanim: error: {bvh_file}: ")


@needs_eval
@needs_codec
def test_eval_against_container_and_plot(capsysbinary, tmp_path, bvh_file):
    pytest.importorskip("matplotlib")
    enc = tmp_path / "w.geoanim"
    assert run(capsysbinary, "-q", "encode", bvh_file, "-o", enc, "--step", "4")[0] == 0
    png = tmp_path / "w.png"
    rc, so, err = run(capsysbinary, "eval", bvh_file, "--step", "4", "--methods", "slerp",
                      "--against", enc, "--plot", png, "--json")
    assert rc == 0, err
    rows = json.loads(so)["results"]
    cont = [r for r in rows if r["method"] == "container"]
    assert len(cont) == 1 and cont[0]["bytes"] == enc.stat().st_size
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc, so, err = run(capsysbinary, "eval", bvh_file, bvh_file, "--against", enc)
    assert rc == 2 and "one input" in err


@needs_codec
@needs_gltf
def test_encode_gltf_animation_by_name_and_index(capsysbinary, tmp_path):
    src = corpus_dir("gltf/khronos") / "InterpolationTest/glTF-Binary/InterpolationTest.glb"
    a, b = tmp_path / "a.geoanim", tmp_path / "b.geoanim"
    rc, _, err = run(capsysbinary, "-q", "encode", src, "-o", a, "--animation", "Linear Rotation")
    assert rc == 0, err
    rc, _, err = run(capsysbinary, "-q", "encode", src, "-o", b, "--animation", "5")
    assert rc == 0, err
    assert a.read_bytes() == b.read_bytes()               # index 5 is "Linear Rotation"
    rc, _, err = run(capsysbinary, "encode", src, "-o", tmp_path / "c.geoanim", "--animation", "nope")
    assert rc == 2 and one_error_line(err).startswith(f"geoanim: error: {src}: ")
    assert not (tmp_path / "c.geoanim").exists()


# ---------------------------------------------------------------------------
# progress bar
# ---------------------------------------------------------------------------

class _Tty(io.StringIO):
    def __init__(self, tty):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


def test_progress_only_on_a_terminal():
    s = _Tty(False)
    with Progress("work", total=10, stream=s, delay=0) as p:
        for i in range(10):
            p(i + 1)
    assert s.getvalue() == ""
    s = _Tty(True)
    p = Progress("work", total=4, stream=s, delay=0)
    p.interval = 0
    p(2)
    assert "\r" in s.getvalue() and "work" in s.getvalue() and "2/4" in s.getvalue()
    p.close()
    assert s.getvalue().endswith("\r\x1b[K")        # the line is erased at the end


def test_progress_waits_before_showing():
    s = _Tty(True)
    p = Progress("work", total=4, stream=s, delay=60)
    p(1)
    p.advance()
    p.close()
    assert s.getvalue() == ""


# ---------------------------------------------------------------------------
# internal errors: exit 1, one line; the traceback only with --debug
# ---------------------------------------------------------------------------

def _broken_reader(*a, **k):
    raise RuntimeError("simulated bug")


@pytest.mark.parametrize("cmd", ["info", "encode", "decode", "eval"])
def test_internal_error_one_line_exit_1(capsysbinary, monkeypatch, tmp_path, bvh_file, cmd):
    import geoanim.io.formats
    monkeypatch.setattr(geoanim.io.formats, "read_clip", _broken_reader)
    if cmd in ("info", "eval"):
        import geoanim.cli
        monkeypatch.setattr(geoanim.cli, "_info_record", _broken_reader, raising=True)
    extra = ["-o", tmp_path / "o.bvh"] if cmd in ("encode", "decode") else []
    if cmd == "encode":
        extra = ["-o", tmp_path / "o.geoanim"]
    rc, out, err = run(capsysbinary, cmd, bvh_file, *extra)
    assert rc == 1, err
    line = one_error_line(err)
    assert line.startswith("geoanim: internal error: ") and "simulated bug" in line
    assert "--debug" in line
    rc, out, err = run(capsysbinary, "--debug", cmd, bvh_file, *extra)
    assert rc == 1
    assert "Traceback" in err and "RuntimeError: simulated bug" in err
    assert not (tmp_path / "o.bvh").exists() and not (tmp_path / "o.geoanim").exists()
