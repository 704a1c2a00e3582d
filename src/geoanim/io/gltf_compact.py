"""Compact glTF samplers for a clip: LINEAR keys only where the curve needs them, rotations as
normalized int8 / int16 where the error bound allows, constant channels as one key.

The curve a glTF runtime plays is modelled exactly: key values decoded as the spec says
(``c / 127``, ``c / 32767``, float32), then per segment both spherical (slerp, the spec's LINEAR
rotation; three.js, Babylon) and component-wise interpolation followed by normalisation (nlerp,
the form some runtimes use); the error of a channel is the larger of the two.  Keys are chosen per
channel by a greedy search (the longest segment whose every source frame stays within the
channel's tolerance, found by doubling and bisection; each segment's end value the least-squares
fit over the frames it covers or the source's value, whichever takes fewer keys,
:func:`geoanim.io.gltf_cubic.linear_keys`), and the whole
animation is then judged in
world space against the source clip with :func:`geoanim.metrics.frame_errors` (virtual vertices by
default) — the channel tolerances are scaled by the largest factor of two whose result stays within
the bound, then loosened one channel at a time while the whole stays within it
(``docs/gltf.md``, "Compact output").  With ``cubic=True`` CUBICSPLINE channels
(:mod:`geoanim.io.gltf_cubic`) are written where they take fewer bytes, the clip then judged at
every frame and halfway between frames (:func:`halves`).
"""

from __future__ import annotations

import math

import numpy as np

from ..clip import Clip
from ..core import quaternion as qm
from ..metrics import FRAME_CHUNK, SHELL_FRACTION, Source, frame_errors, frame_max_errors
from . import gltf_meshopt as mo
from .gltf_cubic import cubic_keys, cubic_keys_many, linear_keys_many, pack_cubic, play_cubic

__all__ = ["Channel", "fit_clip", "evaluate_channel", "DEFAULT_BOUND_REL"]

DEFAULT_BOUND_REL = 0.001
"""Default worst virtual-vertex error of compact glTF output: 0.1 % of the skeleton height."""

REST_TOL = 1e-6
"""A track this close to its rest value on every frame is not written (the node's rest TRS
plays it); the result is still verified against the source."""

