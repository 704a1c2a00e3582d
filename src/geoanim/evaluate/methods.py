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

import math

import numpy as np

from ..curves import interpolation as ip
from ..curves.keys import side_array
from ..curves.smooth_vectors import fitted_vectors
from ..decode import decode_bytes
from ..encoder.fit import fit_clip
from ..encoder.smooth_fit import fit_clip_smooth, fitted_rows, fixed_rows
from ..errors import GeoanimError, warn
from ..fileio import read_bytes, write_bytes_atomic
from ..format.container import unpack
from ..metrics import METRICS, Source, json_float, row_metrics

__all__ = ["evaluate_clip", "evaluate", "aggregate", "format_table", "format_aggregate",
           "csv_rows", "plot", "parse_method", "split_methods", "default_methods", "METRICS",
           "hybrid"]

BASIC_METHODS = ("step", "linear", "slerp", "squad", "spline")

REFERENCE_METHODS = ("exact",)
"""Rows offered on request only, never marked best nor counted as wins: ``exact``
keeps the source rotation at every frame (no rotation error), so its position
errors are those of the keys' linear translations alone; under
``translations="linear"`` it is the floor of every row's ``q_loc`` up to a
cancellation of errors."""

TRANSLATION_RULES = ("own", "linear")
"""``translations=`` of :func:`evaluate_clip`: each row's own rule, or linear for every row."""


# ---------------------------------------------------------------------------
# methods
# ---------------------------------------------------------------------------

def default_methods() -> list:
    """``step linear slerp squad spline``, every geodesic-family mode (``geodesic``
    first, the others sorted) and, for every mode other than ``geodesic`` (whose
    ``beta = gamma = 1`` case is ``slerp``), its ``MODE:1,1,left`` row."""
    modes = sorted(m for m in ip.GEODESIC_MODES if m != "geodesic")
    return list(BASIC_METHODS) + ["geodesic"] + modes + [f"{m}:1,1,left" for m in modes]


def parse_method(name: str) -> dict:
    """``{"name", "kind", ...}`` of a method name.

    kind ``basic`` (``step``, ``linear``, ...), ``fitted`` (a geodesic-family
    mode fitted per bone) or ``fixed`` (``geodesic:BETA,GAMMA,SIDE``: one metric
    for every bone; the label is normalised to ``geodesic:%g,%g,left|right``).
    """
    s = str(name).strip()
    if s in BASIC_METHODS or s in REFERENCE_METHODS:
        return {"name": s, "kind": "basic"}
    if s in ip.GEODESIC_MODES:
        return {"name": s, "kind": "fitted", "mode": s}
    if ":" in s:
        mode, _, arg = s.partition(":")
        mode = mode.strip()
        if mode in ip.GEODESIC_MODES:
            parts = [p.strip() for p in arg.split(",")]
            if len(parts) != 3:
                raise GeoanimError(f"method {s!r}: expected {mode}:BETA,GAMMA,SIDE "
                                   "(e.g. geodesic:1.5,0.8,left)")
            try:
                b, g = float(parts[0]), float(parts[1])
            except ValueError:
                raise GeoanimError(f"method {s!r}: BETA and GAMMA must be numbers") from None
            if not (math.isfinite(b) and math.isfinite(g) and b > 0 and g > 0):
                raise GeoanimError(f"method {s!r}: BETA and GAMMA must be finite and > 0")
            side = parts[2].lower()
            if side not in ("left", "right"):
                raise GeoanimError(f"method {s!r}: SIDE must be left or right")
            return {"name": f"{mode}:{b:g},{g:g},{side}", "kind": "fixed", "mode": mode,
                    "beta": b, "gamma": g, "side": side}
    known = ", ".join(default_methods() + ["geodesic:BETA,GAMMA,SIDE"] + list(REFERENCE_METHODS))
    raise GeoanimError(f"unknown method {s!r} (known: {known})")


