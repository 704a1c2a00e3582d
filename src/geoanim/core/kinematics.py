"""Forward kinematics: local joint transforms to world space.

Pure functions on arrays.  A joint's world transform is its parent's world
transform composed with its local one, ``x -> t + R (s * x)``; parents come
before children, so one pass over the joints suffices.  Vectorised over frames.
"""

from __future__ import annotations

import numpy as np

from . import quaternion as qm

__all__ = ["forward", "linear_forward", "update_linear_forward", "depths"]


def forward(parents, rotations, translations, scales=None):
    """World positions, rotations and linear parts of every joint.

    parents:       (J,) parent indices, -1 for roots, parents before children.
    rotations:     (..., J, 4) local unit quaternions (w, x, y, z).
    translations:  (..., J, 3) local translations.
    scales:        (..., J, 3) local scales, or None for all ones.

    Returns ``(positions (..., J, 3), world_rotations (..., J, 4), linear)``
    where ``linear`` is ``None`` without scales, else the (..., J, 3, 3) world
    linear maps (rotation times scale, exact also for non-uniform scales).
    """
    parents = np.asarray(parents)
    rotations = np.asarray(rotations, dtype=np.float64)
    translations = np.asarray(translations, dtype=np.float64)
    J = parents.shape[0]
    pos = np.empty(translations.shape)
    rot = np.empty(rotations.shape)
    if scales is None:
        for j in range(J):
            p = parents[j]
            if p < 0:
                pos[..., j, :] = translations[..., j, :]
                rot[..., j, :] = rotations[..., j, :]
            else:
                pos[..., j, :] = pos[..., p, :] + qm.rotate(rot[..., p, :], translations[..., j, :])
                rot[..., j, :] = qm.mul(rot[..., p, :], rotations[..., j, :])
        return pos, rot, None
    scales = np.asarray(scales, dtype=np.float64)
    local = qm.to_matrix(rotations) * scales[..., None, :]
    lin = np.empty(local.shape)
    for j in range(J):
        p = parents[j]
        if p < 0:
            pos[..., j, :] = translations[..., j, :]
            rot[..., j, :] = rotations[..., j, :]
            lin[..., j, :, :] = local[..., j, :, :]
        else:
            pos[..., j, :] = pos[..., p, :] + np.einsum("...ab,...b->...a", lin[..., p, :, :],
                                                        translations[..., j, :])
            rot[..., j, :] = qm.mul(rot[..., p, :], rotations[..., j, :])
            lin[..., j, :, :] = lin[..., p, :, :] @ local[..., j, :, :]
    return pos, rot, lin


def depths(parents) -> np.ndarray:
    """(J,) depth of each joint in its tree (roots 0); ``parents[j] < j``."""
    lev = np.zeros(len(parents), dtype=np.int64)
    for j, p in enumerate(parents):
        lev[j] = 0 if p < 0 else lev[p] + 1
    return lev


def _carry(lin, t):
    """``lin @ t`` for (..., 3, 3) maps and (..., 3) vectors, as a sum of columns."""
    return lin[..., 0] * t[..., 0, None] + lin[..., 1] * t[..., 1, None] + lin[..., 2] * t[..., 2, None]


def _local_linear(rotations, scales):
    loc = qm.to_matrix(rotations)
    return loc if scales is None else loc * scales[..., None, :]


def linear_forward(parents, rotations, translations, scales=None):
    """World linear maps and positions, one tree level at a time.

    parents:       (J,) parent indices, -1 for roots, parents before children.
    rotations:     (M, J, 4) local unit quaternions (w, x, y, z).
    translations:  (M, J, 3) local translations.
    scales:        (M, J, 3) local scales, or None for all ones.

    Returns ``(linear (M, J, 3, 3), positions (M, J, 3))``: the same transforms as
    :func:`forward`, the joints of one depth computed together (fast for the many
    candidate poses of the encoder's choice).
    """
    M, J = rotations.shape[:2]
    loc = _local_linear(rotations, scales)
    lin = np.empty((M, J, 3, 3))
    pos = np.empty((M, J, 3))
    parents = np.asarray(parents)
    depth = depths(parents)
    for L in range(int(depth.max()) + 1 if len(parents) else 0):
        jj = np.nonzero(depth == L)[0]
        if L == 0:
            lin[:, jj] = loc[:, jj]
            pos[:, jj] = translations[:, jj]
        else:
            pp = parents[jj]
            lp = lin[:, pp]                                                 # (M, n, 3, 3)
            lin[:, jj] = np.matmul(lp, loc[:, jj])
            pos[:, jj] = pos[:, pp] + _carry(lp, translations[:, jj])
    return lin, pos


def update_linear_forward(parents, joints, lin, pos, rotations, translations, scales=None):
    """Recompute, in place, the world transforms of :func:`linear_forward` at ``joints``
    (parents before children; e.g. a joint and its subtree after its rotation changed)."""
    for d in joints:
        p = parents[d]
        loc = _local_linear(rotations[:, d], None if scales is None else scales[:, d])
        if p < 0:
            lin[:, d] = loc
            pos[:, d] = translations[:, d]
        else:
            lp = lin[:, p]
            lin[:, d] = np.matmul(lp, loc)
            pos[:, d] = pos[:, p] + _carry(lp, translations[:, d])
