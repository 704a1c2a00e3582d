"""Shared test fixtures: the corpus location and helpers to run the CLI."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
CORPUS = pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus")).resolve()
SAMPLES = ROOT / "samples"

# subprocesses run in other folders: a relative PYTHONPATH (``PYTHONPATH=src pytest``) is made absolute
if os.environ.get("PYTHONPATH"):
    os.environ["PYTHONPATH"] = os.pathsep.join(str(pathlib.Path(p).resolve())
                                               for p in os.environ["PYTHONPATH"].split(os.pathsep) if p)


def corpus_dir(sub: str = "") -> pathlib.Path:
    """The corpus folder (or a sub-folder); skips the test when it is absent."""
    d = CORPUS / sub if sub else CORPUS
    if not d.is_dir():
        pytest.skip(f"corpus not found at {d} (set GEOANIM_CORPUS to the shared corpus folder;"
                    " default ../shared/corpus beside the checkout)")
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


def corpus_skip_reason(sub: str = "") -> str:
    """Why a test over corpus files has no input: the folder searched and the variable."""
    d = CORPUS / sub if sub else CORPUS
    if not CORPUS.is_dir():
        return (f"corpus not found at {CORPUS} (set GEOANIM_CORPUS to the shared corpus folder;"
                " default ../shared/corpus beside the checkout)")
    return (f"no matching files in the corpus at {d} (GEOANIM_CORPUS={CORPUS}; is it the"
            " complete shared corpus?)")


def pytest_collection_modifyitems(config, items):
    """A test parametrized over corpus files gets an empty parameter set when the corpus
    is absent; pytest's own skip reason for it ("got empty parameter set ...") names
    neither the cause nor the variable, so it is replaced by :func:`corpus_skip_reason`."""
    for item in items:
        for mark in item.iter_markers(name="skip"):
            reason = mark.kwargs.get("reason", mark.args[0] if mark.args else "")
            if str(reason).startswith("got empty parameter set"):
                item.add_marker(pytest.mark.skip(reason=corpus_skip_reason()), append=False)
                break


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
    from geoanim.core import quaternion as Q
    p = rand_quat(rng, n)
    q = Q.mul(p, Q.from_rotvec(rand_rotvec(rng, n, max_angle)))
    return p, q, loguniform(rng, lo, hi, n), loguniform(rng, lo, hi, n), rng.integers(0, 2, n)


# ---------------------------------------------------------------------------
# smooth-mode helpers shared by test_smooth.py, test_rates.py, test_smooth_codec.py
# ---------------------------------------------------------------------------

def chain_clip(F=41, J=4, seed=7, const=(), move_root=False):
    """A chain of J joints (unit offsets along y) at 30 fps with smooth random rotations;
    the joints in ``const`` hold their first rotation; with ``move_root`` the root has a
    smoothly varying translation."""
    import numpy as np
    from geoanim.core import quaternion as qm
    from geoanim.clip import Clip, Skeleton
    rng = np.random.default_rng(seed)
    sk = Skeleton(names=[f"j{i}" for i in range(J)], parents=np.arange(J) - 1,
                  offsets=np.r_[[[0.0, 0.0, 0.0]], np.tile([[0.0, 1.0, 0.0]], (J - 1, 1))])
    t = np.arange(F) / 30.0
    w = rng.normal(size=(J, 3, 3))
    rv = (np.sin(t[:, None, None, None] * np.array([2.0, 3.1, 4.7])[None, None, None, :])
          * w[None]).sum(-1) * 0.6 + 0.01 * rng.normal(size=(F, J, 3))
    for j in const:
        rv[:, j] = rv[0, j]
    tr = np.broadcast_to(sk.offsets, (F, J, 3)).copy()
    if move_root:
        tr[:, 0] = np.stack([0.8 * np.sin(2.3 * t), 0.5 + 0.3 * np.cos(3.7 * t), 1.5 * t + 0.2 * t ** 2],
                            -1)
    return Clip(skeleton=sk, fps=30.0, rotations=qm.from_rotvec(rv), translations=tr)


def perturbations(f, o, rng, scales, n):
    """``(d, f(o + d), f(o - d))`` for ``n`` random directions ``d`` (normal, times each of
    ``scales``) drawn from ``rng``: the probes of a least-squares minimum check."""
    for sc in scales:
        for _ in range(n):
            d = rng.normal(size=o.shape) * sc
            yield d, f(o + d), f(o - d)


def one_sided_velocity(fn, t0, h):
    """Body angular velocities ``(left, right, q(t0))`` just before and just after the
    times ``t0`` of the curve ``fn(times) -> (T, J, 4)`` (second-order one-sided FD)."""
    import numpy as np
    from geoanim.core import quaternion as qm
    T = np.concatenate([t0 - 2 * h, t0 - h, t0, t0 + h, t0 + 2 * h])
    q = fn(T)
    n = t0.shape[0]
    qm2, qm1, q0, qp1, qp2 = (q[i * n:(i + 1) * n] for i in range(5))
    qm2, qm1, qp1, qp2 = (qm.make_continuous(np.stack([q0, x]), axis=0)[1] for x in (qm2, qm1, qp1, qp2))
    dl = (3 * q0 - 4 * qm1 + qm2) / (2 * h)
    dr = (-3 * q0 + 4 * qp1 - qp2) / (2 * h)
    wl = 2 * qm.mul(qm.conj(q0), dl)[..., 1:]
    wr = 2 * qm.mul(qm.conj(q0), dr)[..., 1:]
    return wl, wr, q0


def rebuild_container(payload: bytes, major=1, minor=2) -> bytes:
    """An uncompressed container with the given payload and a valid checksum."""
    import struct
    import zlib
    from geoanim.format import container as ct
    head = ct.MAGIC + struct.pack("<HHB3xQQ", major, minor, 0, len(payload), len(payload))
    body = head + payload
    return body + struct.pack("<I", zlib.crc32(body))


def with_sections(payload: bytes, replace=None, drop=(), add=None) -> bytes:
    """The payload with some section bodies replaced (tag -> body), dropped or added."""
    from geoanim.format import container as ct
    replace = replace or {}
    out = []
    for name, (flags, body) in ct.read_sections(payload).items():
        if name in drop:
            continue
        out.append(ct.section(name.encode(), replace.get(name, body), bool(flags & 1)))
    for name, body in (add or {}).items():
        out.append(ct.section(name.encode(), body, False))
    return b"".join(out)


def assert_refused_by_cli(bad, tmp_path):
    """``geoanim info`` and ``geoanim decode`` of the file ``bad`` (in ``tmp_path``) exit 2 with
    one ``geoanim: error:`` line naming it, and leave no other file in ``tmp_path``."""
    for args in (("info", bad), ("decode", bad, "-o", tmp_path / "x.bvh")):
        r = run_cli(*args)
        err = r.stderr.decode(errors="replace").strip().splitlines()
        assert r.returncode == 2, (args, r.stderr)
        assert len(err) == 1 and err[0].startswith("geoanim: error:"), err
        assert bad.name in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == [bad.name]    # no output, no temp