def split_methods(text: str) -> list:
    """Method names from a comma-separated string, keeping ``geodesic:B,G,S`` whole.

    ``"slerp,geodesic:1,1,left,squad"`` -> ``["slerp", "geodesic:1,1,left", "squad"]``.
    """
    out, parts = [], [p.strip() for p in str(text).split(",")]
    i = 0
    while i < len(parts):
        p = parts[i]
        if ":" in p:
            out.append(",".join(parts[i:i + 3]))
            i += 3
        else:
            if p:
                out.append(p)
            i += 1
    return out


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
# metrics
# ---------------------------------------------------------------------------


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
    F, J = clip.frames, clip.joints
    if methods is None:
        methods = default_methods()
    elif isinstance(methods, str):
        methods = split_methods(methods)
    if steps is None:
        steps = (2, 4, 8)
    elif isinstance(steps, (int, np.integer)):
        steps = (int(steps),)
    if translations not in TRANSLATION_RULES:
        raise GeoanimError(f"translations {translations!r}: expected one of "
                           f"{', '.join(TRANSLATION_RULES)}")
    specs = [parse_method(m) for m in methods]
    seen, uniq = set(), []
    for s in specs:
        if s["name"] not in seen:
            seen.add(s["name"])
            uniq.append(s)
    specs = uniq
    settings = _key_settings(F, steps, rate, key_sets)
    src = Source(clip, shell)
    times = clip.times
    euler, orders = _euler_channels(clip)
    res = Evaluation(
        clip=clip.name or "", frames=int(F), fps=json_float(clip.fps), joints=int(J),
        animated_joints=int(np.count_nonzero(clip.animated_rotation)),
        height=json_float(src.height), shell=json_float(src.shell), source_format=clip.source_format or "",
        objective=str(objective), translations=str(translations), results=[])
    res.joint_names = list(clip.skeleton.names)
    total = len(settings) * len(specs) + (1 if against else 0)
    done = 0
    for st in settings:
        ki = st["keys"]
        kt = times[ki]
        inb = np.ones(F, dtype=bool)
        inb[ki] = False
        sca = ip.interpolate_vectors(kt, clip.scales[ki], times) if clip.scales is not None else None
        kq = clip.rotations[ki]
        tras = {}                              # translation rule -> (F, J, 3), computed once
        for spec in specs:
            extra = {}
            name = spec["name"]
            rule = "linear" if translations == "linear" else _translation_rule(spec)
            if rule not in tras:
                tras[rule] = _translations(clip, ki, rule)
            tra = tras[rule]
            if spec["kind"] == "basic":
                params = {}
                if name == "linear" and euler is not None:
                    params = {"key_euler": euler[ki], "orders": orders}
                rot = clip.rotations if name == "exact" else ip.interpolate(name, kt, kq, times, **params)
            elif spec["kind"] == "fixed":
                fb, fg = np.full(J, spec["beta"]), np.full(J, spec["gamma"])
                fs = np.full(J, 0 if spec["side"] == "left" else 1)
                if spec["mode"] == "smooth":     # with its rates fitted to this clip
                    rot, good = fixed_rows(clip, ki, fb, fg, fs, times=times)
                    ok = None          # (a joint whose metric failed fell back to beta = gamma = 1)
                    if np.any(clip.animated_rotation):
                        extra["values_per_key"] = 6.0
                else:
                    rot, ok = _geodesic_rows(spec["mode"], kt, kq, times, fb, fg, fs)
                extra["log_fallbacks"] = ok
            else:
                fkey = (ki.tobytes(), spec["mode"], objective)
                if fits is not None and fkey in fits:
                    fitres = fits[fkey]
                else:
                    fitres = _fit(clip, ki, objective, spec["mode"])
                    if fits is not None:
                        fits[fkey] = fitres
                if fitres is None:
                    done += 1
                    continue
                b, g, sd = fitres
                if spec["mode"] == "smooth":      # plus the fitted key-velocity scale
                    rot, choice = fitted_rows(clip, ki, b, g, sd, objective=objective, times=times,
                                              t_hat=tra[inb])
                    b, g, sd, ok = choice["beta"], choice["gamma"], choice["side"], None
                    anim = np.asarray(clip.animated_rotation, dtype=bool)
                    if np.any(anim):
                        extra["values_per_key"] = 3.0 + 3.0 * float(np.mean(choice["rule"][anim] == 2))
                else:
                    rot, ok = _geodesic_rows(spec["mode"], kt, kq, times, b, g, sd)
                extra["log_fallbacks"] = ok
                extra["sides"] = {"left": int(np.count_nonzero(sd == 0)),
                                  "right": int(np.count_nonzero(sd == 1))}
            m, pf, pj = row_metrics(src, rot, tra, sca, inb)
            row = {"method": name, "keyset": st["keyset"], "step": st["step"], "rate": st["rate"],
                   "keys": int(len(ki)), "inbetween": int(np.count_nonzero(inb))}
            row.update(m)
            row.update(extra)
            res["results"].append(row)
            res.series[(name, st["keyset"])] = {"per_frame_rot_deg": pf, "per_joint_rot_deg": pj}
            done += 1
            if progress is not None:
                progress(done, total)
    if against:
        row, pf, pj = _container_row(clip, src, against)
        res["results"].append(row)
        res.series[("container", row["keyset"])] = {"per_frame_rot_deg": pf, "per_joint_rot_deg": pj}
        done += 1
        if progress is not None:
            progress(done, total)
    return res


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


