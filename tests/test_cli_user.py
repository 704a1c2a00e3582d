"""The CLI as a new user meets it: set-up, messages, batch folders and progress."""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys
import threading
import time

import pytest

from conftest import ROOT, SAMPLES, run_cli

WALK = SAMPLES / "walk.bvh"
WALK_GLB = SAMPLES / "walk.glb"


def _err_lines(p) -> list:
    return p.stderr.decode(errors="replace").strip().splitlines()


def short_bvh(path: pathlib.Path, frames: int = 24) -> pathlib.Path:
    """walk.bvh cut to its first ``frames`` frames (fast to encode)."""
    text = WALK.read_text()
    head, motion = text.split("MOTION", 1)
    lines = motion.strip().splitlines()
    body = [ln for ln in lines[2:] if ln.strip()][:frames]
    path.write_text(f"{head}MOTION\nFrames: {frames}\n{lines[1]}\n" + "\n".join(body) + "\n")
    return path


# ---------------------------------------------------------------------------
# set-up: README's commands, the corpus and the skip reasons
# ---------------------------------------------------------------------------

def _readme_commands() -> list:
    p = subprocess.run(["bash", str(ROOT / ".ci" / "readme_check"), "--print"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return p.stdout.strip().splitlines()


def test_readme_check_reads_the_two_setup_commands_from_readme():
    cmds = _readme_commands()
    assert len(cmds) == 2
    setup = README.split("## Set up", 1)[1].split("\n## ", 1)[0]
    for c in cmds:
        assert f"```\n{c}\n```" in setup
    # the test command installs the test extra, then runs the whole suite (pytest's testpaths),
    # in worker processes only with pytest-xdist in the test extra
    install, _, tests = cmds[1].partition(" && ")
    assert install.startswith("pip install ") and "'.[test]'" in install.split()
    assert tests == "pytest" or re.fullmatch(r"pytest -n \d+ --dist loadfile", tests), tests
    extra = (ROOT / "pyproject.toml").read_text().split("test = [", 1)[1].split("]", 1)[0]
    assert tests == "pytest" or '"pytest-xdist' in extra
    run = (ROOT / ".ci" / "run").read_text()
    # CI's test run is the README check (no second pytest run of its own)
    assert re.search(r"^bash \.ci/readme_check$", run, flags=re.M)
    assert not re.search(r"^[^#]*\bpytest\b", run, flags=re.M)


README = (ROOT / "README.md").read_text(encoding="utf-8")


def test_readme_first_command_leaves_nothing_tracked_in_the_checkout(tmp_path):
    """The geoanim part of README's first command, run in a copy of the checkout's layout:
    it writes only under out/, which git ignores."""
    cmd = _readme_commands()[0].split("&&", 1)[1].split()
    assert cmd[0] == "geoanim"
    (tmp_path / "samples").symlink_to(SAMPLES)
    p = run_cli(*cmd[1:], cwd=tmp_path, env={"PYTHONPATH": str(ROOT / "src")})
    assert p.returncode == 0, p.stderr
    made = sorted(str(f.relative_to(tmp_path)) for f in tmp_path.rglob("*")
                  if not f.is_symlink() and f.is_file())
    assert made and all(m.startswith("out" + os.sep) for m in made), made
    for m in made:
        ig = subprocess.run(["git", "-C", str(ROOT), "check-ignore", "-q", m])
        assert ig.returncode == 0, f"{m} is not ignored by git"


def test_readme_tests_paragraph_names_corpus_time_and_tool_variables():
    tests = README.split("**Tests.**", 1)[1].split("\n## ", 1)[0]
    for word in ("GEOANIM_CORPUS", "../shared/corpus", "skip", "minutes on 2 cores", "GEOANIM_TOOLS",
                 "GLTF_VALIDATOR_JS", "GEOANIM_REQUIRE_CLIENTS"):
        assert word in tests, word


def test_corpus_parametrized_skips_name_the_reason_and_variable(tmp_path):
    env = dict(os.environ, GEOANIM_CORPUS=str(tmp_path / "nowhere"), PYTHONPATH=str(ROOT / "src"))
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                        "tests/test_cli.py::test_info_corpus_bvh",
                        "tests/test_cli.py::test_info_corpus_odd_files_never_crash"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    out = p.stdout + p.stderr
    assert p.returncode == 0, out
    skips = [ln for ln in out.splitlines() if ln.startswith("SKIPPED")]
    assert len(skips) == 2, out
    for ln in skips:
        assert "got empty parameter set" not in ln
        assert "GEOANIM_CORPUS" in ln and str(tmp_path / "nowhere") in ln


def test_validator_skip_names_the_variables(tmp_path):
    code = "import validator; print(validator.available())"
    env = dict(os.environ, GLTF_VALIDATOR_JS=str(tmp_path / "none"))
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT / "tests", env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    reason = p.stdout
    if "node is not on PATH" in reason:
        pytest.skip("node is not installed: the package check is not reached")
    assert str(tmp_path / "none") in reason
    assert "GLTF_VALIDATOR_JS" in reason and "GEOANIM_TOOLS" in reason


# ---------------------------------------------------------------------------
# eval --plot without matplotlib: fails before the work, with the documented hint
# ---------------------------------------------------------------------------

def test_eval_plot_without_matplotlib_fails_before_the_work(tmp_path):
    from geoanim.evaluate.methods import PLOT_HINT
    block = tmp_path / "block" / "matplotlib"
    block.mkdir(parents=True)
    (block / "__init__.py").write_text("raise ImportError('blocked for the test')\n")
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path / "block"), str(ROOT / "src")])}
    t0 = time.perf_counter()
    p = run_cli("eval", WALK, "--plot", tmp_path / "p.png", env=env)
    took = time.perf_counter() - t0
    assert p.returncode == 2
    assert _err_lines(p) == [f"geoanim: error: {PLOT_HINT}"]
    assert p.stdout == b""                # no table: the comparison did not run
    assert not (tmp_path / "p.png").exists()
    assert took < 20
    assert PLOT_HINT in (ROOT / "docs" / "cli.md").read_text()


