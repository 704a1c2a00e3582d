"""BVH (Biovision Hierarchy) reader and writer.

Reading
-------
:func:`read_bvh` turns the bytes of a BVH file into a :class:`~geoanim.clip.Clip`.

* Channels.  ``Zrotation Xrotation Yrotation`` means the local rotation matrix
  ``Rz @ Rx @ Ry`` (intrinsic, :func:`geoanim.quaternion.from_euler` with order
  ``"ZXY"``), angles in degrees.  Any order, any subset of the three rotation
  channels (missing angles are 0).  A joint's *rotation order* is the order of
  its rotation channels followed by the missing axes in ``XYZ`` order (``"ZXY"``
  for ``Zrotation`` alone, ``"XYZ"`` for none).
* Position channels, on any joint, *replace* the OFFSET: the local translation
  is ``(Xposition, Yposition, Zposition)`` with 0 for an absent component.  This
  is what Blender's importer does (pose location = channel values minus the rest
  head, i.e. the joint sits at the channel values in its parent's frame).
  Joints without position channels are translated by their OFFSET.
* ``fps = 1 / Frame Time``.  The MOTION numbers are read as one stream (lines
  may wrap); their count must be a whole number of frames.  A declared
  ``Frames:`` count that differs from the frames present by at most 1 % of the
  declared count is accepted with a warning and ``min(declared, present)``
  frames are used; a larger difference is an error.

Writing
-------
:func:`write_bvh` writes the joints in depth-first order with each joint's
channel layout kept (``skeleton.bvh_channels``), adding channels only where the
clip needs them, or a default layout for clips that did not come from BVH.
See ``docs/bvh.md`` for the full rules.
"""

from __future__ import annotations

import os
import re
from dataclasses import replace

import numpy as np

from ..core import quaternion as qm
from ..clip import Clip, Skeleton
from ..errors import FormatError, GeoanimError, warn

__all__ = ["read_bvh", "write_bvh", "MAX_JOINTS"]

#: Files with more joints are refused (also bounds the hierarchy depth).
MAX_JOINTS = 10_000

_AXES = "XYZ"
_CHANNEL_NAMES = {f"{a}{kind}".lower(): f"{a}{kind}" for a in _AXES for kind in ("position", "rotation")}
_KEYWORDS = {b"root", b"joint", b"offset", b"channels", b"end", b"}", b"{", b"motion"}
_TOKEN = re.compile(rb"[{}]|[^\s{}]+")
_FRAMES = re.compile(rb"\s*frames\s*:?[ \t]*", re.I)
_FRAME_TIME = re.compile(rb"\s*frame\s*time\s*:?[ \t]*", re.I)
_VALUE = re.compile(rb"[^\s]+")

# Tolerances of the writer's "can the layout represent this?" checks.
_ANGLE_TOL_DEG = 1e-7
_RAW_TOL_RAD = 1e-9
_POS_TOL_REL = 1e-7
# Number format: 12 significant digits keep angles (even unwrapped to thousands of
# degrees) within 1e-8 degree and lengths within 1e-11 relative.
_NUM = "%.12g"
_MAX_INDENT = 64
# A file without channels cannot prove its frame count: bound frames x joints.
_MAX_EMPTY_VALUES = 100_000  # was 10**7 = 2.4 GB, 40 s from 75 bytes


# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------


class _Tokens:
    """Lazy tokenizer over the (newline-normalised) file with line numbers."""

    def __init__(self, data: bytes, path):
        self.data = data
        self.path = path
        self.it = _TOKEN.finditer(data)
        self.peeked = None
        self.line_pos = 0  # position up to which newlines were counted
        self.line = 1
        self.prev_end = 0
        self.last_line = 1

    def _line_at(self, pos: int) -> int:
        if pos > self.line_pos:
            self.line += self.data.count(b"\n", self.line_pos, pos)
            self.line_pos = pos
        return self.line

    def peek(self):
        if self.peeked is None:
            m = next(self.it, None)
            if m is None:
                return None
            self.peeked = (m.group(), m.start(), m.end())
        return self.peeked

    def next(self, what: str):
        t = self.peek()
        if t is None:
            raise FormatError(f"unexpected end of file: expected {what}", self.path)
        self.peeked = None
        self.prev_end = t[2]
        self.last_line = self._line_at(t[1])
        return t[0]

    def same_line_next(self) -> bool:
        """Whether the next token is on the same line as the last one."""
        t = self.peek()
        return t is not None and self.data.count(b"\n", self.prev_end, t[1]) == 0

    def error(self, message: str):
        return FormatError(f"{message} (line {self.last_line})", self.path)