FLOAT, BYTE, SHORT = 5126, 5120, 5122
_QUANT = {BYTE: (127.0, "<i1"), SHORT: (32767.0, "<i2")}
_ITEM = {FLOAT: 4, BYTE: 1, SHORT: 2}
_FACTORS_UP = (2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
_FACTORS_DOWN = (0.5, 0.25, 0.125, 0.0625, 0.03125)
BISECTIONS = {"linear": 1, "meshopt": 2, "cubic": 3}
"""Bisection steps (geometric mean) of the common tolerance factor between the last that passes
and the first that fails.  LINEAR and meshopt output are then loosened per channel
(:data:`LOOSEN`), which spends the rest of the bound better than more bisections (fewer bytes
on the corpus models measured); the CUBICSPLINE search is not."""


LOOSEN = (2.0, 1.41, 1.19)
"""Per-channel tolerance multipliers tried, in order, after the common factor is chosen."""


class Channel:
    """One written channel: ``joint``, ``path``, key frame indices ``keys``, stored ``values``
    (the accessor's array: float32 or normalized integers, ``(x, y, z, w)`` for rotations),
    ``ctype`` (its componentType) and ``decoded`` (the values a runtime reads, float64)."""

    __slots__ = ("joint", "path", "keys", "values", "ctype", "decoded", "interp", "filt", "enc", "est",
                 "kt", "xs", "tin", "tout")

    def __init__(self, joint, path, keys, values, ctype, decoded, interp="LINEAR", filt=None, enc=None):
        self.joint, self.path, self.keys = int(joint), path, np.asarray(keys, dtype=np.int64)
        self.values, self.ctype, self.decoded = values, ctype, decoded
        self.interp = interp
        self.filt, self.enc = filt, enc       # meshopt: filter name and the filter's input array
        self.est = None if enc is None else mo.group_bytes(enc.tobytes(), enc.itemsize * enc.shape[1])
        self.kt = self.xs = None      # the keys' stored times, the frames' times (meshopt, CUBICSPLINE)
        self.tin = self.tout = None   # CUBICSPLINE: decoded in- / out-tangents per second (K, n)
    def nbytes(self) -> int:
        return int(self.values.nbytes)

    def cost(self) -> int:
        """Bytes of the output: stored, or its share of a meshopt stream (estimated)."""
        return self.nbytes() if self.est is None else self.est


def _store(vals: np.ndarray, path: str, ctype: int):
    """(stored array, decoded float64) of key values; rotations ``(x, y, z, w)``."""
    if ctype == FLOAT:
        st = np.ascontiguousarray(vals, dtype="<f4")
        dec = st.astype(np.float64)
    else:
        div, dt = _QUANT[ctype]
        st = np.ascontiguousarray(np.clip(np.round(vals * div), -div, div), dtype=dt)
        dec = np.maximum(st.astype(np.float64) / div, -1.0)
    if path == "rotation":
        n = np.linalg.norm(dec, axis=-1, keepdims=True)
        dec = dec / np.where(n > 0, n, 1.0)
    return st, dec


def _rot_err(a, b):
    """Angle (radians) between unit ``(x, y, z, w)`` rows."""
    d = np.abs(np.sum(a * b, axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))


def evaluate_channel(ch: Channel, frames: int, spherical: bool = True) -> np.ndarray:
    """(frames, n) values a runtime plays at every source frame (rotations ``(x, y, z, w)``)."""
    xs = ch.xs
    if ch.interp == "CUBICSPLINE":
        return play_cubic(ch.kt, ch.decoded, ch.tin, ch.tout, xs, ch.path == "rotation")
    vals = play(ch.keys, ch.decoded, frames, ch.path, ch.interp, None if xs is None else ch.kt, xs)
    return vals[0] if spherical or len(vals) == 1 else vals[1]


def play(keys, dec, frames: int, path: str, interp: str = "LINEAR", kt=None, xs=None):
    """Values a runtime plays at every frame ``0..frames-1`` from keys at frames ``keys`` with
    values ``dec``: ``(values,)`` for translations / scales, ``(slerp, nlerp)`` for rotations
    (shortest path, as the glTF specification's slerp).  ``kt`` / ``xs``: the keys' stored times
    and the frames' times when they are not the frame indices."""
    keys = np.asarray(keys, dtype=np.int64)
    if kt is None:
        kt, xs = keys.astype(np.float64), np.arange(frames, dtype=np.float64)
    if len(keys) == 1:
        v = np.repeat(dec[:1], frames, axis=0)
        return (v, v) if path == "rotation" else (v,)
    i = np.clip(np.searchsorted(kt, xs, side="right") - 1, 0, len(keys) - 2)
    a, b = kt[i], kt[i + 1]
    u = np.clip((xs - a) / (b - a), 0.0, 1.0)
    if interp == "STEP":
        v = dec[np.where(xs >= b, i + 1, i)]
        return (v, v) if path == "rotation" else (v,)
    va, vb = dec[i], dec[i + 1]
    if path != "rotation":
        return (va * (1 - u)[:, None] + vb * u[:, None],)
    d = np.sum(va * vb, axis=-1)
    vb = np.where((d < 0)[:, None], -vb, vb)
    d = np.clip(np.abs(d), 0.0, 1.0)
    lin = va * (1 - u)[:, None] + vb * u[:, None]
    nl = lin / np.maximum(np.linalg.norm(lin, axis=-1, keepdims=True), 1e-300)
    th = np.arccos(d)
    small = th < 1e-6
    s = np.where(small, 1.0, np.sin(th))
    sl = (va * (np.sin((1 - u) * th) / s)[:, None] + vb * (np.sin(u * th) / s)[:, None])
    sl = np.where(small[:, None], nl, sl)
    return sl, nl


def _play_err(keys, dec, target, path, interp="LINEAR", kt=None, xs=None) -> float:
    """Worst error of :func:`play` against ``target`` (radians, or file units)."""
    vals = play(keys, dec, target.shape[0], path, interp, kt, xs)
    if path == "rotation":
        return float(max(_rot_err(v, target).max() for v in vals))
    return float(np.abs(vals[0] - target).max())


def _step_keys(target: np.ndarray, path: str, ctype: int, tol: float):
    """STEP keys: a new key at every frame whose value is not within ``tol`` of the held one."""
    _, dec = _store(target, path, ctype)
    keys, cur = [0], dec[0]
    for f in range(1, target.shape[0]):
        e = (_rot_err(cur[None], target[f:f + 1])[0] if path == "rotation"
             else float(np.abs(cur - target[f]).max()))
        if e > tol:
            if path == "rotation" and _rot_err(dec[f:f + 1], target[f:f + 1])[0] > tol:
                return None
            keys.append(f)
            cur = dec[f]
    return keys


def _source_interp(clip: Clip) -> dict:
    """``{(joint, path): interpolation}`` of the source's channels (glTF input)."""
    ex = clip.extra if isinstance(clip.extra, dict) else {}
    out = {}
    for ch in ex.get("gltf_channels") or []:
        if isinstance(ch, dict) and "joint" in ch:
            out[(ch.get("joint"), ch.get("path"))] = ch.get("interpolation")
    return out


def _at_rest(clip: Clip, j: int, path: str, tol: float = 0.0) -> bool:
    """Whether joint ``j``'s ``path`` track is its rest value on every frame within
    ``max(tol, REST_TOL)`` (:data:`REST_TOL` in skeleton heights for translations; radians,
    file units and relative scale otherwise)."""
    sk = clip.skeleton
    h = float(sk.height()) or 1.0
    if path == "rotation":
        return bool(np.max(qm.angle(clip.rotations[:, j], sk.rest_rotations[j][None])) <= max(tol, REST_TOL))
    if path == "translation":
        return bool(np.max(np.abs(clip.translations[:, j] - sk.offsets[j])) <= max(tol, REST_TOL * h))
    return bool(np.max(np.abs(clip.scales_or_ones()[:, j] - sk.rest_scales[j])) <= max(tol, REST_TOL))


REST_SHARE = 1.0 / 16.0
"""A track within this share of its channel's tolerance (at the common factor 1) of its rest
value on every frame is not written either."""


def _targets(clip: Clip, keep=None, rest_tol=None):
    """Per (joint, path) of an animated channel: the (F, n) source values the runtime must play.
    A track at its rest value on every frame (:func:`_at_rest`, within ``rest_tol(j, path)``)
    is left out (the node keeps its rest TRS) unless ``(joint, path)`` is in ``keep`` (another
    animation moves it: the channel resets it)."""
    out = []
    keep = None if keep is None else set(keep)
    rot = qm.make_continuous(qm.normalize(clip.rotations), axis=0)
    sca = clip.scales_or_ones()
    for j in range(clip.joints):
        for path, flags, vals in (("translation", clip.animated_translation, clip.translations),
                                  ("rotation", clip.animated_rotation, None),
                                  ("scale", clip.animated_scale, sca)):
            if not flags[j] or (keep is not None and (j, path) not in keep and _at_rest(
                    clip, j, path, 0.0 if rest_tol is None else rest_tol(j, path))):
                continue
            out.append((j, path, rot[:, j][:, [1, 2, 3, 0]] if vals is None
                        else vals[:, j].astype(np.float64)))
    return out


def _weights(clip: Clip, src: Source, metric: str, shell: float):
    """Per joint: world distance moved per radian (or unit relative scale) of its local
    rotation (``reach``), per unit of its local translation (``tscale``), and the largest
    number of animated channels on a root-to-leaf chain through it (``through``)."""
    sk = clip.skeleton
    J = sk.joints
    lin = src.lin
    if lin is None:
        gscale = np.ones((clip.frames, J))
    else:
        gscale = np.linalg.norm(lin, ord=2, axis=(-2, -1))
    reach = np.zeros(J)
    chans = (clip.animated_rotation.astype(int) + clip.animated_translation.astype(int)
             + clip.animated_scale.astype(int))
    chain = np.zeros(J, dtype=int)
    subtrees = []
    shell_w = (shell if metric == "vv" else 0.0) * gscale.max(axis=0)
    for j in range(J):
        sub = [j]
        k = 0
        while k < len(sub):
            sub.extend(sk.children(sub[k]))
            k += 1
        d = np.linalg.norm(src.pos[:, sub] - src.pos[:, j:j + 1], axis=-1)
        reach[j] = float(d.max()) + float(shell_w[sub].max())
        subtrees.append(sub)
        p, c = j, 0
        while p >= 0:
            c += int(chans[p])
            p = int(sk.parents[p])
        chain[j] = c
    tscale = np.ones(J)
    for j in range(J):
        p = int(sk.parents[j])
        if p >= 0:
            tscale[j] = float(gscale[:, p].max())
    through = np.array([max(1, int(chain[sub].max())) for sub in subtrees], dtype=np.float64)
    return reach, tscale, through


def _decoded_clip(clip: Clip, chans: list, spherical: bool) -> Clip:
    """The clip a runtime plays: written channels evaluated, the other animated tracks at rest."""
    sk = clip.skeleton
    rot = np.array(clip.rotations, dtype=np.float64, copy=True)
    tra = np.array(clip.translations, dtype=np.float64, copy=True)
    sca = None if clip.scales is None else np.array(clip.scales, dtype=np.float64, copy=True)
    written = {(c.joint, c.path) for c in chans}
    for j in range(clip.joints):
        if clip.animated_rotation[j] and (j, "rotation") not in written:
            rot[:, j] = sk.rest_rotations[j]
        if clip.animated_translation[j] and (j, "translation") not in written:
            tra[:, j] = sk.offsets[j]
        if sca is not None and clip.animated_scale[j] and (j, "scale") not in written:
            sca[:, j] = sk.rest_scales[j]
    for ch in chans:
        v = evaluate_channel(ch, clip.frames, spherical)
        if ch.path == "rotation":
            rot[:, ch.joint] = v[:, [3, 0, 1, 2]]
        elif ch.path == "translation":
            tra[:, ch.joint] = v
        else:
            if sca is None:
                sca = np.ones(tra.shape)
            sca[:, ch.joint] = v
    return clip.copy_with(rotations=rot, translations=tra, scales=sca)


def achieved(clip: Clip, chans: list, metric: str, src: Source) -> float:
    """Worst ``metric`` error over every source frame of the runtime's curve (slerp and nlerp)."""
    e = 0.0
    for spherical in (True, False):
        e = max(e, float(frame_errors(src, _decoded_clip(clip, chans, spherical), metric).max()))
    return e


_PLAYED_COLUMN = {"rotation": 0, "translation": 1, "scale": 2}
"""Where a channel's path lives in :func:`_played`'s ``[rotations, translations, scales]``."""


def _played(clip: Clip, chans: list) -> dict:
    """``{spherical: [rotations, translations, scales]}``: the arrays of :func:`_decoded_clip`
    for slerp and nlerp playback, to be updated one channel at a time (:func:`_put`)."""
    out = {}
    for spherical in (True, False):
        d = _decoded_clip(clip, chans, spherical)
        sca = d.scales if d.scales is not None or clip.scales is None else np.ones(d.translations.shape)
        out[spherical] = [d.rotations, d.translations, sca]
    return out


def _put(played: dict, ch: Channel, frames: int) -> list:
    """Write channel ``ch``'s playback into ``played``; returns the columns it replaced."""
    k = _PLAYED_COLUMN[ch.path]
    old = []
    for spherical, arrs in played.items():
        v = evaluate_channel(ch, frames, spherical)
        if ch.path == "rotation":
            v = v[:, [3, 0, 1, 2]]
        if arrs[k] is None:
            arrs[k] = np.ones(arrs[1].shape)
        old.append(arrs[k][:, ch.joint].copy())
        arrs[k][:, ch.joint] = v
    return old


def _restore(played: dict, ch: Channel, old: list) -> None:
    k = _PLAYED_COLUMN[ch.path]
    for (spherical, arrs), col in zip(played.items(), old):
        arrs[k][:, ch.joint] = col


def _played_error(played: dict, metric: str, src: Source) -> float:
    """Worst ``metric`` error of ``played`` (both playbacks; the compiled error kernel where it
    is built, the same measure as :func:`achieved`)."""
    F, J = src.clip.frames, src.clip.joints
    step = max(1, FRAME_CHUNK // max(1, J))
    e = 0.0
    for rot, tra, sca in played.values():
        for a in range(0, F, step):
            fr = np.arange(a, min(F, a + step))
            e = max(e, float(frame_max_errors(src, metric, fr, rot[fr], tra[fr],
                                              None if sca is None else sca[fr]).max()))
    return e


def _cubic_channel(j, path, tg, ct, tol, times, res=False):
    """The CUBICSPLINE channel of ``tg`` in ``ctype`` ``ct`` within ``tol`` (or None): keys, end
    values and tangents fitted per segment (:func:`gltf_cubic.cubic_keys`; ``res``: its result
    when already computed)."""
    if res is False:
        res = cubic_keys(tg, times, path == "rotation", ct, tol)
    if res is None:
        return None
    keys, st, dec, tin, tout = res
    c = Channel(j, path, keys, pack_cubic(st, tin, tout, ct), ct, dec, "CUBICSPLINE")
    c.tin, c.tout, c.kt, c.xs = tin, tout, times[keys], times
    return c


def _cubic_skip(best, tg, ct) -> bool:
    """Whether a CUBICSPLINE channel in ``ct`` cannot beat ``best`` (bytes, channel): a cubic key
    costs three values, it must take under a third of the keys."""
    return best is not None and 2 * (3 * tg.shape[1] * _ITEM[ct] + 4) >= best[0]


def _fit_all(targets, reach, tscale, budget, metric, bound, step=None, times=None, mults=None, share=True):
    """One channel per target within its tolerance, the fewest bytes of LINEAR (or STEP for a
    STEP source) and CUBICSPLINE (``times``: the frames' times as written, seconds; without
    them, LINEAR only).  The LINEAR key searches every channel takes (each mode before float32,
    float32 when it is the only one) run together (:func:`gltf_cubic.linear_keys_many`), and so
    do the CUBICSPLINE searches (:func:`gltf_cubic.cubic_keys_many`)."""
    chans = []
    step = step or {}
    plan = []
    for k, (j, path, tg) in enumerate(targets):
        m = 1.0 if mults is None else mults[k]
        tol = _tol(j, path, tg, reach, tscale, budget, metric, bound) * m
        if path == "rotation":
            modes = [SHORT, FLOAT]
            if reach[j] * 0.016 < budget[j] * m:
                modes.insert(0, BYTE)
        else:
            modes = [FLOAT]
        plan.append((tol, modes))
    ahead = [(k, ct, fit) for k, ((j, path, tg), (tol, modes)) in enumerate(zip(targets, plan))
             for ct in modes if ct != FLOAT or (len(modes) == 1 and step.get((j, path)) != "STEP")
             for fit in (True, False)]
    found = dict(zip(ahead, linear_keys_many([(targets[k][2], targets[k][1] == "rotation", ct,
                                               plan[k][0], fit) for k, ct, fit in ahead])))
    bests = []
    for k, (j, path, tg) in enumerate(targets):
        tol, modes = plan[k]
        best = None
        for interp in (("STEP", "LINEAR") if step.get((j, path)) == "STEP" else ("LINEAR",)):
            for ct in modes:
                if ct == FLOAT and best is not None:      # int16 fits: float32 costs more
                    continue
                if interp == "LINEAR":
                    # fitted key values, or the source's at the key frames: the fewer keys
                    if (k, ct, True) not in found:
                        for fit, r in zip((True, False), linear_keys_many(
                                [(tg, path == "rotation", ct, tol, fit) for fit in (True, False)])):
                            found[(k, ct, fit)] = r
                    res = [r for r in (found[(k, ct, fit)] for fit in (True, False)) if r is not None]
                    if not res:
                        continue
                    keys, st, dec = min(res, key=lambda r: len(r[0]))
                    st = np.ascontiguousarray(st, dtype="<f4" if ct == FLOAT else _QUANT[ct][1])
                else:
                    keys = _step_keys(tg, path, ct, tol)
                    if keys is None:
                        continue
                    st, dec = _store(tg[keys], path, ct)
                cost = st.nbytes + 4 * len(keys)
                if best is None or cost < best[0]:
                    best = (cost, Channel(j, path, keys, st, ct, dec, interp))
        bests.append(best)
    # CUBICSPLINE where it may take fewer bytes: the searches every channel's LINEAR result lets
    # through run together (:func:`gltf_cubic.cubic_keys_many`), then are taken in order
    cub = []
    for k, (j, path, tg) in enumerate(targets):
        if times is not None and tg.shape[0] > 2 and step.get((j, path)) != "STEP":
            for ct in plan[k][1]:
                if not _cubic_skip(bests[k], tg, ct):
                    cub.append((k, ct))
    cres = dict(zip(cub, cubic_keys_many([(targets[k][2], times, targets[k][1] == "rotation", ct, plan[k][0])
                                          for k, ct in cub])))
    for k, (j, path, tg) in enumerate(targets):
        tol, modes = plan[k]
        best = bests[k]
        if times is not None and tg.shape[0] > 2 and step.get((j, path)) != "STEP":
            for ct in modes:
                if _cubic_skip(best, tg, ct):      # best only shrinks: (k, ct) was searched above
                    continue
                c = _cubic_channel(j, path, tg, ct, tol, times, cres[(k, ct)])
                if c is not None and (best is None or c.nbytes() + 4 * len(c.keys) < best[0]):
                    best = (c.nbytes() + 4 * len(c.keys), c)
        if best is None:
            keys = list(range(tg.shape[0]))
            st, dec = _store(tg, path, FLOAT)
            best = (0, Channel(j, path, keys, st, FLOAT, dec))
        chans.append(best[1])
    out = _share_times(chans, {(j, path): tg for j, path, tg in targets}) if share else chans
    if times is not None:                  # every channel played at the stored times
        for c in out:
            c.kt, c.xs = times[c.keys], times
    return out


MESHOPT_STEPS = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 40, 48, 64)
"""Key grids of meshopt output: a key every ``s`` frames (and the last frame).  Uniform grids
give shared inputs and small byte deltas (the attribute codec codes deltas between elements)."""


def _grid(frames: int, s: int) -> np.ndarray:
    k = np.arange(0, frames, s)
    return k if k[-1] == frames - 1 else np.append(k, frames - 1)


def _mo_rotation(tg, keys, bits, index):
    """(filter input, int16 output, decoded unit rows) of rotation keys under the QUATERNION
    filter with ``bits``."""
    enc = mo.quat_encode(tg[keys], bits, index)
    st = mo.quat_decode(enc)
    dec = np.maximum(st.astype(np.float64) / 32767.0, -1.0)
    dec /= np.maximum(np.linalg.norm(dec, axis=-1, keepdims=True), 1e-300)
    return enc, st, dec


def _mo_exponent(tg, tol: float) -> int:
    """The largest exponent whose step (``2**e``) stays within ``tol`` and whose mantissas fit."""
    e = int(math.floor(math.log2(max(tol, 1e-30)))) if tol > 0 else -100
    big = float(np.abs(tg).max())
    if big > 0:
        e = max(e, int(math.ceil(math.log2(big / ((1 << 23) - 1)))))
    return int(min(max(e, -100), 100))


def _mo_vector(tg, keys, e):
    enc = mo.exp_encode(tg[keys], e)
    st = mo.exp_decode(enc)
    return enc, st, st.astype(np.float64)


def _lsq_keys(tg: np.ndarray, keys) -> np.ndarray:
    """Key values at frames ``keys`` whose linear interpolation is closest (least squares over
    every frame) to ``tg``; rotations are normalized afterwards (the error is checked exactly)."""
    F = tg.shape[0]
    keys = np.asarray(keys, dtype=np.int64)
    f = np.arange(F)
    i = np.clip(np.searchsorted(keys, f, side="right") - 1, 0, len(keys) - 2)
    u = np.clip((f - keys[i]) / (keys[i + 1] - keys[i]).astype(np.float64), 0.0, 1.0)
    W = np.zeros((F, len(keys)))
    W[f, i] = 1 - u
    W[f, i + 1] += u
    v = np.linalg.lstsq(W, tg, rcond=None)[0]
    if tg.shape[1] == 4:
        v /= np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)
    return v


