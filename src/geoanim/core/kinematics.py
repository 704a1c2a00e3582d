"""Forward kinematics: local joint transforms to world space.

Pure functions on arrays.  A joint's world transform is its parent's world
transform composed with its local one, ``x -> t + R (s * x)``; parents come
before children, so one pass over the joints suffices.  Vectorised over frames.
"""

from __future__ import annotations

import math
import os

import numpy as np

from . import quaternion as qm

__all__ = ["forward", "linear_forward", "update_linear_forward", "depths", "joint_point_errors"]


def _load_ckernel():
    """The compiled kernels, or None (not built, or ``GEOANIM_NO_CKERNEL=1``, read at import)."""
    if os.environ.get("GEOANIM_NO_CKERNEL") == "1":
        return None
    try:
        from . import _ckernel
    except ImportError:
        return None
    return _ckernel if all(hasattr(_ckernel, f) for f in ("joint_errors", "forward", "shell_points")) else None


_CK = _load_ckernel()


def forward(parents, rotations, translations, scales=None, use_c=True):
    """World positions, rotations and linear parts of every joint.

    parents:       (J,) parent indices, -1 for roots, parents before children.
    rotations:     (..., J, 4) local unit quaternions (w, x, y, z).
    translations:  (..., J, 3) local translations.
    scales:        (..., J, 3) local scales, or None for all ones.

    Returns ``(positions (..., J, 3), world_rotations (..., J, 4), linear)``
    where ``linear`` is ``None`` without scales, else the (..., J, 3, 3) world
    linear maps (rotation times scale, exact also for non-uniform scales).  Without scales
    and with the compiled kernel built (and ``use_c``), one C pass of the same arithmetic
    (bit for bit); otherwise NumPy, the reference.
    """
    parents = np.asarray(parents)
    rotations = np.asarray(rotations, dtype=np.float64)
    translations = np.asarray(translations, dtype=np.float64)
    J = parents.shape[0]
    if (use_c and scales is None and _CK is not None and rotations.size and rotations.ndim >= 2
            and translations.shape == rotations.shape[:-1] + (3,) and rotations.shape[-2] == J):
        # one C pass, the same arithmetic (quaternion.rotate, quaternion.mul)
        pos = np.empty(translations.shape)
        rot = np.empty(rotations.shape)
        _CK.forward(np.ascontiguousarray(parents, dtype=np.int64), np.ascontiguousarray(rotations),
                    np.ascontiguousarray(translations), rot, pos)
        return pos, rot, None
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


def points(pos, wrot, lin, shell, k, use_c=True):
    """(..., J, k, 3) world points of every joint: ``k = 1`` its origin; ``k = 4`` the origin,
    then ``p + M (shell e_x)``, ``p + M (shell e_y)``, ``p + M (shell e_z)`` (``M`` the world
    rotation ``wrot``, or the linear map ``lin`` with scales); ``shell`` a number or (J,).
    Without ``lin``, with the compiled kernel (and ``use_c``), one C pass, bit for bit the
    NumPy arithmetic."""
    if k == 1:
        return pos[..., None, :]
    d = np.asarray(shell, dtype=np.float64)
    pos = np.asarray(pos, dtype=np.float64)
    if use_c and lin is None and _CK is not None and pos.ndim >= 2 and pos.size and d.ndim <= 1 \
            and d.size in (1, pos.shape[-2]) and np.shape(wrot) == pos.shape[:-1] + (4,):
        # one C pass, the same arithmetic (quaternion.to_matrix, then pos + shell * column)
        out = np.empty(pos.shape[:-1] + (4, 3))
        _CK.shell_points(np.ascontiguousarray(pos), np.ascontiguousarray(wrot, dtype=np.float64),
                         np.ascontiguousarray(d.reshape(-1)), out)
        return out
    m = qm.to_matrix(wrot) if lin is None else lin
    d = d[..., None, None] if d.ndim else d
    return np.concatenate([pos[..., None, :], pos[..., None, :] + d * np.swapaxes(m, -1, -2)],
                          axis=-2)


