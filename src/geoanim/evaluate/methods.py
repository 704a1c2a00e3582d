"""Error metrics and the comparison of interpolation methods on a clip.

For each key setting (every ``step``-th frame, a key ``rate``, or explicit key
frames) and each method, the clip's rotations are replaced by the method's
interpolation of the key rotations and compared with the source.  Translations
follow each method's own rule (``translations="own"``, the default: the
method's flat-space form, :func:`geoanim.interpolation.interpolate_vectors`,
and for the smooth rows the smooth mode's fitted cubic, as the codec stores
it) or are linear for every row (``translations="linear"``, so that rows
differ only in rotations); scales are linear for every row.  Metrics are over the *in-between*
frames (frames that are not keys) unless a row says otherwise; see
``docs/evaluate.md`` for the exact definitions:

``q_rot_deg`` / ``max_rot_deg``
    mean / max local geodesic angle ``angle(q_src, q_hat)`` in degrees over
    in-between frames and joints with an animated rotation.
``q_loc`` / ``max_loc``
    mean / max world joint position error ``|p_src - p_hat|`` after forward
    kinematics, file units, over in-between frames and all joints;
    ``q_loc_rel = q_loc / height`` (``Skeleton.height()``).
``q_hyb``
    ``(q_rot_deg · π/180 + q_loc_rel) / 2`` (radians and skeleton heights): the
    clip-level form of the fit's hybrid objective ``(rot + pos / height) / 2``.
``vv_max`` / ``vv_max_rel``
    ACL's virtual-vertex error: the largest world displacement of the points
    at local coordinates ``shell·e_x``, ``shell·e_y``, ``shell·e_z`` of every
    joint (``shell`` default 2 % of the height), over in-between frames, all
    joints and the three axes; ``vv_max_rel = vv_max / height``.
``jerk_rel``
    mean ``|Δ³ p_hat|`` over all frames and joints (third finite difference of
    world joint positions along frames) divided by the same for the source.

Methods: ``step linear slerp squad spline geodesic`` (plus any other mode in
:data:`geoanim.interpolation.GEODESIC_MODES`), the fixed-metric form
``geodesic:BETA,GAMMA,SIDE``, and on request the reference row ``exact``
(source rotations at every frame: the error of the keyed translations alone).  A geodesic-family row fits its per-bone metric
with :func:`geoanim.fit.fit_clip` at that row's keys.
"""

from __future__ import annotations

import functools

from dataclasses import dataclass

import numpy as np

from ..curves import interpolation as ip
from ..curves.keys import side_array
from ..curves.smooth_vectors import fitted_vectors
from ..decode import decode_bytes
from ..encoder.fit import fit_clip
from ..encoder.smooth_fit import fit_clip_smooth, fitted_rows, fixed_rows
from ..errors import GeoanimError, warn
from ..fileio import read_bytes
from ..format import v3
from ..format.container import unpack
from ..metrics import METRICS, Source, json_float, row_metrics
# the whole of ``geoanim eval`` through this module: the command line calls these names here
from .aggregation import aggregate
from .method_names import (BASIC_METHODS, REFERENCE_METHODS, TRANSLATION_RULES, default_methods,
                           parse_method, split_methods)
from .plot import PLOT_HINT, bone_labels, have_matplotlib, plot
from .tables import csv_rows, format_aggregate, format_table

__all__ = ["evaluate_clip", "evaluate", "aggregate", "format_table", "format_aggregate",
           "csv_rows", "plot", "PLOT_HINT", "have_matplotlib", "bone_labels", "parse_method", "split_methods", "default_methods", "METRICS",
           "BASIC_METHODS", "REFERENCE_METHODS", "TRANSLATION_RULES", "Evaluation"]


def _euler_channels(clip):
    """(euler (F, J, 3) degrees, orders (J,)) of a BVH clip, else (None, None)."""
    ex = clip.extra if isinstance(clip.extra, dict) else {}
    e, orders = ex.get("bvh_euler_deg"), ex.get("bvh_rotation_orders")
    if e is None or orders is None:
        return None, None
    e = np.asarray(e, dtype=np.float64)
    if e.shape != (clip.frames, clip.joints, 3) or len(orders) != clip.joints:
        return None, None
    orders = [o if clip.animated_rotation[j] else None for j, o in enumerate(orders)]
    return e, orders