def _container_row(clip, src, path):
    data = read_bytes(path)
    try:
        dec = decode_bytes(data, path, fps=clip.fps)
    except GeoanimError as e:
        raise e.with_path(path)
    stored_keys = None
    stored_fps = None
    try:  # the container's own key frames (source frames), when its grid is the clip's
        c = unpack(data, path)
        stored_fps = float(c.fps)
        if c.frames == clip.frames and abs(float(c.fps) - float(clip.fps)) <= 1e-9 * float(clip.fps):
            stored_keys = np.asarray(c.key_frames, dtype=np.int64)
            km = getattr(c, "key_mask", None)      # per-bone key times (KMSK)
            if km is not None:                     # a key frame only where every keyed bone has it
                stored_keys = stored_keys[np.asarray(km)[:, ~np.asarray(c.rot_const, bool)].all(axis=1)]
    except (ImportError, AttributeError):
        pass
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


# ---------------------------------------------------------------------------
# aggregation and formatting
# ---------------------------------------------------------------------------

def _better(metric):
    """Sort key: lower is better (jerk_rel: closer to 1, i.e. |log jerk_rel|)."""
    if metric == "jerk_rel":
        return lambda v: abs(math.log(v)) if v and v > 0 else math.inf
    return lambda v: v


def _best(rows, metric, rel_tol=1e-9):
    """Methods (names) with the best value of ``metric`` among ``rows`` (ties all win;
    :data:`REFERENCE_METHODS` rows never)."""
    key = _better(metric)
    vals = [(key(r[metric]), r["method"]) for r in rows
            if r.get(metric) is not None and r["method"] not in REFERENCE_METHODS]
    if not vals:
        return []
    b = min(v for v, _ in vals)
    return [m for v, m in vals if v <= b + rel_tol * abs(b) + 1e-15]


def aggregate(per_clip_results: list) -> dict:
    """Means over clips per (method, keyset) and win counts.

    Returns ``{"clips": n, "rows": [{method, keyset, step, clips, <metric>: mean, ...}],
    "wins": {metric: {keyset: {method: n}}}, "wins_total": {metric: {method: n}}}``.
    A metric's mean is over the clips where it is defined (the row's ``clips``
    counts the clips that have the row).  A method *wins* a clip and keyset for
    a metric when its value is the best of that clip and keyset (ties: each
    tied method wins); the ``container`` keyset and :data:`REFERENCE_METHODS` are
    not counted.
    """
    order, groups = [], {}
    for res in per_clip_results:
        for r in res["results"]:
            k = (r["method"], r["keyset"])
            if k not in groups:
                groups[k] = []
                order.append(k)
            groups[k].append(r)
    keysets = []
    for _, ks in order:
        if ks not in keysets:
            keysets.append(ks)
    rows = []
    for ks in keysets:
        for (m, k) in order:
            if k != ks:
                continue
            rs = groups[(m, k)]
            row = {"method": m, "keyset": k, "step": rs[0].get("step"), "clips": len(rs)}
            for met in METRICS:
                v = [r[met] for r in rs if r.get(met) is not None]
                row[met] = json_float(np.mean(v)) if v else None
            rows.append(row)
    wins = {met: {} for met in METRICS}
    wins_total = {met: {} for met in METRICS}
    methods = []
    for m, _ in order:
        if m not in methods and m != "container" and m not in REFERENCE_METHODS:
            methods.append(m)
    for met in METRICS:
        for ks in keysets:
            if ks == "container":
                continue
            wins[met][ks] = {m: 0 for m in methods}
        wins_total[met] = {m: 0 for m in methods}
    for res in per_clip_results:
        by_ks = {}
        for r in res["results"]:
            if r["keyset"] != "container":
                by_ks.setdefault(r["keyset"], []).append(r)
        for ks, rs in by_ks.items():
            for met in METRICS:
                for m in _best(rs, met):
                    wins[met][ks][m] = wins[met][ks].get(m, 0) + 1
                    wins_total[met][m] = wins_total[met].get(m, 0) + 1
    return {"clips": len(per_clip_results), "rows": rows, "wins": wins, "wins_total": wins_total}