def joint_point_errors(parents, rotations, translations, scales, ref, shell, use_c=True):
    """(..., J) per-joint error of a pose sequence against reference world points.

    Forward kinematics of ``rotations`` / ``translations`` / ``scales`` (as :func:`forward`),
    the points of :func:`points` (``k = ref.shape[-2]``: 1 = origin, 4 = origin and the three
    shell points at distance ``shell``), and ``max_k |x_k - ref_k|`` per joint.  ``ref``
    (..., J, k, 3).  Without scales, a scalar shell and the compiled kernel built (and
    ``use_c``), one C pass (``_ckernel.joint_errors``, the same arithmetic); otherwise NumPy,
    the reference."""
    ref = np.asarray(ref, dtype=np.float64)
    k = ref.shape[-2]
    if (use_c and _CK is not None and scales is None and np.ndim(shell) == 0 and k in (1, 4)):
        par = np.ascontiguousarray(parents, dtype=np.int64)
        rot = np.ascontiguousarray(rotations, dtype=np.float64)
        tra = np.ascontiguousarray(translations, dtype=np.float64)
        lead = rot.shape[:-1]
        if tra.shape == lead + (3,) and ref.shape == lead + (k, 3) and rot.size:
            out = np.empty(lead)
            _CK.joint_errors(par, rot, tra, np.ascontiguousarray(ref), float(shell), int(k), out)
            return out
    pos, wrot, lin = forward(parents, rotations, translations, scales)
    pts = points(pos, wrot, lin, shell, k)
    return np.sqrt(np.sum((pts - ref) ** 2, axis=-1)).max(axis=-1)


def slerp_segment_errors(parents, keyed, rot0, p, lv, ta, tb, a, b, ref_pos, ref_wrot, shell, k, limit=None):
    """``(err (S,), worst (S,))`` of S segments interpolated by SLERP, by the compiled kernel
    (``_ckernel.seg_errors``), or None when it is not built.

    Segment ``s`` runs from frame ``a[s]`` to ``b[s]``; at each frame ``f`` strictly inside,
    ``u = (f - a) / (b - a)``, the keyed joints ``keyed (T,)`` are ``p[s, t] ⊗ Exp(u lv[s, t])``
    (``p (S, T, 4)``, ``lv (S, T, 3)`` the logarithm of ``p* ⊗ q``: :func:`quaternion.slerp`),
    the others ``rot0 (J, 4)``, the translations ``ta[s] + u (tb[s] - ta[s])`` (``(S, J, 3)``);
    no scales.  The frame's error is :func:`joint_point_errors`' largest over joints against the
    points of ``ref_pos (F, J, 3)`` / ``ref_wrot (F, J, 4)`` (``k`` = 1: origins, 4: also the
    shell points at ``shell``).  ``err[s]`` is the largest over the frames (0 without frames)
    and ``worst[s]`` the first frame reaching it (-1 without frames).  The same arithmetic as
    those NumPy functions, frame by frame.  With ``limit``, a segment's frames run from the
    middle outwards and stop at the first one over ``limit``: ``err[s] <= limit`` exactly when
    the whole segment is within it (over it, ``err[s]`` and ``worst[s]`` are that frame's)."""
    if _CK is None or not hasattr(_CK, "seg_errors"):
        return None
    S = len(a)
    err = np.empty(S)
    worst = np.empty(S, dtype=np.int64)
    c = np.ascontiguousarray
    _CK.seg_errors(c(parents, dtype=np.int64), c(keyed, dtype=np.int64), c(rot0, dtype=np.float64),
                   c(p, dtype=np.float64), c(lv, dtype=np.float64), c(ta, dtype=np.float64),
                   c(tb, dtype=np.float64), c(a, dtype=np.int64), c(b, dtype=np.int64),
                   c(ref_pos, dtype=np.float64), c(ref_wrot, dtype=np.float64), float(shell), int(k),
                   math.inf if limit is None else float(limit), err, worst)
    return err, worst


def has_segment_kernel() -> bool:
    """Whether :func:`slerp_segment_errors` has its compiled kernel."""
    return _CK is not None and hasattr(_CK, "seg_errors")