# ---------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------

class Evaluation(dict):
    """A JSON-ready result dict; ``.series`` holds per-frame arrays for :func:`plot`.

    ``series[(method, keyset)] = {"per_frame_rot_deg": (F,), "per_joint_rot_deg": (J,)}``.
    """

    series: dict

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.series = {}
        self.joint_names = []    # the clip's joint names, for the plot's bone labels


def _key_settings(frames, steps, rate, key_sets):
    out = []
    if rate is not None:
        idx = ip.keyframe_indices(frames, rate=rate)
        out.append({"keyset": f"rate {float(rate):g}", "step": None, "rate": float(rate), "keys": idx})
    else:
        seen = set()
        for s in (steps if steps is not None else ()):
            idx = ip.keyframe_indices(frames, step=s)
            if int(s) in seen:
                continue
            seen.add(int(s))
            out.append({"keyset": f"step {int(s)}", "step": int(s), "rate": None, "keys": idx})
    for label, idx in (key_sets or ()):
        idx = np.unique(np.asarray(idx, dtype=np.int64))
        if idx.size == 0 or idx[0] < 0 or idx[-1] >= frames:
            raise GeoanimError(f"key set {label!r}: key frames out of range")
        if idx[0] != 0 or idx[-1] != frames - 1:
            idx = np.unique(np.concatenate([[0], idx, [frames - 1]]))
        out.append({"keyset": str(label), "step": None, "rate": None, "keys": idx})
    return out


def evaluate_clip(clip, *, steps=(2, 4, 8), rate=None, methods=None, objective="hybrid",
                  shell=None, against=None, progress=None, key_sets=None,
                  translations="own", fits=None) -> dict:
    """Compare interpolation methods on one clip.

    Parameters
    ----------
    clip : Clip
    steps : iterable of int
        Key steps (every ``step``-th frame plus the last, see
        :func:`geoanim.interpolation.keyframe_indices`); ``None``: (2, 4, 8).
        Ignored when ``rate`` is given.
    rate : float, optional
        Key rate in ``(0, 1]`` (fraction of frames kept); replaces ``steps``.
    methods : list of str, optional
        Method names (see :func:`parse_method`; a comma-separated string is
        split by :func:`split_methods`); default :func:`default_methods`.
    objective : str
        Objective of the per-bone metric fit (``geoanim.fit.fit_clip``).
    shell : float, optional
        Virtual-vertex distance in file units (default 2 % of the height).
    against : str, optional
        Path of a ``.geoanim`` container: adds a ``container`` row with its
        decoded reconstruction (quantisation included) and its ``bytes``.
    progress : callable, optional
        ``progress(done, total)`` after each row.
    key_sets : list of (label, frame indices), optional
        Extra explicit key settings (e.g. a glTF model's own key frames);
        frame 0 and the last frame are added when missing.
    translations : ``"own"`` (default) or ``"linear"``
        How each row interpolates the key translations.  ``own``: the row's own
        rule (:func:`_translation_rule`): ``step`` holds the previous key,
        ``squad`` and ``spline`` their flat-space forms
        (:func:`geoanim.interpolation.interpolate_vectors`), the smooth-mode
        rows the smooth mode's cubic with slopes fitted to the clip (what the
        codec stores in ``TRAT``), every other row linear.  ``linear``: linear
        for every row, so that the rows differ only in rotations.  Scales are
        linear for every row either way.
    fits : dict, optional
        A cache of the per-bone metric fits, filled and reused (keyed by the
        key frames, mode and objective; the fits do not depend on
        ``translations``): pass the same dict to two calls on the same clip, e.g.
        with both translation rules.

    Returns
    -------
    dict (an :class:`Evaluation`), JSON-ready::

        {clip, frames, fps, joints, animated_joints, height, shell, source_format,
         translations, results: [{method, keyset, step, rate, keys, inbetween, q_rot_deg, max_rot_deg,
                    q_loc, max_loc, q_loc_rel, q_hyb, vv_max, vv_max_rel, jerk_rel, ...}]}

    Geodesic-family rows add ``log_fallbacks`` (segments × joints interpolated
    by slerp because ``geodesic.log`` failed) and ``sides`` (joints per metric
    side); the ``container`` row adds ``bytes`` and ``frames_evaluated``.
    Metrics with nothing to average (e.g. no in-between frame) are ``None``.
    """
    F = clip.frames
    specs = _method_specs(methods)
    steps = _steps(steps)
    if translations not in TRANSLATION_RULES:
        raise GeoanimError(f"translations {translations!r}: expected one of "
                           f"{', '.join(TRANSLATION_RULES)}")
    settings = _key_settings(F, steps, rate, key_sets)
    src = Source(clip, shell)
    euler, orders = _euler_channels(clip)
    res = _header(clip, src, objective, translations)
    res.joint_names = list(clip.skeleton.names)
    total = len(settings) * len(specs) + (1 if against else 0)
    done = 0
    for st in settings:
        ks = KeySetting.of(clip, st, euler, orders, objective, fits)
        for spec in specs:
            rule = "linear" if translations == "linear" else _translation_rule(spec)
            tra = ks.translations(rule)
            out = _row_rotations(clip, spec, ks, tra)
            done += 1
            if out is None:            # the fit failed: no row
                continue
            rot, extra = out
            m, pf, pj = row_metrics(src, rot, tra, ks.scales, ks.inb)
            row = {"method": spec["name"], "keyset": st["keyset"], "step": st["step"], "rate": st["rate"],
                   "keys": int(len(ks.ki)), "inbetween": int(np.count_nonzero(ks.inb))}
            row.update(m)
            row.update(extra)
            _add_row(res, row, spec["name"], pf, pj)
            if progress is not None:
                progress(done, total)
    if against:
        row, pf, pj = _container_row(clip, src, against)
        _add_row(res, row, "container", pf, pj)
        done += 1
        if progress is not None:
            progress(done, total)
    return res