def test_plot_labels_bones_by_name(tmp_path, monkeypatch):
    from geoanim.evaluate import methods as evaluate
    from geoanim.io.formats import read_clip
    clip = read_clip(str(short_bvh(tmp_path / "s.bvh", 30)))
    res = evaluate.evaluate_clip(clip, steps=(4,), methods=["slerp", "geodesic"])
    assert evaluate.bone_labels(res) == list(clip.skeleton.names)
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt
    figs = []
    real_close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: (figs.append(fig), real_close(fig)))
    evaluate.plot(res, tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    labels = [t.get_text() for t in figs[0].axes[1].get_xticklabels()]
    assert labels == list(clip.skeleton.names)


# ---------------------------------------------------------------------------
# --shell P% in eval as in encode
# ---------------------------------------------------------------------------

def test_eval_shell_percent_is_percent_of_height():
    p = run_cli("eval", WALK, "--shell", "3%", "--step", "8", "--methods", "slerp", "--json")
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout.splitlines()[0])
    assert rec["shell"] == pytest.approx(0.03 * rec["height"], rel=1e-12)
    q = run_cli("eval", WALK, "--shell", repr(0.03 * rec["height"]), "--step", "8", "--methods",
                "slerp", "--json")
    assert q.returncode == 0, q.stderr
    assert json.loads(q.stdout.splitlines()[0])["results"] == rec["results"]


