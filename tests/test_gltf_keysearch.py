"""The batched key searches against their one-segment-at-a-time references, bit for bit: LINEAR
(gltf_cubic.linear_keys_many vs linear_keys_reference: keys, stored and decoded values) and
CUBICSPLINE (fit_segments vs fit_segment, cubic_keys_many vs cubic_keys_reference: keys, values,
tangents)."""

import numpy as np
import pytest

from geoanim.io.gltf_cubic import (BYTE, FLOAT, QUANT, SHORT, cubic_keys, cubic_keys_many, cubic_keys_reference,
                                  fit_segment, fit_segments, linear_keys, linear_keys_many,
                                  linear_keys_reference)


def _same(r, n):
    if r is None or n is None:
        return r is None and n is None
    return (np.array_equal(r[0], n[0]) and r[1].dtype == n[1].dtype and r[1].tobytes() == n[1].tobytes()
            and r[2].dtype == n[2].dtype and r[2].tobytes() == n[2].tobytes())


def _walk(rng, F, n, scale):
    x = np.cumsum(rng.normal(size=(F, n)) * scale, axis=0) + rng.normal(size=n)
    return x


def _rotations(rng, F, scale):
    q = _walk(rng, F, 4, scale)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[1:] *= np.sign(np.sum(q[1:] * q[:-1], axis=1))[:, None]
    return np.ascontiguousarray(q)


def _problems(seed):
    rng = np.random.default_rng(seed)
    probs = []
    for k in range(12):
        F = int(rng.integers(2, 160))
        scale = 10 ** rng.uniform(-4, -1)
        rot = bool(k % 3)
        tg = _rotations(rng, F, scale) if rot else _walk(rng, F, 3, scale)
        if k == 5:
            tg[F // 2:] = tg[F // 2]                       # a held stretch: long segments
        if k == 7:
            tg[:, 0] = 0.0                                 # zero components
        for tol in (10 ** rng.uniform(-5, -1.5), 10 ** rng.uniform(-3, -0.5)):
            for ct in ((BYTE, SHORT, FLOAT) if rot else (FLOAT,)):
                for fit in (True, False):
                    probs.append((tg, rot, ct, tol, fit))
    return probs


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_search_matches_reference(seed):
    probs = _problems(seed)
    new = linear_keys_many(probs)
    for p, n in zip(probs, new):
        assert _same(linear_keys_reference(*p), n), p[1:]


def test_single_search_and_short_channels():
    rng = np.random.default_rng(3)
    for F in (1, 2, 3, 5):
        tg = _rotations(rng, F, 0.2)
        for ct in (BYTE, SHORT, FLOAT):
            for fit in (True, False):
                assert _same(linear_keys_reference(tg, True, ct, 1e-4, fit), linear_keys(tg, True, ct, 1e-4, fit))


def test_corpus_clip_matches_reference(corpus_dir=None):
    import os
    corpus = os.environ.get("GEOANIM_CORPUS")
    path = corpus and os.path.join(corpus, "bvh", "games-105", "walk60.bvh")
    if not path or not os.path.exists(path):
        pytest.skip("GEOANIM_CORPUS not set")
    from geoanim.io import gltf_compact as gc
    from geoanim.io.formats import read_clip
    clip = read_clip(path)
    probs = []
    for j, pth, tg in gc._targets(clip)[:12]:
        rot = pth == "rotation"
        for tol in (3e-4, 3e-3):
            for fit in (True, False):
                probs.append((tg, rot, SHORT if rot else FLOAT, tol if rot else tol * 10, fit))
    for p, n in zip(probs, linear_keys_many(probs)):
        assert _same(linear_keys_reference(*p), n)


def _same_all(r, n):
    if r is None or n is None:
        return r is None and n is None
    return all(a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes() for a, b in zip(r, n))


@pytest.mark.parametrize("seed", [0, 1])
def test_batched_segment_fits_match_fit_segment(seed):
    rng = np.random.default_rng(seed)
    for trial in range(60):
        T, N, rot = int(rng.integers(2, 70)), int(rng.integers(1, 6)), bool(trial % 2)
        n = 4 if rot else 3
        scale = 10 ** rng.uniform(-3, 0)
        seg = np.cumsum(rng.normal(size=(N, T, n)) * scale, axis=1) + rng.normal(size=(N, 1, n))
        if rot:
            seg /= np.linalg.norm(seg, axis=-1, keepdims=True)
        if trial % 7 == 0:
            seg[:, :, 0] = 0.0
        v0 = seg[:, 0] + rng.normal(size=(N, n)) * scale * 0.1
        xs = ((np.arange(T)[None] + rng.integers(0, 300, size=(N, 1))) / 30.0).astype("<f4").astype(np.float64)
        cts = rng.choice([FLOAT, BYTE, SHORT] if rot else [FLOAT], size=N)
        err, v1s, v1d, m0, m1 = fit_segments(seg, v0, xs, rot, cts == FLOAT,
                                             np.array([QUANT.get(int(c), 1.0) for c in cts]))
        for i in range(N):
            r = fit_segment(seg[i], v0[i], xs[i], rot, int(cts[i]))
            assert np.asarray(r[0], dtype=np.float64).tobytes() == v1s[i].tobytes()
            assert r[1].tobytes() == v1d[i].tobytes()
            assert r[2].tobytes() == m0[i].tobytes() and r[3].tobytes() == m1[i].tobytes()
            assert np.float64(r[4]).tobytes() == err[i].tobytes()


@pytest.mark.parametrize("seed", [0, 1])
def test_batched_cubic_search_matches_reference(seed):
    rng = np.random.default_rng(seed)
    probs = []
    for k in range(10):
        F, rot = int(rng.integers(2, 90)), bool(k % 3)
        tg = _rotations(rng, F, 10 ** rng.uniform(-3, -1)) if rot else _walk(rng, F, 3, 10 ** rng.uniform(-3, -1))
        if k == 4:
            tg[F // 2:] = tg[F // 2]
        xs = (np.arange(F) / 30.0).astype("<f4").astype(np.float64)
        for tol in (10 ** rng.uniform(-4, -2), 10 ** rng.uniform(-3, -1)):
            for ct in ((BYTE, SHORT, FLOAT) if rot else (FLOAT,)):
                probs.append((tg, xs, rot, ct, tol))
    for p, n in zip(probs, cubic_keys_many(probs)):
        assert _same_all(cubic_keys_reference(*p), n)
    assert _same_all(cubic_keys_reference(*probs[0]), cubic_keys(*probs[0]))


def test_corpus_clip_cubic_matches_reference():
    import os
    corpus = os.environ.get("GEOANIM_CORPUS")
    path = corpus and os.path.join(corpus, "bvh", "games-105", "walk60.bvh")
    if not path or not os.path.exists(path):
        pytest.skip("GEOANIM_CORPUS not set")
    from geoanim.io import gltf_compact as gc
    from geoanim.io.formats import read_clip
    clip = read_clip(path)
    win = clip.copy_with(rotations=clip.rotations[:40], translations=clip.translations[:40],
                         scales=None if clip.scales is None else clip.scales[:40])
    clip2, times2 = gc.halves(win, np.arange(40) / win.fps)
    probs = []
    for j, pth, tg in gc._targets(clip2)[:8]:
        rot = pth == "rotation"
        for tol in (3e-4, 3e-3):
            probs.append((tg, times2, rot, SHORT if rot else FLOAT, tol if rot else tol * 10))
    for p, n in zip(probs, cubic_keys_many(probs)):
        assert _same_all(cubic_keys_reference(*p), n)