def _method_specs(methods) -> list:
    """Parsed methods (:func:`parse_method`), each name once, in order."""
    if methods is None:
        methods = default_methods()
    elif isinstance(methods, str):
        methods = split_methods(methods)
    specs = [parse_method(m) for m in methods]
    seen, uniq = set(), []
    for s in specs:
        if s["name"] not in seen:
            seen.add(s["name"])
            uniq.append(s)
    return uniq


def _steps(steps):
    if steps is None:
        return (2, 4, 8)
    if isinstance(steps, (int, np.integer)):
        return (int(steps),)
    return steps


def _header(clip, src, objective, translations) -> "Evaluation":
    """The result of :func:`evaluate_clip` without rows."""
    return Evaluation(
        clip=clip.name or "", frames=int(clip.frames), fps=json_float(clip.fps), joints=int(clip.joints),
        animated_joints=int(np.count_nonzero(clip.animated_rotation)),
        height=json_float(src.height), shell=json_float(src.shell), source_format=clip.source_format or "",
        objective=str(objective), translations=str(translations), results=[])


def _add_row(res, row, name, per_frame, per_joint):
    res["results"].append(row)
    res.series[(name, row["keyset"])] = {"per_frame_rot_deg": per_frame, "per_joint_rot_deg": per_joint}