# ---------------------------------------------------------------------------
# bad flag values are usage errors; --json with -o -
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("args, flag", [
    (("encode", WALK, "-o", "{out}", "--max-error", "banana"), "--max-error"),
    (("encode", WALK, "-o", "{out}", "--max-error", "-1%"), "--max-error"),
    (("encode", WALK, "-o", "{out}", "--max-error", "2%", "--error-metric", "rot"), "--max-error"),
    (("encode", WALK, "-o", "{out}", "--max-error", "1%", "--shell", "nan"), "--shell"),
    (("eval", WALK, "--shell", "banana"), "--shell"),
    (("eval", WALK, "--shell", "0%"), "--shell"),
], ids=["banana", "negative", "rot-percent", "shell-nan", "eval-shell", "eval-shell-zero"])
def test_bad_flag_value_is_a_usage_error(tmp_path, args, flag):
    out = tmp_path / "x.geoanim"
    p = run_cli(*[str(a).replace("{out}", str(out)) for a in args])
    err = p.stderr.decode()
    assert p.returncode == 2
    assert err.startswith("Usage: geoanim ")
    assert f"Error: Invalid value for '{flag}'" in err
    assert "geoanim: error:" not in err and "walk.bvh" not in err
    assert not out.exists() and p.stdout == b""


def test_encode_json_with_stdout_output_goes_to_stderr(tmp_path):
    p = run_cli("encode", WALK, "-o", "-", "--step", "8", "--json")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(b"GEOANIM\x00")
    lines = _err_lines(p)
    assert len(lines) == 1, lines            # the JSON line replaces the summary line
    rec = json.loads(lines[0])
    assert rec["output"] == "-" and rec["bytes"] == len(p.stdout)
    back = run_cli("decode", "-", "-o", tmp_path / "b.bvh", input=p.stdout)
    assert back.returncode == 0, back.stderr


# ---------------------------------------------------------------------------
# one wording for a cut GLB and for bad JSON, in every command
# ---------------------------------------------------------------------------

def _one_error(p) -> str:
    lines = _err_lines(p)
    assert p.returncode == 2 and len(lines) == 1, (p.returncode, lines)
    return lines[0]


def test_truncated_glb_from_stdin_same_words_everywhere(tmp_path):
    data = WALK_GLB.read_bytes()
    cut = data[:3000]
    want = (f"geoanim: error: stdin: truncated GLB: the header says {len(data)} bytes, "
            f"the file has {len(cut)}")
    for args in (("info", "-"), ("info", "--json", "-"), ("encode", "-", "-o", tmp_path / "x.geoanim"),
                 ("decode", "-", "-o", tmp_path / "x.bvh"), ("eval", "-")):
        assert _one_error(run_cli(*args, input=cut)) == want, args
    assert list(tmp_path.iterdir()) == []


def test_bad_gltf_json_same_words_in_info_and_encode(tmp_path):
    bad = tmp_path / "bad.gltf"
    bad.write_bytes(b'{"asset": {"version": "2.0"}, "nodes": [{"name": "unterminated}]}')
    msgs = {_one_error(run_cli(*args)) for args in (
        ("info", bad), ("encode", bad, "-o", tmp_path / "x.geoanim"), ("decode", bad, "-o", tmp_path / "x.bvh"))}
    assert len(msgs) == 1, msgs
    msg = msgs.pop()
    assert msg.startswith(f"geoanim: error: {bad}: not valid JSON: Unterminated string") and "line 1" in msg


# ---------------------------------------------------------------------------
# batch: folders as input, the mirrored tree, the closing line, exit status
# ---------------------------------------------------------------------------