def _fit_channel_mo(j, path, tg, tol, interp, index, times=None):
    """The cheapest meshopt channel (estimated compressed bytes) within ``tol``: a key grid of
    :data:`MESHOPT_STEPS` (or one key when constant, or STEP keys for a STEP source) and the
    coarsest quantization that keeps every frame within ``tol``."""
    F = tg.shape[0]
    fitted = {}

    def make(keys, q, it="LINEAR"):
        kk = tuple(keys.tolist())
        if kk not in fitted:            # key values: least squares over the frames between keys
            fitted[kk] = (tg[keys] if it != "LINEAR" or len(kk) in (1, F) else _lsq_keys(tg, keys))
        vals = fitted[kk]
        if path == "rotation":
            enc, st, dec = _mo_rotation(vals, np.arange(len(kk)), q, index[keys])
            c = Channel(j, path, keys, st, SHORT, dec, it, "QUATERNION", enc)
        else:
            enc, st, dec = _mo_vector(vals, np.arange(len(kk)), q)
            c = Channel(j, path, keys, st, FLOAT, dec, it, "EXPONENTIAL", enc)
        if times is not None:
            c.kt, c.xs = times[1][keys], times[0]
        return c

    if path == "rotation":
        levels = list(range(mo.MIN_QUAT_BITS, mo.MAX_QUAT_BITS + 1))       # coarse .. fine
    else:
        e0 = _mo_exponent(tg, tol)
        levels = [e for e in range(e0, e0 - 12, -1) if e >= -100 and
                  _mo_exponent(tg, 0.0) <= e] or [_mo_exponent(tg, 0.0)]
    finest = levels[-1]

    def ok(keys, q, it="LINEAR"):
        c = make(keys, q, it)
        return c if _play_err(c.keys, c.decoded, tg, path, it, c.kt, c.xs) <= tol else None

    def coarsest(keys, it="LINEAR"):
        if ok(keys, finest, it) is None:
            return None
        lo, hi = 0, len(levels) - 1            # levels[hi] passes
        while lo < hi:
            mid = (lo + hi) // 2
            if ok(keys, levels[mid], it) is not None:
                hi = mid
            else:
                lo = mid + 1
        return make(keys, levels[hi], it)

    one = coarsest(np.zeros(1, dtype=np.int64))
    if one is not None:
        return {1 << 30: one}
    opts, fails = {}, 0
    if interp == "STEP":
        ref = make(np.arange(F), finest)
        keys, cur = [0], ref.decoded[0]
        for f in range(1, F):
            e = (_rot_err(cur[None], tg[f:f + 1])[0] if path == "rotation"
                 else float(np.abs(cur - tg[f]).max()))
            if e > tol:
                keys.append(f)
                cur = ref.decoded[f]
        c = coarsest(np.asarray(keys), "STEP")
        if c is not None:
            opts[tuple(keys)] = c
    for st in MESHOPT_STEPS:
        if st >= F - 1 and st > 1:
            break
        c = coarsest(_grid(F, st))
        if c is None:
            fails += 1
            if fails >= 2:
                break
            continue
        fails = 0
        opts[st] = c
    return opts


