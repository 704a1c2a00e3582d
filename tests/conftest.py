"""Shared test fixtures: the corpus location and helpers to run the CLI."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
CORPUS = pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus")).resolve()
SAMPLES = ROOT / "samples"


def corpus_dir(sub: str = "") -> pathlib.Path:
    """The corpus folder (or a sub-folder); skips the test when it is absent."""
    d = CORPUS / sub if sub else CORPUS
    if not d.is_dir():
        pytest.skip(f"corpus not found at {d} (set GEOANIM_CORPUS to the shared corpus folder)")
    return d


def corpus_files(sub: str, *patterns):
    """Sorted corpus files under ``sub`` matching glob patterns, for parametrize
    (empty list when the corpus is absent; the test then skips via corpus_dir)."""
    d = CORPUS / sub
    if not d.is_dir():
        return []
    out = set()
    for pat in patterns:
        out.update(d.rglob(pat))
    return sorted(out)


def run_cli(*args, input=None, check=False, cwd=None, env=None):
    """Run ``python -m geoanim ARGS`` in a subprocess; returns CompletedProcess (bytes)."""
    e = dict(os.environ)
    e.setdefault("PYTHONPATH", str(ROOT / "src"))
    if env:
        e.update(env)
    p = subprocess.run([sys.executable, "-m", "geoanim", *map(str, args)], input=input,
                       capture_output=True, cwd=cwd, env=e, timeout=600)
    if check and p.returncode != 0:
        raise AssertionError(f"geoanim {' '.join(map(str, args))} exited {p.returncode}:\n"
                             f"{p.stderr.decode(errors='replace')}")
    return p


# random draws shared by the geodesic tests (numpy imported here only for them)
def rand_quat(rng, n):
    """(n, 4) unit quaternions, uniform on SO(3)."""
    import numpy as np
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rand_rotvec(rng, n, max_angle):
    """(n, 3) rotation vectors, uniform direction, angle uniform in [0, max_angle)."""
    import numpy as np
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=-1, keepdims=True) * rng.uniform(0, max_angle, (n, 1))


def loguniform(rng, lo, hi, n):
    """(n,) draws log-uniform in [lo, hi)."""
    import numpy as np
    return np.exp(rng.uniform(np.log(lo), np.log(hi), n))


def rand_pairs(rng, n, max_angle, lo, hi):
    """``(p, q, beta, gamma, side)``: n random keyframe pairs, relative angle uniform in
    [0, max_angle), metrics log-uniform in [lo, hi), sides 0/1."""
    from geoanim import quaternion as Q
    p = rand_quat(rng, n)
    q = Q.mul(p, Q.from_rotvec(rand_rotvec(rng, n, max_angle)))
    return p, q, loguniform(rng, lo, hi, n), loguniform(rng, lo, hi, n), rng.integers(0, 2, n)