def subtree_point_errors(sub, spar, wpos_p, wrot_p, rot, rj, frames, tval, held, keys, ref_pos, ref_wrot,
                         shell, k):
    """(n, m) per-joint errors of a subtree while one bone's rotation is replaced, by the
    compiled kernel (``_ckernel.sub_errors``), or None when it is not built.

    ``sub (m,)``: the subtree's joints, ``sub[0]`` the bone; ``spar (m + 1,)`` their parents in
    a sub-skeleton whose joint 0 holds the bone's parent world transform ``wpos_p (F, 3)`` /
    ``wrot_p (F, 4)`` (None: the bone is a root).  At ``frames[i]`` the bone has rotation
    ``rj[i]``, the other joints ``rot[frames[i], sub]`` (``rot (F, J, 4)``); translations are
    ``tval (F, J, 3)`` linear between the common key frames ``keys`` (``tval`` itself with fewer
    than two), a ``held`` joint (J,) taking its first frame's value.  Errors as
    :func:`joint_point_errors` against ``ref_pos (F, J, 3)`` / ``ref_wrot (F, J, 4)`` (``k``
    = 1 or 4 points at ``shell``).  The same arithmetic as that NumPy composition."""
    if _CK is None or not hasattr(_CK, "sub_errors"):
        return None
    c = np.ascontiguousarray
    sub = c(sub, dtype=np.int64)
    frames = c(frames, dtype=np.int64)
    out = np.empty((len(frames), len(sub)))
    hasp = wpos_p is not None
    empty = np.zeros(0)
    _CK.sub_errors(sub, c(spar, dtype=np.int64), int(hasp), c(wpos_p, dtype=np.float64) if hasp else empty,
                   c(wrot_p, dtype=np.float64) if hasp else empty, c(rot, dtype=np.float64),
                   c(rj, dtype=np.float64), frames, c(tval, dtype=np.float64), c(held, dtype=np.uint8),
                   c(keys, dtype=np.int64), c(ref_pos, dtype=np.float64), c(ref_wrot, dtype=np.float64),
                   float(shell), int(k), out)
    return out


def has_subtree_kernel() -> bool:
    """Whether :func:`subtree_point_errors` has its compiled kernel."""
    return _CK is not None and hasattr(_CK, "sub_errors")


def subtree_sweep(sub, spar, wpos_p, wrot_p, rot, a, c, pa, lv, eout, ecur, tval, held, keys, ref_pos, ref_wrot,
                  shell, k, target):
    """One removal pass of a bone interpolated by SLERP, by the compiled kernel
    (``_ckernel.sub_sweep``), or None when it is not built.  Returns ``(drop (S,) bool, frames
    evaluated)``.

    Segment ``s`` merges the bone's keys ``a[s] < c[s]`` (disjoint, in order); at each frame
    strictly inside, ``u = (f - a) / (c - a)``, the bone's rotation is ``pa[s] ⊗ Exp(u lv[s])``
    (``lv`` the logarithm of ``pa* ⊗ pb``: :func:`quaternion.slerp`), the subtree's errors are
    those of :func:`subtree_point_errors` (same arguments), and the frame's error is their
    largest or ``eout[f]`` (F,), whichever is larger.  A segment whose frames all stay within
    ``target`` is dropped: ``rot[f, sub[0]]`` and ``ecur[f, sub]`` ((F, J), updated in place)
    then take those frames' values."""
    if _CK is None or not hasattr(_CK, "sub_sweep"):
        return None
    cc = np.ascontiguousarray
    drop = np.zeros(len(a), dtype=np.uint8)
    hasp = wpos_p is not None
    empty = np.zeros(0)
    if not (rot.flags.c_contiguous and rot.dtype == np.float64 and ecur.flags.c_contiguous
            and ecur.dtype == np.float64):
        raise ValueError("subtree_sweep: rot and ecur must be C-contiguous float64 (updated in place)")
    n = _CK.sub_sweep(cc(sub, dtype=np.int64), cc(spar, dtype=np.int64), int(hasp),
                      cc(wpos_p, dtype=np.float64) if hasp else empty, cc(wrot_p, dtype=np.float64) if hasp else empty,
                      rot, cc(a, dtype=np.int64), cc(c, dtype=np.int64), cc(pa, dtype=np.float64),
                      cc(lv, dtype=np.float64), cc(eout, dtype=np.float64), ecur, cc(tval, dtype=np.float64),
                      cc(held, dtype=np.uint8), cc(keys, dtype=np.int64), cc(ref_pos, dtype=np.float64),
                      cc(ref_wrot, dtype=np.float64), float(shell), int(k), float(target), drop)
    return drop.astype(bool), int(n)


def has_sweep_kernel() -> bool:
    """Whether :func:`subtree_sweep` has its compiled kernel."""
    return _CK is not None and hasattr(_CK, "sub_sweep")