def time_exponent(times) -> int | None:
    """Exponent of meshopt inputs (EXPONENTIAL filter): a step of at most 1/256 of the smallest
    frame interval of ``times`` (seconds), or None when float32 is needed (mantissas too long)."""
    times = np.asarray(times, dtype=np.float64)
    gap = float(np.diff(times).min()) if len(times) > 1 else 1.0
    e = int(math.floor(math.log2(max(gap, 1e-30) / 256.0)))
    big = float(np.abs(times).max())
    if e < -100 or (big > 0 and big / 2.0 ** e > (1 << 23) - 1):
        return None
    return e


def quantized_times(times):
    """(exponent or None, the stored time of every frame) of meshopt inputs."""
    e = time_exponent(times)
    t = np.asarray(times, dtype=np.float64)
    if e is None:
        return None, t.astype("<f4").astype(np.float64)
    return e, mo.exp_decode(mo.exp_encode(t, e)).astype(np.float64)


def _time_cost(keys) -> int:
    """Estimated compressed bytes of an input of ``keys`` (frame indices; 60 Hz, quantized)."""
    t = np.asarray(keys, dtype=np.float64) / 60.0
    return mo.group_bytes(mo.exp_encode(t, -14).tobytes(), 4)


def _pick_grids(options: list) -> list:
    """One channel per entry of ``options`` (``{grid: Channel}``) so that outputs and the inputs
    they need (one per grid, shared) cost the least: greedy in order of cost, then each channel
    again against the grids the others use."""
    tcost = {}

    def tc(g, c):
        if g not in tcost:
            tcost[g] = _time_cost(c.keys)
        return tcost[g]
    order = sorted(range(len(options)), key=lambda i: -min(c.cost() for c in options[i].values()))
    pick = [None] * len(options)
    used = {}
    for i in order:
        g = min(options[i], key=lambda g: options[i][g].cost() + (0 if g in used else tc(g, options[i][g])))
        pick[i] = g
        used[g] = used.get(g, 0) + 1
    for _ in range(2):
        changed = False
        for i in order:
            used[pick[i]] -= 1
            g = min(options[i], key=lambda g: options[i][g].cost() + (0 if used.get(g) else tc(g, options[i][g])))
            changed |= g != pick[i]
            pick[i] = g
            used[g] = used.get(g, 0) + 1
        if not changed:
            break
    return [options[i][g] for i, g in enumerate(pick)]


