"""Random access to a version-3 container: the pose at any time (``docs/format.md`` §3.5, §6).

``geoanim.open(path_or_bytes)`` returns an :class:`Animation`; ``.sample(times)`` gives every
joint's local rotation, translation and scale at those times without decoding the clip.  The
keys are rebuilt once when the file is opened (each rotation key is the metric exponential of
the one before it).  This module is the reference decoder of version 3; it imports only
``core`` and ``format``.
"""

from __future__ import annotations

import math
import os

import numpy as np

from .clip import Clip
from .core.top import chain, sample_tracks
from .errors import FormatError, GeoanimError
from .format import v3
from .format.contents import MAGIC
from .format.multi import is_multi, unpack_multi
from .format.quantize import dequantize_quaternions

__all__ = ["Animation", "open_animation", "rebuild_rotation_keys", "rebuild_vector_keys"]


def rebuild_rotation_keys(tracks: v3.Tracks) -> dict:
    """``{joint: (n + 1, 4) keys}`` of every keyed rotation track (§3.5): the first key from
    its smallest-three fields, then ``q_{k+1} = EXP(q_k, v_k) / |EXP(q_k, v_k)|``, all tracks
    advanced together one key at a time."""
    js = sorted(tracks.rot_tracks)
    if not js:
        return {}
    rt = [tracks.rot_tracks[j] for j in js]
    ns = np.array([len(t.s) for t in rt])
    T, nmax = len(js), int(ns.max())
    qb = np.array([t.qbits for t in rt])
    idx = np.array([t.q_index for t in rt])
    codes = np.array([np.asarray(t.q_codes, np.uint64) for t in rt]).reshape(T, 3)
    q0 = dequantize_quaternions(idx, codes, qb)          # the first keys, each with its bits
    v = np.zeros((T, nmax, 3))
    for i, t in enumerate(rt):
        v[i, :ns[i]] = t.vstep * t.s.astype(np.float64)
    q = chain(q0, v, ns, tracks.beta[js], tracks.gamma[js], tracks.side[js])
    return {j: q[i, :ns[i] + 1].copy() for i, j in enumerate(js)}


def rebuild_vector_keys(vt: dict) -> dict:
    """``{joint: (n + 1, 3) key values}``: ``base + step * u`` per component (§3.6)."""
    return {j: np.asarray(t.base, np.float64)[None] + t.step * np.asarray(t.u, np.float64) for j, t in vt.items()}


class _Keyed:
    """Keyed tracks of one kind, concatenated: frames, values and per-track offsets."""

    def __init__(self, joints, lists, key_list_of, values, F):
        self.joints = np.asarray(joints, dtype=np.int64)
        self.F = F
        fr = [lists[key_list_of[j]] for j in joints]
        self.n = np.array([len(f) - 1 for f in fr], dtype=np.int64)
        self.start = np.concatenate([[0], np.cumsum(self.n + 1)])[:-1]
        self.frames = np.concatenate(fr).astype(np.int64) if fr else np.zeros(0, np.int64)
        self.comb = self.frames + np.repeat(np.arange(len(fr)) * F, self.n + 1)
        self.values = np.concatenate([values[j] for j in joints]) if fr else np.zeros((0, 4))

    def locate(self, x: np.ndarray):
        """For positions ``x (T,)``: global key index ``(T, n_tracks)`` of each segment start,
        ``u`` and whether ``x`` is at or past the last key."""
        xi = np.floor(x).astype(np.int64)
        tr = np.arange(len(self.n)) * self.F
        g = np.searchsorted(self.comb, xi[:, None] + tr[None, :], side="right") - 1
        k = g - self.start[None, :]
        last = k >= self.n[None, :]
        k = np.minimum(k, self.n[None, :] - 1)
        g = self.start[None, :] + k
        f0 = self.frames[g].astype(np.float64)
        f1 = self.frames[g + 1].astype(np.float64)
        u = (x[:, None] - f0) / (f1 - f0)
        return g, u, last