def _text(tok: bytes) -> str:
    try:
        return tok.decode("utf-8")
    except UnicodeDecodeError:
        return tok.decode("latin-1")


def _show(tok: bytes) -> str:
    s = _text(tok)
    return repr(s if len(s) <= 40 else s[:40] + "...")


def _float(tokens: _Tokens, what: str) -> float:
    tok = tokens.next(what)
    try:
        v = float(tok)
    except ValueError:
        raise tokens.error(f"{what}: {_show(tok)} is not a number") from None
    if not np.isfinite(v):
        raise tokens.error(f"{what}: {_show(tok)} is not a finite number")
    return v


def _parse_hierarchy(tokens: _Tokens, path):
    """Iterative parse of HIERARCHY ... up to MOTION.

    Returns (names, parents, offsets, channels, end_sites, motion_end_position).
    """
    tok = tokens.next("HIERARCHY")
    if tok.lower() != b"hierarchy":
        raise tokens.error(f"a BVH file starts with HIERARCHY, found {_show(tok)}")
    names, parents, offsets, channels, end_sites = [], [], [], [], []
    seen = {}
    stack = []  # open blocks: joint index, or -2 for an End Site
    have_offset = []
    multiple_end_sites = []
    n_end_sites = 0
    chan_seen = set()
    chan_order = []  # joints in the order of their CHANNELS lines = motion column order

    def open_joint(parent: int, keyword: str):
        if len(names) >= MAX_JOINTS:
            raise tokens.error(f"more than {MAX_JOINTS} joints")
        first = tokens.next(f"a name after {keyword}")
        if first in (b"{", b"}"):
            raise tokens.error(f"{keyword} without a name")
        parts = [first]
        # the name runs to the end of the line or the brace: a word that spells a keyword
        # ("Hips root", "Spine End") is part of it
        while tokens.same_line_next() and tokens.peek()[0] not in (b"{", b"}"):
            parts.append(tokens.next("name"))
            if len(parts) > 64:
                raise tokens.error(f"{keyword} name of more than 64 words")
        name = "_".join(_text(p) for p in parts)
        line = tokens.last_line
        if name in seen:
            raise tokens.error(f"duplicate joint name {name!r} (first on line {seen[name]})")
        seen[name] = line
        brace = tokens.next(f"'{{' after {keyword} {name}")
        if brace != b"{":
            raise tokens.error(f"expected '{{' after {keyword} {name!r}, found {_show(brace)}")
        names.append(name)
        parents.append(parent)
        offsets.append(None)
        channels.append(())
        end_sites.append(None)
        have_offset.append(False)
        stack.append(len(names) - 1)

    while True:
        tok = tokens.next("ROOT or MOTION")
        low = tok.lower()
        if low == b"root":
            open_joint(-1, "ROOT")
        elif low == b"motion":
            raise tokens.error("no ROOT joint before MOTION")
        else:
            raise tokens.error(f"expected ROOT, found {_show(tok)}")
        # body of the root and its descendants
        while stack:
            j = stack[-1]
            tok = tokens.next(f"'}}' closing joint {names[j]!r}" if j >= 0 else "'}' closing End Site")
            low = tok.lower()
            if low == b"}":
                if j >= 0 and offsets[j] is None:
                    raise tokens.error(f"joint {names[j]!r} has no OFFSET")
                stack.pop()
            elif j == -2:  # inside an End Site
                if low == b"offset":
                    v = [_float(tokens, "End Site OFFSET") for _ in range(3)]
                    owner = stack[-2]
                    if end_sites[owner] is None:
                        end_sites[owner] = np.array(v)
                    elif owner not in multiple_end_sites:
                        multiple_end_sites.append(owner)
                else:
                    raise tokens.error(f"unexpected {_show(tok)} inside End Site")
            elif low == b"offset":
                if have_offset[j]:
                    raise tokens.error(f"joint {names[j]!r} has two OFFSETs")
                offsets[j] = [_float(tokens, f"OFFSET of {names[j]!r}") for _ in range(3)]
                have_offset[j] = True
            elif low == b"channels":
                if j in chan_seen:
                    raise tokens.error(f"joint {names[j]!r} has two CHANNELS lines")
                chan_seen.add(j)
                ntok = tokens.next("channel count")
                try:
                    n = int(ntok)
                except ValueError:
                    raise tokens.error(f"CHANNELS count {_show(ntok)} is not an integer") from None
                if not 0 <= n <= 6:
                    raise tokens.error(f"CHANNELS {n}: a joint has 0 to 6 channels")
                chans = []
                for i in range(n):
                    t = tokens.peek()
                    if t is None:
                        raise FormatError(f"unexpected end of file in CHANNELS of {names[j]!r}", path)
                    if t[0].lower().decode("latin-1") not in _CHANNEL_NAMES:
                        if re.fullmatch(rb"[A-Za-z]\w*", t[0]) and \
                                t[0].lower() not in _KEYWORDS and t[0].lower() != b"end":
                            tokens.next("channel")
                            raise tokens.error(f"unknown channel name {_show(t[0])}")
                        raise tokens.error(f"CHANNELS {n} lists only {i} channel names")
                    c = _CHANNEL_NAMES[tokens.next("channel").lower().decode("latin-1")]
                    if c in chans:
                        raise tokens.error(f"channel {c} repeated for joint {names[j]!r}")
                    chans.append(c)
                t = tokens.peek()
                if t is not None and t[0].lower().decode("latin-1") in _CHANNEL_NAMES:
                    tokens.next("channel")
                    raise tokens.error(f"CHANNELS {n} is followed by more channel names")
                channels[j] = tuple(chans)
                chan_order.append(j)
            elif low == b"joint":
                open_joint(j, "JOINT")
            elif low == b"end":
                site = tokens.next("'Site' after End")
                if site.lower() != b"site":
                    raise tokens.error(f"expected 'End Site', found 'End {_text(site)}'")
                while tokens.same_line_next() and tokens.peek()[0] != b"{":
                    tokens.next("End Site name")  # a name after End Site is ignored (as Blender)
                n_end_sites += 1
                if n_end_sites > MAX_JOINTS:
                    raise tokens.error(f"more than {MAX_JOINTS} End Sites")
                brace = tokens.next("'{' after End Site")
                if brace != b"{":
                    raise tokens.error(f"expected '{{' after End Site of {names[j]!r}, found {_show(brace)}")
                stack.append(-2)
            elif low == b"motion":
                raise tokens.error(f"joint {names[j]!r} is not closed before MOTION (unbalanced braces)")
            elif low == b"{":
                raise tokens.error(f"unexpected '{{' in joint {names[j]!r}")
            elif low == b"root":
                raise tokens.error(f"ROOT inside joint {names[j]!r} (unbalanced braces)")
            else:
                raise tokens.error(f"unexpected {_show(tok)} in joint {names[j]!r}")
        # after a root: another ROOT or MOTION
        t = tokens.peek()
        if t is None:
            raise FormatError("missing MOTION section", path)
        if t[0].lower() == b"motion":
            tokens.next("MOTION")
            break
        if t[0] == b"}":
            tokens.next("}")
            raise tokens.error("'}' without a matching '{' (unbalanced braces)")
        if t[0].lower() != b"root":
            tokens.next("MOTION")
            raise tokens.error(f"expected MOTION after the hierarchy, found {_show(t[0])}")
    for owner in multiple_end_sites:
        warn(f"joint {names[owner]!r} has several End Sites; keeping the first", path)
    return names, parents, offsets, channels, chan_order, end_sites, tokens.prev_end, tokens.last_line