def _tol(j, path, tg, reach, tscale, budget, metric, bound) -> float:
    """Channel tolerance (radians or file units) of joint ``j``'s ``path`` for a world budget."""
    if metric == "rot":
        return math.radians(bound) if path == "rotation" else 1e-7 * max(1.0, float(np.abs(tg).max()))
    if path == "translation":
        return budget[j] / tscale[j]
    return budget[j] / max(reach[j], 1e-12)


def _options_mo(j, path, tg, tol, step, index) -> dict:
    opts = _fit_channel_mo(j, path, tg, tol, step.get((j, path)), index.get((j, path)), index.get("times"))
    if not opts:                                # even every frame at full precision: float32
        keys = np.arange(tg.shape[0])
        st, dec = _store(tg, path, FLOAT)
        opts = {-1: Channel(j, path, keys, st, FLOAT, dec)}
    return opts


def _fit_all_mo(targets, reach, tscale, budget, metric, bound, step, index):
    return _pick_grids([_options_mo(j, path, tg, _tol(j, path, tg, reach, tscale, budget, metric, bound),
                                    step, index) for j, path, tg in targets])


def _grid_of(c: Channel):
    return tuple(c.keys.tolist())


def _refine_mo(clip, chans, targets, tols, step, index, metric, src, bound, err):
    """Loosen one channel at a time (tolerance x2, x1.41, x1.19) while the whole animation stays
    within ``bound`` and the estimated bytes drop (a new input grid counts its own bytes)."""
    cur = list(chans)
    tols = list(tols)
    for mult in LOOSEN:
        for i in sorted(range(len(cur)), key=lambda i: -cur[i].cost()):
            j, path, tg = targets[i]
            if len(cur[i].keys) == 1:
                continue
            opts = _options_mo(j, path, tg, tols[i] * mult, step, index)
            others = {}
            for k, c in enumerate(cur):
                if k != i:
                    others[_grid_of(c)] = 1

            def total(c):
                g = _grid_of(c)
                return c.cost() + (0 if g in others else _time_cost(c.keys))
            cand = min(opts.values(), key=total)
            if total(cand) >= total(cur[i]):
                continue
            trial = cur[:i] + [cand] + cur[i + 1:]
            e = achieved(clip, trial, metric, src)
            if e <= bound:
                cur, err = trial, e
                tols[i] *= mult
    return cur, err


