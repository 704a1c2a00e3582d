"""core.indices: NumPy's values for sets of integer indices, without importing numpy.ma."""

import subprocess
import sys

import numpy as np

from conftest import ROOT
from geoanim.core import indices as ix


def test_same_values_and_types_as_numpy():
    rng = np.random.default_rng(1)
    for _ in range(3000):
        n = int(rng.integers(0, 30))
        a = rng.integers(-5, 40, size=int(rng.integers(0, 12)))
        b = rng.integers(0, 40, size=int(rng.integers(0, 5)))
        for got, ref in ((ix.unique(a), np.unique(a)), (ix.union(a, b), np.union1d(a, b)),
                         (ix.union(a, list(b)), np.union1d(a, list(b))),
                         (ix.unique(a.reshape(-1, 1)), np.unique(a.reshape(-1, 1)))):
            assert got.dtype == ref.dtype and np.array_equal(got, ref), (a, b)
        inside = a[(a >= 0) & (a < n)]
        got, ref = ix.others(n, inside), np.setdiff1d(np.arange(n), inside)
        assert got.dtype == ref.dtype and np.array_equal(got, ref), (n, inside)
    x = np.array([3, 1, 3])
    ix.unique(x)
    assert x.tolist() == [3, 1, 3]                       # the input is not sorted in place


def test_an_encode_does_not_import_numpy_ma():
    """NumPy 2's plain np.unique imports numpy.ma (milliseconds) on first use; the default
    encode forms its index sets without it."""
    code = ("import sys; from geoanim.io.formats import read_clip; from geoanim.encoder.encode import "
            f"encode_clip; c = read_clip({str(ROOT / 'samples' / 'walk.bvh')!r}); encode_clip(c, max_error='0.1%'); "
            "print('numpy.ma' in sys.modules)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT / "src"), "PATH": "/usr/bin:/bin"}, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "False"
