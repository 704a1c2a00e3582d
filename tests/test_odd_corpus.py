"""Every file of ``$GEOANIM_CORPUS/odd`` through ``geoanim encode`` and ``geoanim decode``.

``tests/test_bvh.py`` and ``tests/test_gltf_bad_input.py`` already walk the odd BVH and
glTF files through ``read_clip`` and ``geoanim info`` (which writes nothing).  What is
checked here is the rest of issue 7 for commands that *write*: each file -- including
the LICENSE and ``.report.json`` files lying in the folder -- is either converted, or
refused with exit status 2 and exactly one line ``geoanim: error: <path>: ...``, no
traceback, and no output file (nor temporary file) is left behind for it.
"""

from __future__ import annotations

import os

import pytest

from conftest import CORPUS, corpus_dir, run_cli
from geoanim.cli import main

# files that must be read (the others may be read or refused, see below)
MUST_READ = {"test.bvh", "test_simple.bvh", "test_mocapbank_LF.bvh", "rest.bvh", "valid.gltf",
             "custom_property.gltf", "sampler_input_no_bounds.gltf"}


def odd_files():
    d = CORPUS / "odd"
    return sorted(p for p in d.rglob("*") if p.is_file()) if d.is_dir() else []


def must_refuse(p) -> bool:
    """Broken on purpose: DALi's invalid BVH files, and every file that is not an
    animation file at all (LICENSE, the validator's JSON reports)."""
    n = p.name
    return (n.startswith("test-invalid") or n == "test-empty.bvh" or n == "LICENSE"
            or n.endswith(".report.json"))


def batches(files):
    """Split ``files`` into batches without two equal stems (batch outputs are
    ``OUT/<stem>.<ext>``; two LICENSE files would collide)."""
    out = []
    for f in files:
        stem = os.path.splitext(f.name)[0]
        for b in out:
            if stem not in b:
                b[stem] = f
                break
        else:
            out.append({stem: f})
    return [list(b.values()) for b in out]


def leftovers(folder):
    return sorted(n for n in os.listdir(folder) if n.startswith(".") or n.endswith(".tmp"))


def check_batch(files, out_dir, ext, proc):
    """One summary or one error line per input; outputs exactly for the successes."""
    err = proc.stderr.decode(errors="replace")
    assert "Traceback" not in err and "internal error" not in err, err
    lines = err.splitlines()
    ok, refused = set(), set()
    for f in files:
        e = [ln for ln in lines if ln.startswith(f"geoanim: error: {f}: ")]
        s = [ln for ln in lines if ln.startswith(f"{f} -> ")]
        assert len(e) + len(s) == 1, (f, err)
        (refused if e else ok).add(f.name if not e else str(f))
        target = out_dir / f"{os.path.splitext(f.name)[0]}.{ext}"
        assert target.exists() == bool(s), (f, sorted(os.listdir(out_dir)))
        if must_refuse(f):
            assert e, f"{f} was not refused"
        if f.name in MUST_READ:
            assert s, f"{f} was refused: {e}"
    for ln in lines:  # nothing but summaries, warnings and errors
        assert ln.startswith("geoanim: ") or " -> " in ln, ln
    assert proc.returncode == (2 if refused else 0), err
    assert leftovers(out_dir) == []
    return ok


def test_odd_corpus_batches_through_the_cli(tmp_path):
    """The real CLI (subprocess, worker pool): encode every odd file, decode the
    containers at the source rate, convert every odd file to BVH."""
    corpus_dir("odd")
    files = odd_files()
    assert len(files) > 20
    enc = tmp_path / "enc"
    conv = tmp_path / "conv"
    for batch in batches(files):
        p = run_cli("encode", *batch, "-o", f"{enc}/", "-j", "2")
        check_batch(batch, enc, "geoanim", p)
        p = run_cli("decode", *batch, "-o", f"{conv}/", "--format", "bvh", "-j", "2")
        check_batch(batch, conv, "bvh", p)
    containers = sorted(enc.iterdir())
    assert {c.stem for c in containers} >= {os.path.splitext(n)[0] for n in MUST_READ}
    dec = tmp_path / "dec"
    p = run_cli("decode", *containers, "-o", f"{dec}/", "--format", "glb", "-j", "2")
    err = p.stderr.decode(errors="replace")
    assert p.returncode == 0, err
    assert sorted(x.stem for x in dec.iterdir()) == [c.stem for c in containers]
    assert leftovers(dec) == []


@pytest.mark.parametrize("cmd", ["encode", "decode"])
def test_each_odd_file_alone(capsys, tmp_path, cmd):
    """Each file on its own (in-process, ``-q``): status 0 with the output written, or
    status 2 with exactly one stderr line ``geoanim: error: <path>: ...`` and nothing
    written."""
    corpus_dir("odd")
    ext = "geoanim" if cmd == "encode" else "glb"
    refused = 0
    for i, f in enumerate(odd_files()):
        out = tmp_path / f"o{i}.{ext}"
        rc = main(["-q", cmd, str(f), "-o", str(out)])
        so, err = capsys.readouterr()
        if rc == 0:
            assert out.is_file() and out.stat().st_size > 0, f
            assert err == "", (f, err)
            assert not must_refuse(f), f"{f} was not refused"
        else:
            assert rc == 2, (f, rc, err)
            lines = err.splitlines()
            assert len(lines) == 1 and lines[0].startswith(f"geoanim: error: {f}: "), (f, err)
            assert len(lines[0]) < 400
            assert not out.exists(), f
            assert f.name not in MUST_READ, (f, err)
            refused += 1
    assert refused >= 20
    assert leftovers(tmp_path) == []
