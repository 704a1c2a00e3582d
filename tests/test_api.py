"""The public API (``import geoanim``): read, encode, decode, write give what the command line
gives, and importing the package does not load the encoder."""

import os
import pathlib
import subprocess
import sys

import numpy as np

import geoanim

ROOT = pathlib.Path(__file__).resolve().parent.parent
REF = ROOT / "tests" / "reference"


def test_public_names():
    assert sorted(geoanim.__all__) == sorted(["encode", "decode", "open", "read", "write", "Clip", "Skeleton",
                                              "GeoanimError", "__version__"])
    for name in geoanim.__all__:
        assert getattr(geoanim, name) is not None
    assert callable(geoanim.decode) and callable(geoanim.encode)


def test_encode_decode_match_the_reference():
    clip = geoanim.read(str(ROOT / "samples" / "walk.bvh"))
    assert isinstance(clip, geoanim.Clip)
    data, report = geoanim.encode(clip)
    assert data == (REF / "walk_smooth.geoanim").read_bytes()       # what `geoanim encode` writes
    assert report["bytes"] == len(data) and report["interp"] == "smooth"
    assert set(report["decoded"]) >= {"q_rot_deg", "q_loc_rel"} and "geodesic" not in report
    back = geoanim.decode(data)
    with np.load(REF / "walk_smooth.npz") as want:
        assert back.rotations.tobytes() == want["rotations"].tobytes()
        assert back.translations.tobytes() == want["translations"].tobytes()


def test_write_and_read_back(tmp_path):
    back = geoanim.decode((REF / "walk_geodesic.geoanim").read_bytes())
    out = tmp_path / "walk.bvh"
    geoanim.write(back, str(out))
    again = geoanim.read(str(out))
    assert again.frames == back.frames and again.joints == back.joints
    np.testing.assert_allclose(np.abs(np.sum(again.rotations * back.rotations, axis=-1)), 1.0, atol=1e-6)


def test_bad_input_is_a_geoanim_error(tmp_path):
    bad = tmp_path / "x.geoanim"
    bad.write_bytes(b"GEOANIM\x00" + b"\x00" * 10)
    try:
        geoanim.read(str(bad))
    except geoanim.GeoanimError as e:
        assert "x.geoanim" in str(e)
    else:
        raise AssertionError("a truncated container was read")


def test_import_is_light_and_decode_stays_the_function():
    code = ("import sys, geoanim\n"
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('geoanim'))), 'numpy' in sys.modules)\n"
            "import geoanim.decode\n"
            "print(callable(geoanim.decode), sys.modules['geoanim.decode'].__name__)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    first, second = out.splitlines()
    assert first == "geoanim geoanim.errors False"          # no NumPy before the first call
    assert second == "True geoanim.decode"
