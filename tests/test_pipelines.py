"""geoanim in shell pipelines and batches: real processes, real pipes.

stdout carries only data when it is the output; summaries and warnings go to
stderr; batches write every good input and report each bad one.
"""

import json
import os
import shlex
import subprocess
import sys

import pytest

from conftest import ROOT, SAMPLES, run_cli
from test_cli import make_bvh, needs_codec

pytestmark = needs_codec


def sh(script: str, cwd):
    """Run ``script`` with bash, ``set -o pipefail``; ``geoanim`` is this checkout's CLI."""
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT / "src"))
    geo = f"{shlex.quote(sys.executable)} -m geoanim"
    full = f"set -euo pipefail\ngeoanim() {{ {geo} \"$@\"; }}\n{script}"
    return subprocess.run(["bash", "-c", full], cwd=cwd, env=env, capture_output=True, timeout=600)


@pytest.fixture
def sample(tmp_path):
    """samples/walk.bvh when the project has it (first 120 frames), else a generated clip."""
    walk = SAMPLES / "walk.bvh"
    p = tmp_path / "walk.bvh"
    if walk.is_file():
        p.write_bytes(walk.read_bytes())
    else:
        p.write_bytes(make_bvh(frames=48, joints=5, fps=30))
    return p


def test_encode_to_stdout_decode_from_stdin(tmp_path, sample):
    p = sh(f"geoanim encode {sample} -o - | geoanim decode - --fps 60 -o out.bvh", tmp_path)
    assert p.returncode == 0, p.stderr.decode()
    info = run_cli("info", "--json", tmp_path / "out.bvh", check=True)
    rec = json.loads(info.stdout)
    src = json.loads(run_cli("info", "--json", sample, check=True).stdout)
    assert rec["fps"] == pytest.approx(60, rel=1e-6)
    assert rec["joints"] == src["joints"]
    assert rec["duration_s"] == pytest.approx(src["duration_s"], abs=1.5 / 60)
    # one summary line from encode, one from decode, nothing else
    lines = p.stderr.decode().splitlines()
    assert len(lines) == 2 and "-> stdout" in lines[0] and lines[1].startswith("stdin -> out.bvh")


def test_stdout_is_only_the_container(tmp_path, sample):
    p = run_cli("encode", sample, "-o", "-", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(b"GEOANIM\x00")
    f = run_cli("encode", sample, "-o", tmp_path / "f.geoanim", "-q", check=True)
    assert (tmp_path / "f.geoanim").read_bytes() == p.stdout      # the same bytes, nothing added
    assert f.stdout == b"" and f.stderr == b""


def test_decode_stdout_needs_format_and_glb_pipe(tmp_path, sample):
    p = sh(f"geoanim -q encode {sample} -o - | geoanim -q decode - -o - --format bvh > back.bvh", tmp_path)
    assert p.returncode == 0, p.stderr.decode()
    assert p.stderr == b""
    assert (tmp_path / "back.bvh").read_bytes().startswith(b"HIERARCHY")
    p = sh(f"geoanim -q encode {sample} -o - | geoanim decode - -o -", tmp_path)
    assert p.returncode == 2
    assert b"--format" in p.stderr


def test_batch_with_a_failing_input(tmp_path):
    names = []
    for i in range(3):
        p = tmp_path / f"clip{i}.bvh"
        p.write_bytes(make_bvh(frames=24 + 4 * i, joints=3, phase=i))
        names.append(p.name)
    (tmp_path / "broken.bvh").write_bytes(b"HIERARCHY\nROOT x\n{\n")
    inputs = ["clip0.bvh", "broken.bvh", "clip1.bvh", "clip2.bvh"]
    p = run_cli("encode", *inputs, "-o", "out", "-j", "2", "--step", "3", cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert p.stdout == b""
    lines = p.stderr.decode().splitlines()
    assert len(lines) == 4                                    # one line per input, in input order
    assert lines[0].startswith("clip0.bvh -> out/clip0.geoanim: 3 bones, 24 -> ")
    assert lines[1].startswith("geoanim: error: broken.bvh: ")
    assert lines[2].startswith("clip1.bvh -> out/clip1.geoanim: 3 bones, 28 -> ")
    assert lines[3].startswith("clip2.bvh -> out/clip2.geoanim: 3 bones, 32 -> ")
    assert sorted(os.listdir(tmp_path / "out")) == ["clip0.geoanim", "clip1.geoanim", "clip2.geoanim"]
    # the batch writes the same bytes as one-by-one runs
    run_cli("encode", "clip1.bvh", "-o", "one.geoanim", "--step", "3", "-q", cwd=tmp_path, check=True)
    assert (tmp_path / "one.geoanim").read_bytes() == (tmp_path / "out" / "clip1.geoanim").read_bytes()
    # --json: one object per good input, in input order, on stdout
    p = run_cli("encode", *inputs, "-o", "out2", "-j", "2", "--json", "-q", cwd=tmp_path)
    assert p.returncode == 2
    recs = [json.loads(l) for l in p.stdout.decode().splitlines()]
    assert [r["input"] for r in recs] == ["clip0.bvh", "clip1.bvh", "clip2.bvh"]
    assert p.stderr.decode().count("geoanim: error: broken.bvh") == 1


def test_batch_decode_into_a_folder(tmp_path):
    for i in range(2):
        (tmp_path / f"c{i}.bvh").write_bytes(make_bvh(frames=20, joints=2, phase=i))
    run_cli("encode", "c0.bvh", "c1.bvh", "-o", "enc", "-q", "-j", "2", cwd=tmp_path, check=True)
    p = run_cli("decode", "enc/c0.geoanim", "enc/c1.geoanim", "-o", "dec", "--format", "bvh", "-j", "2",
                cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert sorted(os.listdir(tmp_path / "dec")) == ["c0.bvh", "c1.bvh"]
    assert len(p.stderr.decode().splitlines()) == 2
    p = run_cli("decode", "enc/c0.geoanim", "enc/c1.geoanim", "-o", "dec2", cwd=tmp_path)
    assert p.returncode == 2 and b"--format" in p.stderr


def test_quiet_prints_nothing_on_success(tmp_path, sample):
    other = tmp_path / "other.bvh"
    other.write_bytes(make_bvh(frames=20, joints=2))
    for args in (("encode", sample, "-o", "a.geoanim"), ("decode", "a.geoanim", "-o", "a.bvh"),
                 ("encode", sample, other, "-o", "dir/", "-j", "2")):
        for q in (("-q", *args), (*args, "-q")):
            p = run_cli(*q, cwd=tmp_path)
            assert p.returncode == 0, p.stderr
            assert p.stdout == b"" and p.stderr == b"", q
    assert sorted(os.listdir(tmp_path / "dir")) == ["other.geoanim", "walk.geoanim"]