@dataclass
class KeySetting:
    """One key setting of :func:`evaluate_clip` on a clip: key frames ``ki``, their times and
    rotations, the in-between mask, the linear scales of every frame, the translations of
    every rule asked so far (computed once), and what the rows need besides (the BVH Euler
    channels, the fit's objective and cache)."""

    clip: object
    ki: np.ndarray
    kt: np.ndarray
    kq: np.ndarray
    inb: np.ndarray
    scales: np.ndarray | None
    euler: np.ndarray | None
    orders: list | None
    objective: str
    fits: dict | None
    by_rule: dict

    @classmethod
    def of(cls, clip, st, euler, orders, objective, fits) -> "KeySetting":
        ki = st["keys"]
        times = clip.times
        kt = times[ki]
        inb = np.ones(clip.frames, dtype=bool)
        inb[ki] = False
        sca = ip.interpolate_vectors(kt, clip.scales[ki], times) if clip.scales is not None else None
        return cls(clip, ki, kt, clip.rotations[ki], inb, sca, euler, orders, objective, fits, {})

    def translations(self, rule):
        """(F, J, 3) translations of every frame by ``rule`` (:func:`_translations`)."""
        if rule not in self.by_rule:
            self.by_rule[rule] = _translations(self.clip, self.ki, rule)
        return self.by_rule[rule]

    def fit(self, mode):
        """(beta, gamma, side) of the per-bone fit of ``mode`` at these keys (cached in ``fits``)."""
        fkey = (self.ki.tobytes(), mode, self.objective)
        if self.fits is not None and fkey in self.fits:
            return self.fits[fkey]
        fitres = _fit(self.clip, self.ki, self.objective, mode)
        if self.fits is not None:
            self.fits[fkey] = fitres
        return fitres


def _row_rotations(clip, spec, ks: KeySetting, tra):
    """``(rotations (F, J, 4), extra row fields)`` of one method at one key setting, or None
    when its fit failed.  ``tra``: the row's translations (the smooth row's choice is judged
    with them)."""
    if spec["kind"] == "basic":
        return _basic_rotations(clip, spec["name"], ks), {}
    if spec["kind"] == "fixed":
        return _fixed_rotations(clip, spec, ks)
    return _fitted_rotations(clip, spec["mode"], ks, tra)


def _basic_rotations(clip, name, ks: KeySetting):
    if name == "exact":
        return clip.rotations
    params = {}
    if name == "linear" and ks.euler is not None:
        params = {"key_euler": ks.euler[ks.ki], "orders": ks.orders}
    return ip.interpolate(name, ks.kt, ks.kq, clip.times, **params)


def _fixed_rotations(clip, spec, ks: KeySetting):
    """A ``MODE:BETA,GAMMA,SIDE`` row: one metric for every bone."""
    J = clip.joints
    extra = {}
    fb, fg = np.full(J, spec["beta"]), np.full(J, spec["gamma"])
    fs = np.full(J, 0 if spec["side"] == "left" else 1)
    if spec["mode"] == "smooth":     # with its rates fitted to this clip
        rot, good = fixed_rows(clip, ks.ki, fb, fg, fs, times=clip.times)
        ok = None          # (a joint whose metric failed fell back to beta = gamma = 1)
        if np.any(clip.animated_rotation):
            extra["values_per_key"] = 6.0
    else:
        rot, ok = _geodesic_rows(spec["mode"], ks.kt, ks.kq, clip.times, fb, fg, fs)
    extra["log_fallbacks"] = ok
    return rot, extra


def _fitted_rotations(clip, mode, ks: KeySetting, tra):
    """A fitted geodesic-family row: the per-bone fit (for the smooth mode plus the encoder's
    per-bone curve choice, judged with the row's translations ``tra``)."""
    fitres = ks.fit(mode)
    if fitres is None:
        return None
    extra = {}
    b, g, sd = fitres
    if mode == "smooth":      # plus the fitted key-velocity scale
        rot, choice = fitted_rows(clip, ks.ki, b, g, sd, objective=ks.objective, times=clip.times,
                                  t_hat=tra[ks.inb])
        b, g, sd, ok = choice["beta"], choice["gamma"], choice["side"], None
        anim = np.asarray(clip.animated_rotation, dtype=bool)
        if np.any(anim):
            extra["values_per_key"] = 3.0 + 3.0 * float(np.mean(choice["rule"][anim] == 2))
    else:
        rot, ok = _geodesic_rows(mode, ks.kt, ks.kq, clip.times, b, g, sd)
    extra["log_fallbacks"] = ok
    extra["sides"] = {"left": int(np.count_nonzero(sd == 0)), "right": int(np.count_nonzero(sd == 1))}
    return rot, extra