def _header_value(regex, data: bytes, pos: int, what: str, line: int, path):
    m = regex.match(data, pos)
    if not m:
        found = _VALUE.search(data, pos, pos + 200)
        if found:
            line += data.count(b"\n", pos, found.start())
            raise FormatError(f"missing '{what}' after MOTION: found {_show(found.group())}"
                              f" (line {line})", path)
        raise FormatError(f"missing '{what}' after MOTION (end of file)", path)
    v = _VALUE.match(data, m.end())
    line += data.count(b"\n", pos, m.end())
    if not v or data.count(b"\n", m.end(), v.start()):
        raise FormatError(f"'{what}' has no value (line {line})", path)
    return v.group(), v.end(), line


_NUMBER = rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf(?:inity)?)"
_BAD_TOKEN = re.compile(rb"(?<!\S)(?!(?:" + _NUMBER + rb")(?!\S))\S+", re.I)


def _motion_error(data: bytes, start: int, line0: int, path):
    """Locate the first token of the MOTION data that is not a number (error path;
    one regex scan, linear in the size)."""
    m = _BAD_TOKEN.search(data, start)
    if m is None:
        raise FormatError("MOTION data could not be read as numbers", path)
    line = line0 + data.count(b"\n", start, m.start())
    raise FormatError(f"MOTION data: {_show(m.group())} is not a number (line {line})", path)


