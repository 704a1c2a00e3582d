"""Faults: bad paths, outputs over inputs, unwritable folders, interrupted runs.

Whatever goes wrong, geoanim prints one line ``geoanim: error: <file>: ...``,
exits 2 (bad input) or 130/143 (interrupted), and never leaves a partial or
clobbered file behind.
"""

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT
from test_cli import make_bvh, needs_codec, one_error_line, run


def listing(folder):
    """Names in ``folder`` (none when it was never created)."""
    return sorted(p.name for p in folder.iterdir()) if os.path.isdir(folder) else []


@pytest.fixture
def bvh_file(tmp_path):
    p = tmp_path / "walk.bvh"
    p.write_bytes(make_bvh(frames=30, joints=3))
    return p


# ---------------------------------------------------------------------------
# the output is never written over an input
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("cmd", ["encode", "decode"])
def test_refuses_output_over_input(capsysbinary, bvh_file, cmd):
    before = bvh_file.read_bytes()
    rc, out, err = run(capsysbinary, cmd, bvh_file, "-o", bvh_file)
    assert rc == 2
    assert "over its own input" in one_error_line(err)
    assert bvh_file.read_bytes() == before


def test_refuses_output_over_input_by_another_name(capsysbinary, tmp_path, bvh_file):
    before = bvh_file.read_bytes()
    link = tmp_path / "same.bvh"
    os.link(bvh_file, link)                                 # a hard link: same file, other name
    rc, out, err = run(capsysbinary, "decode", bvh_file, "-o", link)
    assert rc == 2 and "over its own input" in err
    rc, out, err = run(capsysbinary, "decode", tmp_path / "." / "walk.bvh", "-o", bvh_file)
    assert rc == 2 and "over its own input" in err
    assert bvh_file.read_bytes() == before