class Animation:
    """One animation of a version-3 container, ready to be sampled.

    Attributes: ``joints`` (names), ``parents``, ``fps``, ``frames``, ``duration`` (seconds,
    ``(frames - 1) / fps``), ``skeleton``, ``name``, ``tracks`` (the stored
    :class:`~geoanim.format.v3.Tracks`)."""

    def __init__(self, tracks: v3.Tracks):
        self.tracks = t = tracks
        self.skeleton = t.skeleton
        self.joints = list(t.skeleton.names)
        self.parents = np.asarray(t.skeleton.parents)
        self.fps = float(t.fps)
        self.frames = int(t.frames)
        self.duration = (self.frames - 1) / self.fps
        self.name = t.name
        J = t.joints
        rk = rebuild_rotation_keys(t)
        self._rot = _Keyed(sorted(rk), t.key_lists, {j: x.key_list for j, x in t.rot_tracks.items()}, rk, t.frames)
        self._vel = np.concatenate([t.rot_tracks[j].vstep * t.rot_tracks[j].s.astype(np.float64)
                                    for j in sorted(rk)]) if rk else np.zeros((0, 3))
        self._vel_start = np.concatenate([[0], np.cumsum([len(t.rot_tracks[j].s) for j in sorted(rk)])])[:-1]
        jr = self._rot.joints
        self._metric = (t.beta[jr].copy(), t.gamma[jr].copy(), t.side[jr].astype(np.int64))
        self._rot_args = (np.ascontiguousarray(self._rot.values), np.ascontiguousarray(self._vel),
                          self._rot.frames, self._rot.start.astype(np.int64), self._vel_start.astype(np.int64),
                          self._rot.n.astype(np.int64), *self._metric)
        self._rot_const = np.asarray(t.rot_values, dtype=np.float64)
        tk = rebuild_vector_keys(t.trans_tracks)
        self._tra = _Keyed(sorted(tk), t.key_lists, {j: x.key_list for j, x in t.trans_tracks.items()}, tk, t.frames)
        self._tra_const = np.asarray(t.trans_values, dtype=np.float64)
        if t.scale_const is not None:
            sk = rebuild_vector_keys(t.scale_tracks)
            self._scl = _Keyed(sorted(sk), t.key_lists, {j: x.key_list for j, x in t.scale_tracks.items()}, sk,
                               t.frames)
            self._scl_const = np.asarray(t.scale_values, dtype=np.float64)
        else:
            self._scl = None
            self._scl_const = np.ones((J, 3))

    def positions(self, times) -> np.ndarray:
        """Source frame positions ``x = t · fps`` clamped to ``[0, frames - 1]`` (§6 step 1)."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(t)):
            raise GeoanimError("sample times must be finite")
        return np.clip(t * self.fps, 0.0, self.frames - 1.0)

    def sample(self, times):
        """The pose at each time (seconds): ``(rotations (T, J, 4), translations (T, J, 3),
        scales (T, J, 3))`` local to each joint's parent (§6)."""
        return self.sample_positions(self.positions(times))

    def sample_positions(self, x: np.ndarray):
        """:meth:`sample` at source frame positions ``x (T,)`` already in ``[0, frames - 1]``."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        T, J = len(x), len(self.joints)
        rot = np.broadcast_to(self._rot_const, (T, J, 4)).copy()
        if len(self._rot.n):
            rot[:, self._rot.joints] = sample_tracks(*self._rot_args, x)
        tra = self._vectors(self._tra, self._tra_const, x)
        scl = self._vectors(self._scl, self._scl_const, x) if self._scl is not None else \
            np.broadcast_to(self._scl_const, (T, J, 3)).copy()
        return rot, tra, scl

    @staticmethod
    def _vectors(kd, const, x):
        T = len(x)
        out = np.broadcast_to(const, (T,) + const.shape).copy()
        if kd is not None and len(kd.n):
            g, u, last = kd.locate(x)
            a, b = kd.values[g], kd.values[g + 1]
            v = a + u[..., None] * (b - a)
            out[:, kd.joints] = np.where(last[..., None], b, v)
        return out

    def to_clip(self, fps=None, positions=None) -> Clip:
        """Decode to frames: the poses at ``t_m = m / fps`` (default the source rate) for every
        ``m`` with ``t_m · fps_source <= frames - 1 + 1e-9`` (§6), as a :class:`Clip`."""
        if positions is None:
            out = self.fps if fps is None else float(fps)
            n = int(math.floor((self.frames - 1) / self.fps * out + 1e-9)) + 1
            positions = np.minimum(np.arange(n) / out * self.fps, self.frames - 1.0)
        rot, tra, scl = self.sample_positions(positions)
        rot = _continuous(rot)
        t = self.tracks
        return Clip(skeleton=t.skeleton, fps=self.fps if fps is None else float(fps), rotations=rot,
                    translations=tra, scales=scl if t.scale_const is not None else None,
                    animated_rotation=t.animated_rotation, animated_translation=t.animated_translation,
                    animated_scale=t.animated_scale, name=t.name, source_format="geoanim",
                    extra=dict(t.extra))


def _continuous(q: np.ndarray) -> np.ndarray:
    """Unit quaternions, hemisphere-continuous along the first axis (the library convention)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    if len(q) > 1:
        d = np.sum(q[1:] * q[:-1], axis=-1) < 0
        flip = np.cumsum(d, axis=0) % 2 == 1
        q[1:] = np.where(flip[..., None], -q[1:], q[1:])
    return q