@pytest.fixture
def clip_tree(tmp_path):
    root = tmp_path / "clips"
    (root / "a" / "b").mkdir(parents=True)
    short_bvh(root / "one.bvh")
    short_bvh(root / "a" / "two.bvh")
    short_bvh(root / "a" / "b" / "three.BVH")
    (root / "a" / "bad.bvh").write_text("not a bvh\n")
    (root / "a" / "notes.txt").write_text("skipped: not an animation extension\n")
    short_bvh(root / ".hidden.bvh")
    return root


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_batch_folder_input_mirrors_tree_and_reports_failures(tmp_path, clip_tree, jobs):
    out = tmp_path / "out"
    p = run_cli("encode", clip_tree, "-o", out, "--step", "4", "-j", jobs)
    assert p.returncode == 2
    lines = _err_lines(p)
    assert sorted(str(f.relative_to(out)) for f in out.rglob("*") if f.is_file()) == sorted(
        ["one.geoanim", os.path.join("a", "two.geoanim"), os.path.join("a", "b", "three.geoanim")])
    # one line per input in sorted-walk order, then the closing line
    order = ["one.bvh", os.path.join("a", "bad.bvh"), os.path.join("a", "two.bvh"),
             os.path.join("a", "b", "three.BVH")]
    assert len(lines) == 5, lines
    for ln, rel in zip(lines, order):
        assert str(clip_tree / rel) in ln, (ln, rel)
    assert lines[1].startswith("geoanim: error: ") and "->" in lines[0] and "->" in lines[2]
    assert lines[-1] == "geoanim: 1 of 4 inputs failed"
    # and back: decode takes the output folder, mirrored again
    back = tmp_path / "back"
    q = run_cli("decode", out, "-o", back, "--format", "bvh", "-j", jobs)
    assert q.returncode == 0, q.stderr
    assert sorted(str(f.relative_to(back)) for f in back.rglob("*") if f.is_file()) == sorted(
        ["one.bvh", os.path.join("a", "two.bvh"), os.path.join("a", "b", "three.bvh")])
    assert "failed" not in q.stderr.decode()


def test_batch_all_good_has_no_closing_line_and_quiet_keeps_it(tmp_path, clip_tree):
    (clip_tree / "a" / "bad.bvh").unlink()
    p = run_cli("encode", clip_tree, "-o", tmp_path / "out", "--step", "4")
    assert p.returncode == 0 and "failed" not in p.stderr.decode()
    (clip_tree / "a" / "bad.bvh").write_text("junk")
    q = run_cli("-q", "encode", clip_tree, "-o", tmp_path / "out2", "--step", "4")
    assert q.returncode == 2
    assert _err_lines(q)[-1] == "geoanim: 1 of 4 inputs failed"