def _refine(clip, chans, targets, fit, metric, src, bound, err):
    """Loosen one channel at a time (tolerance x2, x1.41, x1.19 of its current one, the channels
    that cost most first) while the whole animation stays within ``bound`` and the bytes of
    :func:`_cost` drop; then share inputs again (:func:`_share_times`) where that passes too.
    ``fit(ks, ms)``: the channels of targets ``ks`` at ``ms`` times their tolerances, each on
    its own (one batched search per multiplier)."""
    cur, cost = list(chans), _cost(chans)
    mults = [1.0] * len(cur)
    played = _played(clip, cur)
    for mult in LOOSEN:
        order = sorted((i for i in range(len(cur)) if len(cur[i].keys) > 1),
                       key=lambda i: (-cur[i].cost() - 4 * len(cur[i].keys), i))
        for i, cand in zip(order, fit(order, [mults[i] * mult for i in order])):
            trial = cur[:i] + [cand] + cur[i + 1:]
            c = _cost(trial)
            if c >= cost:
                continue
            old = _put(played, cand, clip.frames)
            if _played_error(played, metric, src) <= bound:
                cur, cost = trial, c
                mults[i] *= mult
            else:
                _restore(played, cand, old)
    shared = _share_times(cur, {(j, path): tg for j, path, tg in targets})
    if _cost(shared) < cost and _played_error(_played(clip, shared), metric, src) <= bound:
        cur, cost = shared, _cost(shared)
    if cost == _cost(chans):
        return list(chans), err
    e = achieved(clip, cur, metric, src)          # the reference measure of what is written
    return (cur, e) if e <= bound else (list(chans), err)