def _is_index(a) -> bool:
    return isinstance(a, (int, np.integer)) and not isinstance(a, bool)


def _entry(entries: list, animation) -> bytes:
    """The bytes of the animation of ``entries`` (``[(name, bytes)]``) named or numbered
    ``animation``; a version-3 container."""
    names = [n for n, _ in entries]
    listed = ", ".join(repr(n) for n in names)
    if animation is None:
        raise GeoanimError(f"the file holds {len(entries)} animations ({listed}): "
                           "choose one by name or index")
    if _is_index(animation):
        if not 0 <= animation < len(entries):
            raise GeoanimError(f"animation {animation}: the file holds {len(entries)} "
                               f"(0 to {len(entries) - 1})")
        k = int(animation)
    elif animation in names:
        k = names.index(animation)
    else:
        raise GeoanimError(f"no animation named {animation!r} (the file has {listed})")
    data = entries[k][1]
    if not v3.is_v3(data):
        raise FormatError(f"animation {k}: geoanim.open reads version-3 containers; decode older "
                          "versions with geoanim.decode")
    return data


def open_animation(source, animation=None) -> Animation:
    """``geoanim.open``: an :class:`Animation` of a version-3 container given as a path or bytes.

    ``animation`` picks one animation of a file of several (the version-2.0 wrapper of
    version-3 entries, ``docs/format-v1.md`` §5): its name or its index; such a file needs it.
    A single container takes ``None`` (or 0).  Raises :class:`~geoanim.errors.FormatError`
    (with the path) for a malformed file and for files of version 1 (decode those with
    :func:`geoanim.decode`), :class:`~geoanim.errors.GeoanimError` for an unknown animation."""
    path = None
    try:
        if isinstance(source, (str, os.PathLike)):
            path = os.fspath(source)
            try:
                with open(path, "rb") as f:
                    data = f.read()
            except OSError as e:
                raise GeoanimError(f"cannot read: {e.strerror or e}") from None
        else:
            data = bytes(source)
        if is_multi(data):
            data = _entry(unpack_multi(data), animation)
        elif animation is not None and not (_is_index(animation) and animation == 0):
            raise GeoanimError("a version-3 container holds one animation (no --animation)")
        if data[:8] == MAGIC and not v3.is_v3(data):
            raise FormatError("geoanim.open reads version-3 containers; decode older versions with "
                              "geoanim.decode")
        return Animation(v3.unpack(data))
    except GeoanimError as e:
        raise e.with_path(path) if path else e