def test_folder_without_inputs_is_bad_input(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("x")
    p = run_cli("encode", tmp_path / "empty", "-o", tmp_path / "out")
    line = _one_error(p)
    assert line.startswith(f"geoanim: error: {tmp_path / 'empty'}: is a folder holding no .bvh")


def test_info_and_eval_take_folders(tmp_path, clip_tree):
    (clip_tree / "a" / "bad.bvh").unlink()
    p = run_cli("info", "--json", clip_tree)
    assert p.returncode == 0, p.stderr
    assert [json.loads(x)["file"] for x in p.stdout.splitlines()] == [
        str(clip_tree / "one.bvh"), str(clip_tree / "a" / "two.bvh"), str(clip_tree / "a" / "b" / "three.BVH")]


# ---------------------------------------------------------------------------
# progress: elapsed and time left on a terminal, nothing on a pipe
# ---------------------------------------------------------------------------

def test_progress_text_estimates_time_left():
    from geoanim.progress import Progress, format_duration
    now = [100.0]
    p = Progress("work", total=4, enabled=False, clock=lambda: now[0])
    now[0] += 10.0
    p(1)
    assert p.text().endswith("1/4  0:10 elapsed, 0:30 left")
    now[0] += 20.0
    p(3)
    assert p.text().endswith("3/4  0:30 elapsed, 0:10 left")
    p(4)
    assert "left" not in p.text()
    assert format_duration(3725) == "1:02:05" and format_duration(59.6) == "1:00"


def _run_on_pty(*args, env=None):
    """Run the CLI with stderr on a pseudo-terminal; returns (status, text written there)."""
    master, slave = os.openpty()
    e = dict(os.environ, PYTHONPATH=str(ROOT / "src"), GEOANIM_PROGRESS_DELAY="0")
    e.update(env or {})
    chunks = []

    def reader():
        while True:
            try:
                b = os.read(master, 4096)
            except OSError:
                break
            if not b:
                break
            chunks.append(b)

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    try:
        p = subprocess.run([sys.executable, "-m", "geoanim", *map(str, args)], stderr=slave,
                           stdout=subprocess.DEVNULL, env=e, timeout=600)
    finally:
        os.close(slave)
    t.join(timeout=10)
    os.close(master)
    return p.returncode, b"".join(chunks).decode(errors="replace")


def test_progress_on_a_terminal_with_time_left_and_not_on_a_pipe(tmp_path):
    from test_cli import make_bvh
    src = tmp_path / "long.bvh"              # an encode of about a second: the bar is redrawn
    src.write_bytes(make_bvh(frames=3000, joints=20))
    args = ("encode", src, "-o", tmp_path / "w.geoanim")
    rc, tty = _run_on_pty(*args)
    assert rc == 0, tty
    assert "\r" in tty and "elapsed" in tty and " left" in tty, tty
    assert re.search(r"encode long\.bvh \[[#-]{24}\] \d+/100 ", tty), tty
    assert tty.rstrip("\r\n").endswith("s") or "->" in tty     # the summary line follows
    piped = run_cli(*args[:3], tmp_path / "w2.geoanim", *args[4:], env={"GEOANIM_PROGRESS_DELAY": "0"})
    assert piped.returncode == 0
    err = piped.stderr.decode()
    assert "\r" not in err and "elapsed" not in err and len(_err_lines(piped)) == 1


def test_progress_of_default_encode_has_time_left(tmp_path):
    rc, tty = _run_on_pty("encode", WALK, "-o", tmp_path / "w.geoanim", "--step", "4")
    assert rc == 0, tty
    assert re.search(r"encode walk\.bvh \[[#-]{24}\] ([1-9]|[1-9]\d)/100  \d+:\d\d elapsed, \d+:\d\d left",
                     tty), tty


def test_progress_of_eval_and_batch_on_a_terminal(tmp_path, clip_tree):
    (clip_tree / "a" / "bad.bvh").unlink()
    rc, tty = _run_on_pty("encode", clip_tree, "-o", tmp_path / "out", "--step", "4", "-j", "2")
    assert rc == 0, tty
    assert re.search(r"encode \[[#-]{24}\] [0-3]/3  \d+:\d\d elapsed", tty), tty
    rc, tty = _run_on_pty("eval", WALK, "--step", "4,8", "--methods", "slerp,geodesic")
    assert rc == 0, tty
    assert re.search(r"eval walk\.bvh \[[#-]{24}\] \d/4  \d+:\d\d elapsed", tty), tty
    rc, tty = _run_on_pty("-q", "eval", WALK, "--step", "8", "--methods", "slerp")
    assert rc == 0 and "elapsed" not in tty


# ---------------------------------------------------------------------------
# re-encoding a .geoanim
# ---------------------------------------------------------------------------

def test_reencoding_a_container_needs_force(tmp_path):
    first = tmp_path / "w.geoanim"
    assert run_cli("encode", short_bvh(tmp_path / "s.bvh"), "-o", first, "--step", "4").returncode == 0
    again = tmp_path / "again.geoanim"
    line = _one_error(run_cli("encode", first, "-o", again))
    assert line.startswith(f"geoanim: error: {first}: is already a .geoanim container")
    assert "generation" in line and "--force" in line
    assert not again.exists()
    p = run_cli("encode", first, "-o", again, "--force", "--step", "4", "--json")
    assert p.returncode == 0, p.stderr
    assert "error vs the decoded .geoanim input, not its original" in p.stderr.decode()
    assert json.loads(p.stdout)["reencoded"] is True
    assert again.read_bytes()[:8] == b"GEOANIM\x00"


def test_decode_folder_input_needs_format(tmp_path):
    (tmp_path / "enc").mkdir()
    assert run_cli("encode", short_bvh(tmp_path / "s.bvh"), "-o", tmp_path / "enc" / "s.geoanim",
                   "--step", "4").returncode == 0
    p = run_cli("decode", tmp_path / "enc", "-o", tmp_path / "back")
    assert p.returncode == 2 and "Error: an output folder needs --format" in p.stderr.decode()
    assert not (tmp_path / "back").exists()