def test_refuses_output_over_input_in_a_batch(capsysbinary, tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    a = folder / "a.bvh"                                    # the input lives in the output folder
    a.write_bytes(make_bvh(frames=10, joints=2))
    b = tmp_path / "b.bvh"
    b.write_bytes(make_bvh(frames=10, joints=2))
    before = a.read_bytes()
    rc, out, err = run(capsysbinary, "decode", a, b, "-o", folder, "--format", "bvh", "-j", "1")
    assert rc == 2 and "over its own input" in err
    assert a.read_bytes() == before
    assert listing(folder) == ["a.bvh"]


def test_refuses_output_over_base_model(capsysbinary, tmp_path, bvh_file):
    base = tmp_path / "model.glb"
    base.write_bytes(b"glTF\x02\x00\x00\x00" + b"\x00" * 12)
    rc, out, err = run(capsysbinary, "decode", bvh_file, "-o", base, "--base", base)
    assert rc == 2 and "over its own input" in err
    assert base.read_bytes() == b"glTF\x02\x00\x00\x00" + b"\x00" * 12


def test_batch_names_must_not_collide(capsysbinary, tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    for d in ("x", "y"):
        (tmp_path / d / "walk.bvh").write_bytes(make_bvh(frames=5, joints=2))
    rc, out, err = run(capsysbinary, "decode", tmp_path / "x" / "walk.bvh", tmp_path / "y" / "walk.bvh",
                       "-o", tmp_path / "out", "--format", "bvh")
    assert rc == 2 and "would both be written" in err


# ---------------------------------------------------------------------------
# bad input paths
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("cmd", ["info", "encode", "decode", "eval"])
def test_nonexistent_input(capsysbinary, tmp_path, cmd):
    missing = tmp_path / "missing.bvh"
    extra = [] if cmd in ("info", "eval") else ["-o", tmp_path / "o.bvh"]
    rc, out, err = run(capsysbinary, cmd, missing, *extra)
    assert rc == 2
    assert one_error_line(err) == f"geoanim: error: {missing}: no such file"
    assert listing(tmp_path) == []


@pytest.mark.parametrize("cmd", ["info", "encode", "decode"])
def test_folder_as_input(capsysbinary, tmp_path, cmd):
    d = tmp_path / "clips"
    d.mkdir()
    extra = [] if cmd == "info" else ["-o", tmp_path / "o.bvh"]
    rc, out, err = run(capsysbinary, cmd, d, *extra)
    assert rc == 2
    line = one_error_line(err)
    assert line.startswith(f"geoanim: error: {d}: ") and "folder" in line


def test_nonexistent_output_folder(capsysbinary, tmp_path, bvh_file):
    rc, out, err = run(capsysbinary, "decode", bvh_file, "-o", tmp_path / "no" / "such" / "x.bvh")
    assert rc == 2 and "output folder does not exist" in one_error_line(err)
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    rc, out, err = run(capsysbinary, "decode", bvh_file, "-o", plain / "x.bvh")
    assert rc == 2 and one_error_line(err).startswith("geoanim: error: ")
    rc, out, err = run(capsysbinary, "decode", bvh_file, bvh_file, "-o", plain, "--format", "bvh")
    assert rc == 2 and "is a file" in err


def _unwritable_folder(tmp_path):
    """A folder this process cannot create files in (chmod for users, /sys for root)."""
    if os.geteuid() != 0:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o555)
        return d
    import tempfile
    try:
        fd, name = tempfile.mkstemp(dir="/sys")
    except OSError:
        return "/sys"
    os.close(fd)
    os.unlink(name)
    pytest.skip("running as root and /sys is writable: no unwritable folder available")


def test_unwritable_output_folder(capsysbinary, tmp_path, bvh_file):
    d = _unwritable_folder(tmp_path)
    try:
        rc, out, err = run(capsysbinary, "decode", bvh_file, "-o", os.path.join(d, "x.bvh"))
        assert rc == 2
        line = one_error_line(err)
        assert line.startswith("geoanim: error: ") and "writ" in line
        rc, out, err = run(capsysbinary, "decode", bvh_file, bvh_file.with_name("walk.bvh"),
                           "-o", os.path.join(d, "sub"), "--format", "bvh")
        assert rc == 2 and "Traceback" not in err
    finally:
        if not isinstance(d, str):
            d.chmod(0o755)


# ---------------------------------------------------------------------------
# interruption: no partial output files
# ---------------------------------------------------------------------------

def test_interrupted_write_removes_the_temporary_file(capsysbinary, tmp_path, bvh_file, monkeypatch):
    """Ctrl-C while the output is being written: the temporary file is removed."""
    import geoanim.fileio as fileio
    out = tmp_path / "out"
    out.mkdir()

    def boom(src, dst):
        assert os.path.exists(src)                          # the temporary file was written...
        raise KeyboardInterrupt

    monkeypatch.setattr(fileio.os, "replace", boom)
    rc, so, err = run(capsysbinary, "decode", bvh_file, "-o", out / "x.bvh")
    monkeypatch.undo()
    assert rc == 130 and "interrupted" in err
    assert listing(out) == []                               # ...and removed


def _swallowing(fn, sig):
    """``fn`` preceded by signal ``sig``, whose handler's exception is then swallowed."""
    def wrapped(*a, **k):
        try:
            signal.raise_signal(sig)
            for _ in range(1000):                           # the handler runs between bytecodes
                pass
        except BaseException:
            pass
        return fn(*a, **k)
    return wrapped


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("cmd", ["encode", "decode"])
def test_signal_whose_exception_is_lost_still_stops(capsysbinary, monkeypatch, tmp_path, bvh_file,
                                                    sig, cmd):
    """A signal whose handler's exception is lost on the way (Python drops an exception
    raised while a finalizer runs) still stops the run before any output is committed."""
    import geoanim.cli as cli_module
    import geoanim.io.formats as formats
    src = tmp_path / "w.geoanim"
    assert run(capsysbinary, "encode", bvh_file, "-o", src)[0] == 0
    if cmd == "encode":
        src = bvh_file
        monkeypatch.setattr(formats, "read_clip", _swallowing(formats.read_clip, sig))
    else:
        monkeypatch.setattr(cli_module, "decode_job", _swallowing(cli_module.decode_job, sig))
    out = tmp_path / "out"
    out.mkdir()
    rc, so, err = run(capsysbinary, cmd, src, "-o", out / ("x.geoanim" if cmd == "encode" else "x.bvh"))
    assert rc == 128 + sig, err
    assert f"interrupted ({signal.Signals(sig).name})" in one_error_line(err)
    assert listing(out) == []
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler    # handlers restored


def test_stop_request_refuses_to_commit(tmp_path):
    from geoanim import fileio
    fileio.request_stop(signal.SIGTERM)
    try:
        with pytest.raises(fileio.Interrupted) as e:
            fileio.write_bytes_atomic(str(tmp_path / "x.bin"), b"data")
        assert e.value.signum == signal.SIGTERM
        assert listing(tmp_path) == []                      # nor its temporary file
    finally:
        fileio.clear_stop()
    fileio.write_bytes_atomic(str(tmp_path / "x.bin"), b"data")
    assert (tmp_path / "x.bin").read_bytes() == b"data"


@pytest.fixture(scope="module")
def long_clip(tmp_path_factory):
    """A clip long enough that encoding it takes several seconds (10000 frames, 20 joints)."""
    p = tmp_path_factory.mktemp("long") / "long.bvh"
    p.write_bytes(make_bvh(frames=10000, joints=20))
    return p


def _start(args, tmp_path):
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT / "src"))
    return subprocess.Popen([sys.executable, "-m", "geoanim", *map(str, args)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


# Exit status after a signal: 128 + signal number, or death by that signal (CPython does
# that after a SIGINT whose KeyboardInterrupt hit certain C-level code, e.g. during an
# import, even though geoanim handled it; SIGTERM is raised as another exception so that
# it cannot become a death by SIGINT); a shell shows 130 / 143 for both.


def _interrupt(proc, sig, after=1.0):
    time.sleep(after)
    if proc.poll() is not None:
        out, err = proc.communicate()
        pytest.skip(f"the run ended before the signal (rc {proc.returncode}); clip too short here")
    os.kill(proc.pid, sig)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError("geoanim did not stop within 30 s of the signal")
    # no worker is left behind in the process group
    for _ in range(50):
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError("worker processes still alive 5 s after geoanim exited")
    return proc.returncode, err.decode(errors="replace")


@needs_codec
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_during_encode_leaves_nothing(tmp_path, long_clip, sig):
    src = long_clip
    out = tmp_path / "out"
    out.mkdir()
    proc = _start(["encode", src, "-o", out / "long.geoanim", "--step", "2"], tmp_path)
    rc, err = _interrupt(proc, sig)
    assert rc in (128 + sig, -sig), err
    assert "interrupted" in err and "Traceback" not in err
    assert listing(out) == []


@needs_codec
@pytest.mark.parametrize("after", [0.6, 0.9, 1.2])       # before, around and after the workers start
def test_sigint_during_batch_leaves_nothing(tmp_path, long_clip, after):
    a, b = tmp_path / "a.bvh", tmp_path / "b.bvh"
    os.symlink(long_clip, a)
    os.symlink(long_clip, b)
    out = tmp_path / "out"
    proc = _start(["encode", a, b, "-o", out, "-j", "2", "--step", "2"], tmp_path)
    rc, err = _interrupt(proc, signal.SIGINT, after=after)
    assert rc in (130, -signal.SIGINT), err
    assert "Traceback" not in err
    assert [n for n in listing(out) if not n.endswith(".geoanim")] == []   # no temporary files
    for n in listing(out):                                  # a finished output is complete
        assert (out / n).read_bytes().startswith(b"GEOANIM\x00")
        assert f"-> {out / n}: " in err                     # ...and reported


@needs_codec
def test_sigterm_batch_keeps_finished_outputs(tmp_path, long_clip):
    """A short input after a long one is written (and reported) before the signal."""
    small = tmp_path / "small.bvh"
    small.write_bytes(make_bvh(frames=12, joints=2))
    out = tmp_path / "out"
    proc = _start(["encode", long_clip, small, "-o", out, "-j", "2"], tmp_path)
    deadline = time.time() + 60
    while not (out / "small.geoanim").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    rc, err = _interrupt(proc, signal.SIGTERM, after=0.2)
    assert rc in (143, -signal.SIGTERM), err
    assert listing(out) == ["small.geoanim"]
    assert err.splitlines()[0].startswith(f"{small} -> {out / 'small.geoanim'}: 2 bones")


def _dying_job(job):
    if job["input"].endswith("die.bvh"):
        os._exit(9)                                         # a worker killed mid-job (OOM killer, ...)
    return _real_encode_job(job)


_real_encode_job = None


@needs_codec
def test_dead_worker_is_an_internal_error_not_a_hang(capsysbinary, monkeypatch, tmp_path):
    global _real_encode_job
    import geoanim.cli as gcli
    _real_encode_job = gcli._encode_job
    monkeypatch.setattr(gcli, "_encode_job", _dying_job)    # the forked workers inherit it
    (tmp_path / "die.bvh").write_bytes(make_bvh(frames=10, joints=2))
    (tmp_path / "ok.bvh").write_bytes(make_bvh(frames=10, joints=2))
    old = signal.signal(signal.SIGALRM, lambda *a: (_ for _ in ()).throw(AssertionError("hang")))
    signal.alarm(120)
    try:
        rc, out, err = run(capsysbinary, "encode", tmp_path / "die.bvh", tmp_path / "ok.bvh",
                           "-o", tmp_path / "out", "-j", "2")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert rc == 1, err
    assert "geoanim: internal error: " in err and "worker process died" in err
    assert "Traceback" not in err
    assert [n for n in listing(tmp_path / "out") if not n.endswith(".geoanim")] == []
