"""The transform (shell) error of a decoded clip against its source, batched in NumPy.

For every frame ``f`` and joint ``j`` the error is the largest distance between
the source and the decoded **object-space** (world) images of four points fixed
to the joint: its origin and the three points at distance ``D`` (the shell
distance) along its local x, y and z axes::

    e[f, j] = max_{p in {0, D e_x, D e_y, D e_z}} | W_src[f, j](p) - W_dec[f, j](p) |

where ``W[f, j](p) = pos[f, j] + M[f, j] p`` is the joint's world transform from
forward kinematics (``x -> t + R (s * x)`` composed from the root down;
``M = R`` without scales, the product of the rotation-times-scale maps of the
chain with scales), so scale is applied to the shell points.  Units are the
clip's.

ACL 2.1's ``qvvf_transform_error_metric`` (``calculate_error``, used for the error
acl_compressor reports) takes the maximum over the three shell points only, not
the origin, composing object-space qvv transforms with ``rtm::qvv_mul`` (equal to
the matrix product here when scales are uniform and positive).  The origin term
can only raise the value: :func:`point_errors` returns the four terms separately
(index 0 = origin, 1..3 = x, y, z) so that ``point_errors(...)[..., 1:].max(-1)``
is ACL's definition and ``point_errors(...).max(-1)`` (= :func:`transform_error`)
the one this benchmark reports for both codecs.

Quaternions are ``(w, x, y, z)`` (geoanim's order).  The functions are pure: no
state, inputs are not modified.
"""

from __future__ import annotations

import numpy as np

# geoanim internals used here (one place, so a module move is a one-line change)
from geoanim.core import quaternion as qm
from geoanim.core.kinematics import forward

__all__ = ["point_errors", "transform_error", "worst"]


def _shell_points(pos, rot, lin, shell):
    """(..., J, 4, 3) world images of the origin and of ``shell * e_k``, k = x, y, z."""
    if lin is None:
        lin = qm.to_matrix(rot)
    shell = np.asarray(shell, dtype=np.float64)
    d = shell[..., None, None] if shell.ndim else shell       # per joint (J,) or scalar
    axes = np.swapaxes(lin, -1, -2) * d                        # row k = M (D e_k)
    return np.concatenate([pos[..., None, :], pos[..., None, :] + axes], axis=-2)


def point_errors(parents, src_rot, src_trans, src_scale, dec_rot, dec_trans, dec_scale, shell):
    """(F, J, 4) distances between source and decoded world points per frame and joint.

    parents:    (J,) parent index, -1 for a root, parents before children.
    *_rot:      (F, J, 4) local rotations, unit quaternions (w, x, y, z).
    *_trans:    (F, J, 3) local translations.
    *_scale:    (F, J, 3) local scales or None (all ones).
    shell:      the shell distance D: a number or (J,) per joint, in clip units.

    Column 0 is the joint origin, columns 1..3 the points ``D e_x``, ``D e_y``,
    ``D e_z`` of the joint's local frame.
    """
    ps, rs, ls = forward(parents, src_rot, src_trans, src_scale)
    pd, rd, ld = forward(parents, dec_rot, dec_trans, dec_scale)
    if (ls is None) != (ld is None):       # one side scaled: compare linear maps on both
        ones = np.ones(np.shape(src_trans))
        ps, rs, ls = forward(parents, src_rot, src_trans, ones if src_scale is None else src_scale)
        pd, rd, ld = forward(parents, dec_rot, dec_trans, ones if dec_scale is None else dec_scale)
    a = _shell_points(ps, rs, ls, shell)
    b = _shell_points(pd, rd, ld, shell)
    return np.linalg.norm(a - b, axis=-1)


def transform_error(parents, src_rot, src_trans, src_scale, dec_rot, dec_trans, dec_scale, shell):
    """(F, J) transform error: the largest of :func:`point_errors` over the origin and
    the three shell points, per frame and joint (clip units)."""
    return point_errors(parents, src_rot, src_trans, src_scale,
                        dec_rot, dec_trans, dec_scale, shell).max(axis=-1)


def worst(errors):
    """``(value, frame, joint)`` of the largest entry of an (F, J) error array."""
    errors = np.asarray(errors)
    f, j = np.unravel_index(int(np.argmax(errors)), errors.shape)
    return float(errors[f, j]), int(f), int(j)