evaluate = evaluate_clip


def _translation_rule(spec) -> str:
    """The ``translations="own"`` rule of a parsed method: a
    :data:`geoanim.interpolation.VECTOR_METHODS` name, or ``"smooth"``."""
    if spec["kind"] == "basic":
        return spec["name"] if spec["name"] in ip.VECTOR_METHODS else "linear"   # slerp: linear
    return "smooth" if spec["mode"] == "smooth" else "linear"                    # geodesic: linear


def _translations(clip, key_indices, rule):
    """(F, J, 3) translations of every frame from the keys ``key_indices`` by ``rule``.

    ``smooth``: :func:`geoanim.smooth.smooth_vectors` with the slope offsets of
    :func:`geoanim.smooth.fit_vector_offsets` fitted (unquantized) to the
    source on the in-between frames (:func:`geoanim.smooth.fitted_vectors`, as
    the codec's ``TRAT``), on the tracks that are not exactly constant (the codec
    also holds tracks constant within its quantization tolerance).
    """
    ki = np.asarray(key_indices, dtype=np.int64)
    times = clip.times
    kt, kv = times[ki], clip.translations[ki]
    if rule != "smooth":
        return ip.interpolate_vectors(kt, kv, times, method=rule)
    out = ip.interpolate_vectors(kt, kv, times)
    moving = np.any(clip.translations != clip.translations[:1], axis=(0, 2))
    if len(ki) < 2 or not np.any(moving):
        return out
    jj = np.nonzero(moving)[0]
    inb = np.setdiff1d(np.arange(clip.frames), ki)
    out[:, jj] = fitted_vectors(kt, kv[:, jj], times[inb], clip.translations[inb][:, jj],
                                out_times=times)[0]
    return out


def _geodesic_rows(mode, kt, kq, times, beta, gamma, side):
    """(rotations, number of log fallbacks) for a geodesic-family mode."""
    if mode == "geodesic":
        rot, ok = ip.geodesic_interpolate(kt, kq, times, beta, gamma, side, return_ok=True)
        return rot, int(np.count_nonzero(~ok))
    rot = ip.interpolate(mode, kt, kq, times, beta=beta, gamma=gamma, side=side)
    return rot, None


def _fit(clip, key_indices, objective, mode):
    """(beta, gamma, side) arrays of the per-bone fit of ``mode`` on the clip's own keys."""
    fitter = fit_clip_smooth if mode == "smooth" else fit_clip
    kw = {} if mode == "smooth" else {"interp": mode}
    fr = fitter(clip, np.asarray(key_indices), objective=objective, **kw)
    J = clip.joints
    b = np.broadcast_to(np.asarray(fr.beta, dtype=np.float64), (J,))
    g = np.broadcast_to(np.asarray(fr.gamma, dtype=np.float64), (J,))
    sd = side_array(fr.side, (J,))
    return b, g, sd


def _container_keys(dec, frames, fps):
    """Source frame indices of the container's keys, if the decoded clip tells them."""
    ex = dec.extra if isinstance(dec.extra, dict) else {}
    for k in ("key_indices", "key_frames", "keyframes"):
        v = ex.get(k)
        if v is not None:
            idx = np.asarray(v, dtype=np.int64).reshape(-1)
            if idx.size and idx.min() >= 0 and idx.max() < frames:
                return np.unique(idx)
    v = ex.get("key_times")
    if v is not None:
        idx = np.unique(np.round(np.asarray(v, dtype=np.float64).reshape(-1) * fps).astype(np.int64))
        if idx.size and idx.min() >= 0 and idx.max() < frames:
            return idx
    return None