def _from_euler(order: str, deg: np.ndarray) -> np.ndarray:
    """``quaternion.from_euler(order, deg)`` (intrinsic: ``R = R_a1 R_a2 R_a3``) as
    the product of the three axis quaternions; vectorised NumPy, several times
    faster than scipy on long clips.  deg (..., 3) -> (..., 4)."""
    half = np.radians(np.asarray(deg, dtype=np.float64)) * 0.5
    c, s = np.cos(half), np.sin(half)
    q = None
    for i, axis in enumerate(order):
        qa = np.zeros(half.shape[:-1] + (4,))
        qa[..., 0] = c[..., i]
        qa[..., 1 + _AXES.index(axis)] = s[..., i]
        q = qa if q is None else qm.mul(q, qa)
    return q


def read_bvh(data: bytes, path: str = "") -> Clip:
    """Read a BVH file.

    Parameters
    ----------
    data : bytes
        The file's contents (any line endings; UTF-8 or Latin-1 joint names).
    path : str
        Used in messages and for the clip's name (the file stem).

    Returns
    -------
    Clip
        ``rotations (F, J, 4)``, ``translations (F, J, 3)``, ``fps = 1 / Frame Time``,
        ``skeleton.bvh_channels`` (per joint, channel names in file order),
        ``skeleton.end_sites``, ``extra["bvh_euler_deg"] (F, J, 3)`` (the rotation
        channels' values in each joint's rotation order, 0 for absent channels) and
        ``extra["bvh_rotation_orders"]`` (per joint, e.g. ``"ZXY"``).

    Raises
    ------
    FormatError
        For any malformed file, with a one-line message.
    """
    where = path or None
    if isinstance(data, str):
        data = data.encode("utf-8")
    data = bytes(data)
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    if not data.strip():
        raise FormatError("empty file", where)
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    tokens = _Tokens(data, where)
    names, parents, offsets, chans, chan_order, end_sites, pos, line = _parse_hierarchy(tokens, where)

    ftok, pos, line = _header_value(_FRAMES, data, pos, "Frames:", line, where)
    try:
        declared = int(ftok)
    except ValueError:
        raise FormatError(f"Frames: {_show(ftok)} is not a whole number (line {line})", where) from None
    if declared < 0:
        raise FormatError(f"Frames: {declared} is negative (line {line})", where)
    ttok, pos, line = _header_value(_FRAME_TIME, data, pos, "Frame Time:", line, where)
    try:
        frame_time = float(ttok)
    except ValueError:
        raise FormatError(f"Frame Time: {_show(ttok)} is not a number (line {line})", where) from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise FormatError(f"Frame Time: {_text(ttok)} is not a positive number (line {line})", where)
    fps = 1.0 / frame_time
    if not np.isfinite(fps):
        raise FormatError(f"Frame Time: {_text(ttok)} is too small (line {line})", where)

    # --- the number stream -------------------------------------------------
    body = data[pos:]
    if body and not body.isspace():  # no copy, unlike strip()
        try:
            values = np.fromstring(body, dtype=np.float64, sep=" ")
        except ValueError:
            _motion_error(data, pos, line, where)
    else:
        values = np.zeros(0)
    del body
    J = len(names)
    C = sum(len(c) for c in chans)
    N = values.size
    if C == 0:
        if N:
            raise FormatError(f"MOTION data has {N} numbers but the hierarchy has no channels", where)
        if declared * max(J, 1) > _MAX_EMPTY_VALUES:
            raise FormatError(f"Frames: {declared} for a hierarchy without channels is too many"
                              f" (at most {_MAX_EMPTY_VALUES // max(J, 1)})", where)
        present = declared
    else:
        if N % C:
            raise FormatError(
                f"MOTION data has {N} numbers, not a whole number of frames of {C} channels"
                f" (Frames: {declared} needs {declared * C})", where)
        present = N // C
    if present != declared:
        if abs(present - declared) <= declared // 100:
            use = min(present, declared)
            warn(f"Frames: {declared} but the MOTION data holds {present} frames; using {use}", where)
        else:
            raise FormatError(
                f"Frames: {declared} but the MOTION data holds {present} frames"
                f" ({N} numbers for {C} channels)", where)
    F = min(present, declared)
    motion = values[:F * C].reshape(F, C) if C else np.zeros((F, 0))
    if not np.all(np.isfinite(motion)):
        bad = np.argwhere(~np.isfinite(motion))[0]
        raise FormatError(f"MOTION data: frame {bad[0]} channel {bad[1]} is not a finite number", where)

    # --- channels -> transforms -------------------------------------------
    offsets = np.array(offsets, dtype=np.float64).reshape(J, 3)
    euler = np.zeros((F, J, 3))
    translations = np.broadcast_to(offsets, (F, J, 3)).copy()
    orders = []
    anim_r = np.zeros(J, dtype=bool)
    anim_t = np.zeros(J, dtype=bool)
    for j, cs in enumerate(chans):
        rot_axes = [c[0] for c in cs if c.endswith("rotation")]
        orders.append("".join(rot_axes) + "".join(a for a in _AXES if a not in rot_axes))
        if any(c.endswith("position") for c in cs):
            anim_t[j] = True
            translations[:, j, :] = 0.0
        anim_r[j] = bool(rot_axes)
    col = 0
    for j in chan_order:  # the data columns follow the order of the CHANNELS lines
        order = orders[j]
        for c in chans[j]:
            a = _AXES.index(c[0])
            if c.endswith("position"):
                translations[:, j, a] = motion[:, col]
            else:
                euler[:, j, order.index(c[0])] = motion[:, col]
            col += 1
    rotations = np.empty((F, J, 4))
    for order in sorted(set(orders)):
        idx = [j for j in range(J) if orders[j] == order]
        # in pieces of frames, so that the temporaries
        # of the conversion stay small (same values element by element)
        step = max(1, (1 << 16) // max(len(idx), 1))
        for f0 in range(0, F, step):
            rotations[f0:f0 + step, idx, :] = _from_euler(order, euler[f0:f0 + step, idx, :])

    name = os.path.splitext(os.path.basename(path))[0] if path and path != "-" else ""
    try:
        skeleton = Skeleton(names=names, parents=np.array(parents, dtype=np.int64), offsets=offsets,
                            bvh_channels=list(chans), end_sites=end_sites)
        return Clip(skeleton=skeleton, fps=fps, rotations=rotations, translations=translations,
                    animated_rotation=anim_r, animated_translation=anim_t, name=name,
                    source_format="bvh",
                    extra={"bvh_euler_deg": euler, "bvh_rotation_orders": orders})
    except GeoanimError as e:      # e.g. values out of range (clip.MAX_COORDINATE)
        raise FormatError(e.message, where) from None


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------


def _bvh_names(names) -> list:
    """Joint names usable in a BVH file: whitespace and braces become '_', unique."""
    out, used = [], set()
    for j, n in enumerate(names):
        s = re.sub(r"[\s{}]+", "_", str(n)) or f"joint{j}"
        base, k = s, 2
        while s in used:
            s = f"{base}_{k}"
            k += 1
        used.add(s)
        out.append(s)
    return out


def _default_channels(clip: Clip, j: int, needs_position: bool) -> tuple:
    rot = ("Zrotation", "Yrotation", "Xrotation")
    if clip.skeleton.parents[j] < 0 or needs_position:
        return ("Xposition", "Yposition", "Zposition") + rot
    return rot


def _order_of(chans) -> str:
    rot_axes = [c[0] for c in chans if c.endswith("rotation")]
    return "".join(rot_axes) + "".join(a for a in _AXES if a not in rot_axes)


def _euler_by_order(q: np.ndarray, orders: list) -> np.ndarray:
    """Euler angles (F, J, 3) of q (F, J, 4), each joint in its order, unwrapped in time."""
    F, J = q.shape[:2]
    e = np.zeros((F, J, 3))
    for order in sorted(set(orders)):
        idx = [j for j in range(J) if orders[j] == order]
        e[:, idx, :] = qm.to_euler(order, q[:, idx, :])
    if F > 1:
        e = np.unwrap(e, period=360.0, axis=0)
    return e


def _bake_root_parent(clip: Clip) -> Clip:
    """``clip`` with the static transform above its roots (glTF,
    ``clip.extra["gltf_root_parent"]``, ``x -> L x + t``) baked in, since BVH has
    no node above ``ROOT``.  With ``L = s R`` (``s > 0``, ``R`` a rotation; within
    1e-6 relative): every offset, End Site and translation is multiplied by
    ``s``, then the roots' offsets and translations become ``t + s R x`` and their
    rotations (and rest rotations) ``R q``, so world positions are exactly the
    glTF ones.  Otherwise (non-uniform scale, shear, mirror) the nearest
    similarity is baked (``R`` the rotation nearest ``L``, ``s = |det L|^(1/3)``)
    and the rest is dropped with a warning."""
    from .gltf import nearest_similarity, root_parent
    m, name = root_parent(clip)
    if m is None:
        return clip
    lin, t = m[:3, :3], m[:3, 3]
    R, s, dev = nearest_similarity(lin)
    if np.linalg.det(lin) <= 0 or dev > 1e-6:
        warn(f"the static transform above the root{f' ({name!r})' if name else ''} is not a "
             f"similarity (non-uniform scale, shear or mirror; |L - sR| / s = {dev:.3g}): BVH gets its "
             f"translation, nearest rotation and mean scale {s:.6g}, the rest is dropped")
    sk = clip.skeleton
    roots = sk.parents < 0
    qr = qm.from_matrix(R)
    off = sk.offsets * s
    off[roots] = t + off[roots] @ R.T
    tr = clip.translations * s
    tr[:, roots] = t + tr[:, roots] @ R.T
    rot = clip.rotations.copy()
    rot[:, roots] = qm.mul(qr, rot[:, roots])
    rest = sk.rest_rotations.copy()
    rest[roots] = qm.mul(qr, rest[roots])
    ends = [None if e is None else np.asarray(e, dtype=np.float64) * s for e in sk.end_sites]
    extra = {k: v for k, v in clip.extra.items() if k != "gltf_root_parent"}
    return clip.copy_with(skeleton=replace(sk, offsets=off, rest_rotations=rest, end_sites=ends),
                          rotations=rot, translations=tr, extra=extra)


def write_bvh(clip: Clip) -> bytes:
    """Serialise ``clip`` as BVH text (UTF-8, ``\\n`` line endings, deterministic).

    The layout of ``clip.skeleton.bvh_channels`` is kept per joint; channels are
    added when the clip needs them (a rotation about an axis the joint has no
    channel for, a translation a joint without position channels cannot show).
    Clips without ``bvh_channels`` get ``Xposition Yposition Zposition Zrotation
    Yrotation Xrotation`` on roots and ``Zrotation Yrotation Xrotation`` elsewhere,
    with position channels also on joints with an animated translation.
    Joints are written depth-first (children in index order).  Scales are not
    representable and are dropped with a warning.  A static transform above the
    roots (``clip.extra["gltf_root_parent"]``, from glTF) is baked into the
    roots, see :func:`_bake_root_parent`.
    """
    if clip.skeleton.joints == 0:
        raise GeoanimError("cannot write a BVH file without joints")
    clip = _bake_root_parent(clip)
    sk = clip.skeleton
    J, F = sk.joints, clip.frames
    if J == 0:
        raise GeoanimError("cannot write a BVH file without joints")
    q = clip.rotations
    T = clip.translations
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(T)) and np.all(np.isfinite(sk.offsets))):
        raise GeoanimError("cannot write a BVH file: the clip has non-finite values")
    height = sk.height()
    pos_tol = _POS_TOL_REL * height
    if clip.scales is not None and not np.allclose(clip.scales, 1.0, rtol=0, atol=1e-9):
        warn("BVH cannot store scale; scales are dropped")

    # --- channel layout per joint -----------------------------------------
    dev_offset = np.max(np.abs(T - sk.offsets[None]), axis=0) if F else np.zeros((J, 3))  # (J, 3)
    absval = np.max(np.abs(T), axis=0) if F else np.zeros((J, 3))
    layout = []
    for j in range(J):
        if sk.bvh_channels is not None and sk.bvh_channels[j] is not None:
            cs = list(sk.bvh_channels[j])
            pos_axes = [c[0] for c in cs if c.endswith("position")]
            if not pos_axes:
                if np.any(dev_offset[j] > pos_tol):
                    cs = ["Xposition", "Yposition", "Zposition"] + cs
            else:
                missing = [a for a in _AXES if a not in pos_axes]
                need = [a for a in missing if absval[j, _AXES.index(a)] > pos_tol]
                if need:
                    last = max(i for i, c in enumerate(cs) if c.endswith("position"))
                    cs[last + 1:last + 1] = [f"{a}position" for a in need]
            layout.append(cs)
        else:
            needs_pos = bool(clip.animated_translation[j]) or bool(np.any(dev_offset[j] > pos_tol))
            layout.append(list(_default_channels(clip, j, needs_pos)))

    # --- Euler angles ---------------------------------------------------------
    orders = [_order_of(cs) for cs in layout]
    raw = clip.extra.get("bvh_euler_deg") if isinstance(clip.extra, dict) else None
    raw_orders = clip.extra.get("bvh_rotation_orders") if isinstance(clip.extra, dict) else None
    raw_ok = np.zeros(J, dtype=bool)
    if (raw is not None and raw_orders is not None and np.shape(raw) == (F, J, 3)
            and len(raw_orders) == J and F > 0):
        raw = np.asarray(raw, dtype=np.float64)
        for order in sorted(set(orders)):
            idx = [j for j in range(J) if orders[j] == order and raw_orders[j] == order]
            if idx:
                qr = qm.from_euler(order, raw[:, idx, :])
                err = np.max(qm.angle(qr, q[:, idx, :]), axis=0)
                raw_ok[idx] = err <= _RAW_TOL_RAD
    euler = np.zeros((F, J, 3))
    if raw_ok.any():
        euler[:, raw_ok] = raw[:, raw_ok]
    if F and not raw_ok.all():
        todo = [j for j in range(J) if not raw_ok[j]]
        euler[:, todo] = _euler_by_order(q[:, todo], [orders[j] for j in todo])
    # add rotation channels the clip needs
    for j in range(J):
        cs = layout[j]
        rot_axes = [c[0] for c in cs if c.endswith("rotation")]
        if len(rot_axes) == 3:
            continue
        k = len(rot_axes)
        if F and np.any(np.abs(euler[:, j, k:]) > _ANGLE_TOL_DEG):
            cs.extend(f"{a}rotation" for a in orders[j][k:])

    # --- hierarchy --------------------------------------------------------------
    names = _bvh_names(sk.names)
    children = [[] for _ in range(J)]
    roots = []
    for j in range(J):
        p = int(sk.parents[j])
        (children[p] if p >= 0 else roots).append(j)
    out = ["HIERARCHY"]
    dfs = []  # joints in file order
    fmt3 = " ".join([_NUM] * 3)
    # explicit stack: ("open", j, depth) or ("close", j, depth)
    stack = [("open", r, 0) for r in reversed(roots)]
    while stack:
        kind, j, d = stack.pop()
        ind = "\t" * min(d, _MAX_INDENT)
        ind1 = "\t" * min(d + 1, _MAX_INDENT)
        if kind == "close":
            if not children[j]:
                e = sk.end_sites[j] if sk.end_sites is not None else None
                if e is None:
                    e = _default_end_site(sk, j)
                ind2 = "\t" * min(d + 2, _MAX_INDENT)
                out += [f"{ind1}End Site", f"{ind1}{{", f"{ind2}OFFSET " + fmt3 % tuple(map(float, e)),
                        f"{ind1}}}"]
            elif sk.end_sites is not None and sk.end_sites[j] is not None:
                # a joint with children and an End Site (allowed by most readers)
                e = sk.end_sites[j]
                ind2 = "\t" * min(d + 2, _MAX_INDENT)
                out += [f"{ind1}End Site", f"{ind1}{{", f"{ind2}OFFSET " + fmt3 % tuple(map(float, e)),
                        f"{ind1}}}"]
            out.append(f"{ind}}}")
            continue
        dfs.append(j)
        out.append(f"{ind}{'ROOT' if sk.parents[j] < 0 else 'JOINT'} {names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind1}OFFSET " + fmt3 % tuple(map(float, sk.offsets[j])))
        if layout[j]:
            out.append(f"{ind1}CHANNELS {len(layout[j])} " + " ".join(layout[j]))
        stack.append(("close", j, d))
        for c in reversed(children[j]):
            stack.append(("open", c, d + 1))

    # --- motion -------------------------------------------------------------------
    cols = []
    for j in dfs:
        order = orders[j]
        for c in layout[j]:
            if c.endswith("position"):
                cols.append(T[:, j, _AXES.index(c[0])])
            else:
                cols.append(euler[:, j, order.index(c[0])])
    out.append("MOTION")
    out.append(f"Frames: {F}")
    out.append("Frame Time: " + _frame_time_text(clip.fps))
    if cols and F:
        M = np.stack(cols, axis=1)
        M = np.where(M == 0, 0.0, M)  # no "-0"
        line = " ".join([_NUM] * M.shape[1])
        out.extend(line % tuple(r) for r in M.tolist())
    elif F:
        out.extend("" for _ in range(F))
    return ("\n".join(out) + "\n").encode("utf-8")


def _frame_time_text(fps: float) -> str:
    """The shortest decimal Frame Time that reads back as exactly ``fps``
    (``1 / float(text) == fps``), else the shortest repr of ``1 / fps``."""
    ft = 1.0 / float(fps)
    for digits in range(4, 18):
        s = "%.*g" % (digits, ft)
        if 1.0 / float(s) == fps:
            return s
    return repr(ft)


def _default_end_site(sk: Skeleton, j: int) -> np.ndarray:
    """End Site for a leaf without one: the incoming bone continued by a quarter
    of its length, in the joint's rest frame ((0, 0, 0) for a zero-length bone)."""
    off = np.asarray(sk.offsets[j], dtype=np.float64)
    if sk.parents[j] < 0 or not np.any(off):
        return np.zeros(3)
    return 0.25 * qm.rotate(qm.conj(sk.rest_rotations[j]), off)