_COLS = [("q_rot_deg", "q_rot°", "{:.4f}"), ("max_rot_deg", "max_rot°", "{:.3f}"),
         ("q_loc", "q_loc", "{:.4g}"), ("max_loc", "max_loc", "{:.4g}"),
         ("q_loc_rel", "q_loc_rel", "{:.3e}"), ("q_hyb", "q_hyb", "{:.3e}"),
         ("vv_max", "vv_max", "{:.4g}"), ("vv_max_rel", "vv_rel", "{:.3e}"),
         ("jerk_rel", "jerk_rel", "{:.3f}")]


def _fmt(v, f):
    return "-" if v is None else f.format(v)


def _table(rows, head_extra=()):
    """Plain-text table of rows grouped by keyset, best value of each column marked ``*``."""
    cols = [("keyset", "keys", None), ("method", "method", None)] + list(head_extra) + _COLS
    lines = []
    cells = []
    keysets = []
    for r in rows:
        if r["keyset"] not in keysets:
            keysets.append(r["keyset"])
    for ks in keysets:
        rs = [r for r in rows if r["keyset"] == ks]
        best = {c: set(_best(rs, c)) if len(rs) > 1 else set() for c, _, f in cols if f}
        for r in rs:
            line = []
            for c, _, f in cols:
                if f is None:
                    line.append(str(r.get(c, "")))
                else:
                    s = _fmt(r.get(c), f)
                    if r["method"] in best.get(c, ()) and r.get(c) is not None:
                        s += "*"
                    line.append(s)
            cells.append(line)
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h)
              for i, (_, h, _) in enumerate(cols)]
    lines.append("  ".join(h.ljust(w) if i < 2 else h.rjust(w)
                           for i, ((_, h, _), w) in enumerate(zip(cols, widths))))
    for c in cells:
        lines.append("  ".join(x.ljust(w) if i < 2 else x.rjust(w)
                               for i, (x, w) in enumerate(zip(c, widths))))
    return "\n".join(lines)


def format_table(result) -> str:
    """A text table per clip (``result`` is one :func:`evaluate_clip` result or a
    list of them); the best value of each column within a key setting is marked
    ``*`` (lowest; ``jerk_rel``: closest to 1)."""
    results = result if isinstance(result, list) else [result]
    out = []
    for r in results:
        head = (f"{r['clip'] or '(unnamed)'}: {r['frames']} frames at {r['fps']:g} fps, "
                f"{r['joints']} joints ({r['animated_joints']} rotating), height {r['height']:.4g}, "
                f"vv shell {r['shell']:.4g}, translations {r.get('translations', 'linear')}")
        out.append(head + "\n" + _table(r["results"]) + _values_note(r["results"],
                                                                     r.get("translations")))
    return "\n\n".join(out) + "\n"


def _values_note(rows, translations=None) -> str:
    """A footnote when some row stores more than the key rotation per key (fitted rates)."""
    more = sorted({(r["method"], r["values_per_key"]) for r in rows
                   if (r.get("values_per_key") or 3.0) > 3.0})
    if not more:
        return ""
    names = ", ".join(sorted({m for m, _ in more}))
    vmax = max(v for _, v in more)
    tra = "; moving translations: a slope too" if translations == "own" else ""
    return (f"\nnote: {names} store a fitted velocity with every key (rotations: up to {vmax:g}"
            f" numbers per key and bone, the other rows 3{tra}): compare file sizes with"
            f" `geoanim encode`")


def format_aggregate(agg) -> str:
    """Text table of :func:`aggregate`'s means and q_rot_deg wins."""
    rows = []
    for r in agg["rows"]:
        w = agg["wins"]["q_rot_deg"].get(r["keyset"], {}).get(r["method"])
        rows.append(dict(r, wins="-" if w is None else str(w)))
    head = f"mean over {agg['clips']} clip(s); wins = clips where the method has the lowest q_rot°"
    tab = _table(rows, head_extra=[("clips", "clips", None), ("wins", "wins", None)])
    return head + "\n" + tab + "\n"