def _common_frames(clip, src, dec, stored_keys, path, stored_fps=None):
    """Both clips cut to the frames they share, with a warning.  ``dec`` was decoded
    at the reference's rate, so its frame ``f`` is at the reference's frame time
    ``f / fps``; a count that differs (a duration rounded differently, e.g. a
    source read at another ``--fps`` than it was encoded at) leaves frames at the
    end of one clip with nothing to compare against: those are dropped.  Durations
    that differ by more than one frame of the container's rate plus one of the
    reference's (``stored_fps``; two reference frames when unknown) are another
    clip: refused."""
    n = min(dec.frames, clip.frames)
    fps = float(clip.fps)
    slack = (1.0 / stored_fps if stored_fps else 1.0 / fps) + 1.0 / fps + 1e-9
    if n < 1 or abs(dec.frames - clip.frames) / fps > slack:
        raise GeoanimError(f"the container decodes to {dec.frames} frames at {fps:g} fps, the clip has "
                           f"{clip.frames}: durations differ by more than a frame (another clip?)", path)
    warn(f"the container decodes to {dec.frames} frames at {float(clip.fps):g} fps, the input has "
         f"{clip.frames}: compared on the {n} frames both cover (0 to {(n - 1) / float(clip.fps):.4g} s)",
         path)
    if clip.frames != n:
        clip = clip.window(0, n)
        src = Source(clip, src.shell)
    if dec.frames != n:
        dec = dec.window(0, n)
    if stored_keys is not None:
        stored_keys = stored_keys[stored_keys < n]
    return clip, src, dec, stored_keys


def _stored_keys(data, path, clip):
    """``(fps, key frames)`` the container stores, the keys only when its grid is the clip's: a
    frame where every keyed bone has a key (per-bone keys: KMSK in version 1, key lists in 3)."""
    same = None
    if v3.is_v3(data):
        t = v3.unpack(data, path)
        if t.frames == clip.frames and abs(t.fps - float(clip.fps)) <= 1e-9 * float(clip.fps):
            lists = [t.key_lists[r.key_list] for r in t.rot_tracks.values()]
            same = functools.reduce(np.intersect1d, lists) if lists else None
        return float(t.fps), same
    c = unpack(data, path)
    if c.frames == clip.frames and abs(float(c.fps) - float(clip.fps)) <= 1e-9 * float(clip.fps):
        same = np.asarray(c.key_frames, dtype=np.int64)
        km = getattr(c, "key_mask", None)
        if km is not None:
            same = same[np.asarray(km)[:, ~np.asarray(c.rot_const, bool)].all(axis=1)]
    return float(c.fps), same


def _container_row(clip, src, path):
    data = read_bytes(path)
    try:
        dec = decode_bytes(data, path, fps=clip.fps)
    except GeoanimError as e:
        raise e.with_path(path)
    stored_fps, stored_keys = _stored_keys(data, path, clip)
    if dec.joints != clip.joints or list(dec.skeleton.names) != list(clip.skeleton.names):
        raise GeoanimError("the container's skeleton does not match the clip's "
                           f"({dec.joints} joints vs {clip.joints})", path)
    if dec.frames != clip.frames:
        clip, src, dec, stored_keys = _common_frames(clip, src, dec, stored_keys, path, stored_fps)
    ki = stored_keys if stored_keys is not None else _container_keys(dec, clip.frames, clip.fps)
    fm = np.ones(clip.frames, dtype=bool)
    if ki is not None:
        fm[ki] = False
    sca = dec.scales
    if clip.scales is not None and sca is None:
        sca = np.ones(clip.translations.shape)
    m, pf, pj = row_metrics(src, dec.rotations, dec.translations, sca, fm)
    step = None
    if ki is not None and len(ki) >= 2:
        d = np.diff(ki[:-1]) if len(ki) > 2 else np.diff(ki)
        if d.size and np.all(d == d[0]) and ki[-1] - ki[-2] <= d[0]:
            step = int(d[0])
    row = {"method": "container", "keyset": "container", "step": step, "rate": None,
           "keys": int(len(ki)) if ki is not None else None,
           "inbetween": int(np.count_nonzero(fm))}
    row.update(m)
    row["bytes"] = int(len(data))
    row["frames_evaluated"] = "inbetween" if ki is not None else "all"
    return row, pf, pj



