"""Decoded frames of a version-1 geodesic container, a range of frames at a time.

:class:`ContainerRows` gives the rows of ``decode_contents(c)`` at the source rate (the clip
:func:`geoanim.decode.decode_bytes` returns, after the clip's normalization and hemisphere
continuity) for frames ``a .. b - 1`` without decoding the whole clip: the encoder's
verification measures every frame of a candidate container in pieces of a fixed size, so its
memory does not grow with the clip.  The decoder's own functions do the work
(:func:`geoanim.decode.fill_masked_keys`, :func:`geoanim.curves.sampling.sample_rotations`,
:func:`geoanim.curves.sampling.sample_vectors`) on the keys around the range; the piecewise
geodesic is local to each segment, so each row has the same value as in the whole decode.
"""

from __future__ import annotations

import numpy as np

from ..core import quaternion as qm
from ..curves.keys import check_keys
from ..curves.sampling import sample_rotations, sample_vectors
from ..decode import fill_masked_keys
from ..errors import GeoanimError

__all__ = ["ContainerRows", "KEY_BLOCK"]

KEY_BLOCK = 1 << 12
"""Keys per block of the key normalization and hemisphere parity (memory)."""


class ContainerRows:
    """``rows(a, b)`` -> ``(rotations (b-a, J, 4), translations (b-a, J, 3), scales or None)``:
    frames ``a .. b - 1`` of the decoded container ``c`` (:class:`~geoanim.format.container.Contents`)
    at its source rate, equal to the same rows of ``decode_contents(c, metric=metric,
    interp=interp)``.  Ranges asked in order (each starting where the last ended, from 0)
    carry the hemisphere continuity of the whole clip, so the rotations are equal bit for
    bit; any other range is equal up to the sign of each quaternion.

    ``metric``: ``(beta, gamma, side)`` overriding every bone's stored metric (as the
    decoder's ``metric``); ``interp``: the interpolation mode, which must be ``geodesic``;
    ``own``: ``c`` is not used elsewhere, so the keys a per-bone key mask drops are filled in
    ``c.rotations`` itself (:func:`geoanim.decode.fill_masked_keys`, no copy: memory)."""

    def __init__(self, c, metric=None, interp=None, own=False):
        mode = interp or c.interp
        if mode != "geodesic":
            raise ValueError(f"ContainerRows decodes the geodesic mode only (got {mode!r})")
        J = c.joints
        if metric is not None:
            b, g, s = metric
            self.beta, self.gamma = np.full(J, float(b)), np.full(J, float(g))
            self.side = np.full(J, int(s), dtype=np.int8)
        else:
            self.beta, self.gamma, self.side = c.beta, c.gamma, c.side
        self.c = c
        self.F, self.J = int(c.frames), J
        self.kf = np.asarray(c.key_frames)
        self.kff = self.kf.astype(np.float64)
        self.const = np.asarray(c.rot_const, dtype=bool)
        self.keyed = np.nonzero(~self.const)[0]
        self.krot = fill_masked_keys(c, self.beta, self.gamma, self.side, in_place=own)
        self.parity = self._parity()
        self.last = None            # last row returned (continuity carry)
        self.next = 0               # the frame a range must start at to carry it

    def _keys(self, k0, k1):
        """Keyed bones' keys ``k0 .. k1 - 1`` as the geodesic mode reads them: normalized by
        ``check_keys`` (bit for bit the same per key)."""
        return check_keys(self.kff[k0:k1], self.krot[k0:k1][:, self.keyed], self.kff[:1])[1]

    def _parity(self):
        """(K, T) int8: 1 where ``align_next`` over all the keys flips a key (cumulative
        hemisphere parity), computed :data:`KEY_BLOCK` keys at a time."""
        K, T = len(self.kf), len(self.keyed)
        par = np.zeros((K, T), dtype=np.int8)
        prev, acc = None, np.zeros(T, dtype=np.int64)
        for k0 in range(0, K if T else 0, KEY_BLOCK):
            k1 = min(K, k0 + KEY_BLOCK)
            blk = self._keys(k0, k1)
            ref = blk[:-1] if prev is None else np.concatenate([prev[None], blk[:-1]], axis=0)
            d = np.sum((blk[1:] if prev is None else blk) * ref, axis=-1) < 0
            c = np.cumsum(d, axis=0) + acc
            if prev is None:
                par[k0 + 1:k1] = c % 2
            else:
                par[k0:k1] = c % 2
            if len(c):
                acc = c[-1]
            prev = blk[-1].copy()
        return par

    def __call__(self, a, b):
        a, b = int(a), int(b)
        x = np.arange(a, b, dtype=np.float64)
        n, J, kf = len(x), self.J, self.kf
        K = len(kf)
        rot = np.empty((n, J, 4))
        rot[:, self.const] = self.krot[0, self.const][None]
        keyed = self.keyed
        if len(keyed) and n:
            ki = np.minimum(np.searchsorted(kf, x), K - 1)
            hit = kf[ki] == x
            if np.any(hit):
                rot[np.ix_(np.nonzero(hit)[0], keyed)] = self.krot[ki[hit]][:, keyed]
            if not np.all(hit):
                miss = np.nonzero(~hit)[0]
                xs = x[miss]
                k0 = max(0, int(np.searchsorted(self.kff, xs.min(), side="right")) - 1)
                k1 = min(K, int(np.searchsorted(self.kff, xs.max(), side="left")) + 1)
                k1 = max(k1, min(K, k0 + 2))
                # the keys aligned as over the whole clip (the same geodesics bit for bit)
                kq = self._keys(k0, k1) * (1.0 - 2.0 * self.parity[k0:k1])[..., None]
                rot[np.ix_(miss, keyed)] = sample_rotations(
                    "geodesic", kf[k0:k1], kq, xs, self.beta[keyed], self.gamma[keyed], self.side[keyed])
        if not np.all(np.isfinite(rot)):
            raise GeoanimError("decoding produced non-finite rotations")
        tr = sample_vectors(kf, self.c.translations, x)
        sc = sample_vectors(kf, self.c.scales, x) if self.c.scales is not None else None
        rot = self._continue(rot, a == self.next)
        self.next = b
        return rot, tr, sc

    def _continue(self, blk, carry):
        """The clip's normalization and hemisphere continuity (:func:`geoanim.core.quaternion.
        normalize_continuous`), carried from the previous range when ``carry``."""
        prev = self.last if carry else None
        last = qm.normalize_continuous_block(blk, prev)
        if len(blk):
            self.last = last
        return blk