def _with_keys(ch: Channel, keys, target) -> Channel:
    """``ch`` on the key frames ``keys`` (a superset of its own): the source's values when
    ``keys`` is every frame, else the channel's own curve sampled at ``keys``."""
    F = target.shape[0]
    vals = target[keys] if len(keys) == F else evaluate_channel(ch, F)[keys]
    st, dec = _store(vals, ch.path, ch.ctype)
    return Channel(ch.joint, ch.path, keys, st, ch.ctype, dec, ch.interp)


def _share_times(chans: list, targets: dict) -> list:
    """Fewer bytes by sharing input accessors: a LINEAR channel takes the keys of a key set that
    is already written (or every frame) when that costs less than its own times; the added keys
    lie on the channel's own curve (or are the source's values at every frame), so the curve is
    kept up to quantization (it is verified with the rest)."""
    if not chans:
        return chans
    F = next(iter(targets.values())).shape[0]
    full = np.arange(F)
    out = list(chans)

    def trial(i, keys):
        c = list(out)
        c[i] = _with_keys(out[i], keys, targets[(out[i].joint, out[i].path)])
        return c
    # every frame as one shared input, for every channel it makes cheaper, taken as a group
    group = list(out)
    for i, c in enumerate(out):
        vb = c.values.itemsize * c.values.shape[1]
        if c.interp == "LINEAR" and 1 < len(c.keys) < F and vb * F < (vb + 4) * len(c.keys):
            group[i] = _with_keys(c, full, targets[(c.joint, c.path)])
    if _cost(group) < _cost(out):
        out = group
    cands = [full] + sorted({tuple(c.keys): c.keys for c in out}.values(), key=len)
    for i in sorted(range(len(out)), key=lambda i: -len(out[i].keys)):
        if out[i].interp != "LINEAR" or len(out[i].keys) in (1, F):
            continue
        own = set(out[i].keys.tolist())
        base = _cost(out)
        best = None
        for keys in cands:
            if len(keys) <= len(own) or not own <= set(keys.tolist()):
                continue
            c = trial(i, keys)
            cost = _cost(c)
            if cost < base and (best is None or cost < best[0]):
                best = (cost, c)
        if best is not None:
            out = best[1]
    return out


def _cost(chans) -> int:
    """Bytes of the channels' outputs plus their distinct inputs (shared key times count once);
    meshopt channels: estimated compressed bytes, inputs as uniform grids (about 2 bytes a key)."""
    times = {tuple(c.keys.tolist()) for c in chans}
    if all(c.est is None for c in chans):
        return sum(c.cost() for c in chans) + 4 * sum(len(t) for t in times)
    return sum(c.cost() for c in chans) + sum(_time_cost(t) for t in times)


def halves(clip: Clip, times):
    """``(clip2, times2)``: ``clip`` with a frame added halfway between every two frames (at twice
    the rate), valued as the source plays there (LINEAR: the slerp / lerp midpoint; a STEP
    channel holds the earlier frame), and their times (float32 midpoints of ``times``, as
    float64).  CUBICSPLINE curves are judged on this grid: between two source frames a cubic is
    not a straight line, while the source's samplers are."""
    F = clip.frames
    step = _source_interp(clip)
    rot = qm.make_continuous(qm.normalize(clip.rotations), axis=0)
    F2 = 2 * F - 1

    def mid(a, path, rotation=False):
        out = np.empty((F2,) + a.shape[1:])
        out[0::2] = a
        m = a[:-1] + a[1:]
        out[1::2] = qm.normalize(m) if rotation else 0.5 * m
        for j in range(clip.joints):
            if step.get((j, path)) == "STEP":
                out[1::2, j] = a[:-1, j]
        return out
    r2 = mid(rot, "rotation", True)
    t2 = mid(clip.translations, "translation")
    s2 = None if clip.scales is None else mid(clip.scales, "scale")
    t = np.asarray(times, dtype="<f4").astype(np.float64)
    tt = np.empty(F2)
    tt[0::2] = t
    tt[1::2] = (0.5 * (t[:-1] + t[1:])).astype("<f4")
    return clip.copy_with(rotations=r2, translations=t2, scales=s2, fps=2.0 * clip.fps), tt


