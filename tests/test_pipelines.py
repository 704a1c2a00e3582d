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


def bvh_window(data: bytes, frames: int) -> bytes:
    """The first ``frames`` frames of a BVH file (text surgery on its MOTION section)."""
    head, _, motion = data.partition(b"MOTION")
    lines = motion.strip().splitlines()
    ftime = next(l for l in lines if l.strip().lower().startswith(b"frame time"))
    rows = [l for l in lines[lines.index(ftime) + 1:] if l.strip()][:frames]
    return head + b"MOTION\nFrames: %d\n" % len(rows) + ftime.strip() + b"\n" + b"\n".join(rows) + b"\n"


@pytest.fixture
def sample(tmp_path):
    """The first 24 frames of samples/walk.bvh when the project has it, else a generated clip."""
    walk = SAMPLES / "walk.bvh"
    p = tmp_path / "walk.bvh"
    if walk.is_file():
        p.write_bytes(bvh_window(walk.read_bytes(), 24))
    else:
        p.write_bytes(make_bvh(frames=24, joints=5, fps=30))
    return p


@pytest.fixture
def small(tmp_path):
    """A small generated clip (3 joints, 20 frames): fast to encode."""
    p = tmp_path / "small.bvh"
    p.write_bytes(make_bvh(frames=20, joints=3))
    return p


def test_encode_to_stdout_decode_from_stdin(tmp_path, sample):
    p = sh(f"geoanim encode {sample} -o - | geoanim decode - --fps 60 -o out.bvh", tmp_path)
    assert p.returncode == 0, p.stderr.decode()
    from geoanim.io.bvh import read_bvh
    out = read_bvh((tmp_path / "out.bvh").read_bytes(), "out.bvh")
    src = read_bvh(sample.read_bytes(), str(sample))
    assert out.fps == pytest.approx(60, rel=1e-6)
    assert out.skeleton.names == src.skeleton.names
    assert out.duration == pytest.approx(src.duration, abs=1.5 / 60)
    # one summary line from encode, one from decode, nothing else
    lines = p.stderr.decode().splitlines()
    assert len(lines) == 2 and "-> stdout" in lines[0] and lines[1].startswith("stdin -> out.bvh")


def test_stdout_is_only_the_container(tmp_path, small):
    p = run_cli("encode", small, "-o", "-", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(b"GEOANIM\x00")
    assert p.stderr.decode().startswith(f"{small} -> stdout: 3 bones, 20 -> ")
    f = run_cli("encode", small, "-o", tmp_path / "f.geoanim", "-q", check=True)
    assert (tmp_path / "f.geoanim").read_bytes() == p.stdout      # the same bytes, nothing added
    assert f.stdout == b"" and f.stderr == b""


def test_decode_stdout_needs_format(tmp_path, small):
    p = sh(f"geoanim -q encode {small} -o - | geoanim -q decode - -o - --format glb > back.glb", tmp_path)
    assert p.returncode == 0, p.stderr.decode()
    assert p.stderr == b""
    assert (tmp_path / "back.glb").read_bytes()[:4] == b"glTF"
    p = sh(f"geoanim decode {tmp_path / 'back.glb'} -o -", tmp_path)
    assert p.returncode == 2
    assert b"--format" in p.stderr


def test_batch_with_a_failing_input(tmp_path):
    for i in range(2):
        (tmp_path / f"clip{i}.bvh").write_bytes(make_bvh(frames=16 + 4 * i, joints=2, phase=i))
    (tmp_path / "broken.bvh").write_bytes(b"HIERARCHY\nROOT x\n{\n")
    inputs = ["clip0.bvh", "broken.bvh", "clip1.bvh"]
    p = run_cli("encode", *inputs, "-o", "out", "-j", "2", "--step", "3", cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert p.stdout == b""
    lines = p.stderr.decode().splitlines()
    assert len(lines) == 4                  # one line per input, in input order, then the count
    assert lines[0].startswith("clip0.bvh -> out/clip0.geoanim: 2 bones, 16 -> ")
    assert lines[1].startswith("geoanim: error: broken.bvh: ")
    assert lines[2].startswith("clip1.bvh -> out/clip1.geoanim: 2 bones, 20 -> ")
    assert lines[3] == "geoanim: 1 of 3 inputs failed"
    assert sorted(os.listdir(tmp_path / "out")) == ["clip0.geoanim", "clip1.geoanim"]
    # the batch writes the same bytes as one-by-one runs
    run_cli("encode", "clip1.bvh", "-o", "one.geoanim", "--step", "3", "-q", cwd=tmp_path, check=True)
    assert (tmp_path / "one.geoanim").read_bytes() == (tmp_path / "out" / "clip1.geoanim").read_bytes()
    # --json: one object per good input, in input order, on stdout
    p = run_cli("encode", *inputs, "-o", "out2", "-j", "2", "--json", "-q", cwd=tmp_path)
    assert p.returncode == 2
    recs = [json.loads(l) for l in p.stdout.decode().splitlines()]
    assert [r["input"] for r in recs] == ["clip0.bvh", "clip1.bvh"]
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


def test_quiet_prints_nothing_on_success(tmp_path, small):
    other = tmp_path / "other.bvh"
    other.write_bytes(make_bvh(frames=12, joints=2))
    for args in (("-q", "encode", small, "-o", "a.geoanim"), ("decode", "a.geoanim", "-o", "a.bvh", "-q"),
                 ("encode", small, other, "-o", "dir/", "-j", "2", "-q")):
        p = run_cli(*args, cwd=tmp_path)
        assert p.returncode == 0, p.stderr
        assert p.stdout == b"" and p.stderr == b"", args
    assert sorted(os.listdir(tmp_path / "dir")) == ["other.geoanim", "small.geoanim"]
    assert (tmp_path / "a.bvh").read_bytes().startswith(b"HIERARCHY")


def test_no_binary_on_a_terminal(tmp_path, small):
    import pty
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT / "src"))
    master, slave = pty.openpty()
    try:
        p = subprocess.run([sys.executable, "-m", "geoanim", "encode", str(small), "-o", "-"],
                           stdout=slave, stderr=subprocess.PIPE, env=env, timeout=120)
        os.set_blocking(master, False)
        try:
            shown = os.read(master, 1 << 16)
        except (BlockingIOError, OSError):
            shown = b""
    finally:
        os.close(slave)
        os.close(master)
    assert p.returncode == 2
    assert b"terminal" in p.stderr
    assert b"GEOANIM" not in shown
