"""The batched LINEAR key search (gltf_cubic.linear_keys_many) against the one-segment-at-a-time
reference (linear_keys_reference), bit for bit: keys, stored and decoded values."""

import numpy as np
import pytest

from geoanim.io.gltf_cubic import BYTE, FLOAT, SHORT, linear_keys, linear_keys_many, linear_keys_reference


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