def fit_clip(clip: Clip, bound: float | None = None, metric: str = "vv", shell: float | None = None,
             keep=None, codec: str | None = None, times=None, cubic: bool = False):
    """Compact channels of ``clip``'s animated tracks within ``bound``.

    ``bound``: worst ``metric`` error (``vv``/``pos`` file units, ``rot`` degrees); default
    :data:`DEFAULT_BOUND_REL` times the skeleton height.  Returns ``(channels, report)``,
    ``report = {"metric", "bound", "achieved", "keys", "channels"}``.  ``keep``: ``(joint, path)``
    pairs written even when at their rest value (default: all; see :func:`_targets`).
    ``codec="meshopt"``: channels for EXT_meshopt_compression (uniform key grids, QUATERNION /
    EXPONENTIAL filters at the coarsest precision within the bound, costs as compressed bytes);
    ``times``: the frames' times as written (seconds): inputs are then stored quantized
    (:func:`quantized_times`) and played as stored.  ``cubic`` (not with meshopt): CUBICSPLINE
    channels where they take fewer bytes than LINEAR; the clip is then judged at every frame and
    halfway between frames (:func:`halves`), keys may lie at either, and every channel carries
    its keys' times (``kt``); the LINEAR-only result is computed too and returned when it does
    not cost more bytes.
    """
    if not (cubic and codec != "meshopt" and clip.frames > 2):
        return _fit_clip(clip, bound, metric, shell, keep, codec, times, False)
    plain = _fit_clip(clip, bound, metric, shell, keep, None, times, False)
    ft = np.arange(clip.frames, dtype=np.float64) / clip.fps if times is None else times
    clip2, times2 = halves(clip, ft)
    cub = _fit_clip(clip2, bound, metric, shell, keep, None, times2, True)
    return plain if _cost(plain[0]) <= _cost(cub[0]) else cub


def _fit_clip(clip, bound, metric, shell, keep, codec, times, cubic):
    """:func:`fit_clip` on ``clip`` as given (``cubic``: already on the :func:`halves` grid)."""
    h = float(clip.skeleton.height()) or 1.0
    if bound is None:
        bound = DEFAULT_BOUND_REL * h
    if shell is None:
        shell = SHELL_FRACTION * h
    src = Source(clip, shell)
    reach, tscale, through = _weights(clip, src, metric, shell)
    base = bound / through
    targets = _targets(clip, keep, lambda j, path: REST_SHARE * _tol(j, path, np.zeros(1), reach, tscale,
                                                                     base, metric, bound))
    step = _source_interp(clip)
    tried = {}

    index = ({(j, p): mo.quat_index(tg) for j, p, tg in targets if p == "rotation"}
             if codec == "meshopt" else None)
    if codec == "meshopt" and times is not None and clip.frames > 1:
        index["times"] = (np.asarray(times, dtype=np.float64), quantized_times(times)[1])

    ftimes = (np.arange(clip.frames, dtype=np.float64) / clip.fps if times is None
              else np.asarray(times, dtype="<f4").astype(np.float64))

    def attempt(f):
        if f not in tried:
            c = (_fit_all_mo(targets, reach, tscale, base * f, metric, bound, step, index)
                 if codec == "meshopt" else _fit_all(targets, reach, tscale, base * f, metric, bound, step,
                                                     ftimes if cubic else None))
            tried[f] = (c, achieved(clip, c, metric, src))
        return tried[f]
    lo, hi = None, None
    if attempt(1.0)[1] <= bound:
        lo = 1.0
        if metric != "rot":
            for f in _FACTORS_UP:
                if attempt(f)[1] > bound:
                    hi = f
                    break
                lo = f
    else:
        hi = 1.0
        for f in _FACTORS_DOWN:
            if attempt(f)[1] <= bound:
                lo = f
                break
            hi = f
    if lo is not None and hi is not None:          # bisection in log scale between pass and fail
        for _ in range(BISECTIONS["meshopt" if codec == "meshopt" else "cubic" if cubic else "linear"]):
            mid = math.sqrt(lo * hi)
            if attempt(mid)[1] <= bound:
                lo = mid
            else:
                hi = mid
    ok = [(_cost(c), f, c, e) for f, (c, e) in tried.items() if e <= bound]
    best, best_err = (min(ok, key=lambda t: (t[0], -t[1]))[2:] if ok else (None, None))
    if best is None:                       # every frame, float32: the source's own values
        best = []
        for j, path, tg in targets:
            st, dec = _store(tg, path, FLOAT)
            best.append(Channel(j, path, list(range(clip.frames)), st, FLOAT, dec))
        best_err = achieved(clip, best, metric, src)
    if codec == "meshopt" and ok:
        f = min(ok, key=lambda t: (t[0], -t[1]))[1]
        tols = [_tol(j, p, tg, reach, tscale, base * f, metric, bound) for j, p, tg in targets]
        best, best_err = _refine_mo(clip, best, targets, tols, step, index, metric, src, bound, best_err)
    elif ok and metric != "rot" and not cubic:
        f = min(ok, key=lambda t: (t[0], -t[1]))[1]

        def fit(ks, ms):
            return _fit_all([targets[k] for k in ks], reach, tscale, base * f, metric, bound, step, None,
                            ms, share=False)
        best, best_err = _refine(clip, best, targets, fit, metric, src, bound, best_err)
    if cubic:
        for c in best:
            c.kt, c.xs = ftimes[c.keys], ftimes
    report = {"metric": metric, "bound": float(bound), "achieved": float(best_err),
              "keys": int(sum(len(c.keys) for c in best)), "channels": len(best)}
    return best, report
