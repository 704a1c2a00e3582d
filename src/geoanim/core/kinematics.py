"""Forward kinematics: local joint transforms to world space.

Pure functions on arrays.  A joint's world transform is its parent's world
transform composed with its local one, ``x -> t + R (s * x)``; parents come
before children, so one pass over the joints suffices.  Vectorised over frames.
"""

from __future__ import annotations

import numpy as np

from . import quaternion as qm

__all__ = ["forward"]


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