_CSV_HEAD = ("clip", "frames", "fps", "joints", "height", "translations")
_CSV_ROW = ("method", "keyset", "step", "rate", "keys", "inbetween") + METRICS + (
    "log_fallbacks", "bytes", "values_per_key")


def csv_rows(results) -> list:
    """Flat dicts (one per clip and row) with fixed keys, for ``csv.DictWriter``.

    ``results``: one :func:`evaluate_clip` result or a list of them.  Missing
    values are ``""``.
    """
    results = results if isinstance(results, list) else [results]
    out = []
    for res in results:
        for r in res["results"]:
            d = {k: res.get(k) for k in _CSV_HEAD}
            d.update({k: r.get(k) for k in _CSV_ROW})
            out.append({k: ("" if v is None else v) for k, v in d.items()})
    return out


PLOT_HINT = ("--plot needs matplotlib, which is not installed: pip install matplotlib"
             " (or pip install '.[plot]' in the geoanim checkout)")


def have_matplotlib() -> bool:
    """Whether :func:`plot` can run (matplotlib importable)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def bone_labels(res) -> list:
    """The x labels of the per-bone panel of :func:`plot`: the joint names of the
    evaluated clip (``res.joint_names``), else the joint indices."""
    names = list(getattr(res, "joint_names", None) or [])
    if len(names) == res["joints"]:
        return [str(n) for n in names]
    return [str(j) for j in range(res["joints"])]


def plot(results, path) -> None:
    """One PNG: per key setting, the mean rotation error per frame of every
    method (left) and the mean error per bone of the best two methods by
    ``q_rot_deg`` (right).  ``results``: one result or a list (one block of
    rows per clip).  Needs matplotlib (Agg backend)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise GeoanimError(PLOT_HINT) from None
    import io
    results = results if isinstance(results, list) else [results]
    blocks = []
    for res in results:
        keysets = []
        for r in res["results"]:
            if r["keyset"] not in keysets:
                keysets.append(r["keyset"])
        for ks in keysets:
            blocks.append((res, ks))
    blocks = blocks[:12]
    if not blocks:
        raise GeoanimError("nothing to plot")
    fig, axes = plt.subplots(len(blocks), 2, figsize=(13, 3.2 * len(blocks)), squeeze=False)
    for (res, ks), (a0, a1) in zip(blocks, axes):
        series = getattr(res, "series", {}) or {}
        rows = [r for r in res["results"] if r["keyset"] == ks]
        fps = res.get("fps") or 1.0
        for r in rows:
            s = series.get((r["method"], ks))
            if s is None:
                continue
            y = np.asarray(s["per_frame_rot_deg"])
            a0.plot(np.arange(len(y)) / fps, y, lw=0.8, label=r["method"])
        a0.set_title(f"{res['clip'] or '(unnamed)'} — {ks}: mean rotation error per frame", fontsize=9)
        a0.set_xlabel("time (s)")
        a0.set_ylabel("degrees")
        a0.legend(fontsize=7, ncol=3)
        ranked = sorted((r for r in rows if r.get("q_rot_deg") is not None),
                        key=lambda r: (r["q_rot_deg"], r["method"]))[:2]
        J = res["joints"]
        w = 0.4
        for i, r in enumerate(ranked):
            s = series.get((r["method"], ks))
            if s is None:
                continue
            a1.bar(np.arange(J) + (i - 0.5) * w, np.asarray(s["per_joint_rot_deg"]), width=w,
                   label=f"{r['method']} (q_rot {r['q_rot_deg']:.3f}°)")
        a1.set_title("mean rotation error per bone (in-between frames), best two", fontsize=9)
        a1.set_xticks(np.arange(J))
        a1.set_xticklabels(bone_labels(res), rotation=90, fontsize=max(4, min(7, 400 // max(J, 1))))
        a1.set_xlabel("bone")
        a1.set_ylabel("degrees")
        if ranked:
            a1.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, metadata={"Software": None})
    plt.close(fig)
    write_bytes_atomic(str(path), buf.getvalue())


# ---------------------------------------------------------------------------
# compare two clips on one frame grid (added for benchmarks/compare_peers.py)
# ---------------------------------------------------------------------------

