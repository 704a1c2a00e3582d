"""The in-memory clip: one skeleton, a uniform frame grid, local joint transforms.

Every reader (BVH, glTF, .geoanim) produces a :class:`Clip` and every writer
consumes one.  Arrays are float64.  Rotations are unit quaternions
``(w, x, y, z)`` (see :mod:`geoanim.quaternion`), hemisphere-continuous along
time.  A joint's local transform at frame ``f`` maps points of the joint's frame
into its parent's frame as ``x -> t + R (s * x)`` with ``t = translations[f, j]``,
``R = rotations[f, j]`` and ``s = scales[f, j]`` (``scales`` is ``None`` when
every scale is 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .errors import GeoanimError
from .core import quaternion as qm

__all__ = ["Skeleton", "Clip"]


MAX_COORDINATE = 1e12
"""Largest accepted magnitude of an offset, translation or scale component: far
beyond any real scene in any unit, and small enough that forward kinematics and
squared distances over a whole skeleton stay finite in float64."""


def _check_range(what: str, a: np.ndarray) -> None:
    """Refuse finite values beyond MAX_COORDINATE and infinities (NaN is left to the
    readers and writers, which report it in their own terms)."""
    big = np.abs(a) > MAX_COORDINATE
    if big.any():
        bad = a[big].flat[0]
        raise GeoanimError(f"{what}: value {bad:.6g} is out of range (|v| <= {MAX_COORDINATE:g})")


@dataclass
class Skeleton:
    """Joint hierarchy and rest pose.

    names:           joint names, unique.
    parents:         (J,) int, parent index or -1 for a root; ``parents[j] < j``.
    offsets:         (J, 3) rest local translation.
    rest_rotations:  (J, 4) rest local rotation (identity for BVH).
    rest_scales:     (J, 3) rest local scale (ones for BVH).
    bvh_channels:    per joint, the BVH channel names in file order (e.g.
                     ``("Xposition", "Yposition", "Zposition", "Zrotation",
                     "Xrotation", "Yrotation")``), or ``None`` for a clip that did
                     not come from BVH.  Writers keep this layout.
    end_sites:       per joint, the End Site offset ``(3,)`` or ``None``.
    gltf_nodes:      per joint, the glTF node index it came from, or ``None``.
    """

    names: list
    parents: np.ndarray
    offsets: np.ndarray
    rest_rotations: np.ndarray = None
    rest_scales: np.ndarray = None
    bvh_channels: list | None = None
    end_sites: list | None = None
    gltf_nodes: list | None = None

    def __post_init__(self):
        J = len(self.names)
        self.parents = np.asarray(self.parents, dtype=np.int64).reshape(J)
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(J, 3)
        if self.rest_rotations is None:
            self.rest_rotations = qm.identity((J,)) if J else np.zeros((0, 4))
        self.rest_rotations = np.asarray(self.rest_rotations, dtype=np.float64).reshape(J, 4)
        if self.rest_scales is None:
            self.rest_scales = np.ones((J, 3))
        self.rest_scales = np.asarray(self.rest_scales, dtype=np.float64).reshape(J, 3)
        if self.end_sites is None:
            self.end_sites = [None] * J
        for j, p in enumerate(self.parents):
            if not (-1 <= p < j):
                raise GeoanimError(f"joint {self.names[j]!r}: parent index {p} is not before it")
        if len(set(self.names)) != J:
            raise GeoanimError("duplicate joint names")
        _check_range("joint offsets", self.offsets)
        _check_range("rest scales", self.rest_scales)
        for j, e in enumerate(self.end_sites):
            if e is not None:
                _check_range(f"joint {self.names[j]!r}: End Site offset", np.asarray(e, dtype=np.float64))

    @property
    def joints(self) -> int:
        return len(self.names)

    def children(self, j: int) -> list:
        return [int(c) for c in np.nonzero(self.parents == j)[0]]

    def rest_positions(self, include_end_sites: bool = True) -> np.ndarray:
        """World positions of the joints (and End Sites) in the rest pose."""
        from .core.kinematics import forward
        pos, rot, _ = forward(self.parents, self.rest_rotations[None], self.offsets[None],
                              self.rest_scales[None])
        pts = [pos[0]]
        if include_end_sites:
            for j, e in enumerate(self.end_sites):
                if e is not None:
                    pts.append((pos[0, j] + qm.rotate(rot[0, j], np.asarray(e) * self.rest_scales[j]))[None])
        return np.concatenate(pts, axis=0)

    def height(self) -> float:
        """The skeleton's size: the largest extent of the rest-pose bounding box
        of joints and End Sites (1.0 for a single point).  Errors relative to the
        skeleton are divided by this, so they do not depend on the file's units
        or its up axis.  Kept with the rest pose it was computed from (recomputed when
        that changes)."""
        def of(a):
            a = np.asarray(a)
            return a.dtype.str, a.shape, a.tobytes()
        key = (of(self.parents), of(self.offsets), of(self.rest_rotations), of(self.rest_scales),
               tuple(None if e is None else of(e) for e in self.end_sites))
        memo = self.__dict__.get("_height")
        if memo is not None and memo[0] == key:     # the same rest pose: the same value
            return memo[1]
        p = self.rest_positions()
        h = float(np.max(p.max(axis=0) - p.min(axis=0))) if len(p) else 0.0
        h = h if h > 0 else 1.0
        self.__dict__["_height"] = (key, h)
        return h

    def subset(self, keep) -> "Skeleton":
        """Skeleton restricted to joints ``keep`` (sorted indices; parents re-mapped
        to the nearest kept ancestor)."""
        keep = [int(k) for k in keep]
        index = {k: i for i, k in enumerate(keep)}
        parents = []
        for k in keep:
            p = int(self.parents[k])
            while p >= 0 and p not in index:
                p = int(self.parents[p])
            parents.append(index.get(p, -1))
        pick = lambda seq: None if seq is None else [seq[k] for k in keep]
        return Skeleton(
            names=[self.names[k] for k in keep], parents=np.array(parents),
            offsets=self.offsets[keep], rest_rotations=self.rest_rotations[keep],
            rest_scales=self.rest_scales[keep], bvh_channels=pick(self.bvh_channels),
            end_sites=pick(self.end_sites), gltf_nodes=pick(self.gltf_nodes))


@dataclass
class Clip:
    """An animation on a uniform frame grid ``t_f = f / fps``.

    rotations:    (F, J, 4) local rotations, unit, hemisphere-continuous in time.
    translations: (F, J, 3) local translations (the rest offset where a joint
                  has no translation track).
    scales:       (F, J, 3) local scales, or ``None`` when all are 1.
    animated_*:   (J,) bool, which joints carry a rotation / translation / scale
                  track in the source (BVH channels, glTF animation channels).
    name:         the source animation's name ("" when it has none).
    source_format: ``"bvh"``, ``"gltf"`` or ``"geoanim"``.
    extra:        format-specific data a writer may use to reproduce the source.
    """

    skeleton: Skeleton
    fps: float
    rotations: np.ndarray
    translations: np.ndarray
    scales: np.ndarray | None = None
    animated_rotation: np.ndarray | None = None
    animated_translation: np.ndarray | None = None
    animated_scale: np.ndarray | None = None
    name: str = ""
    source_format: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        J = self.skeleton.joints
        self.rotations = np.asarray(self.rotations, dtype=np.float64)
        self.translations = np.asarray(self.translations, dtype=np.float64)
        F = self.rotations.shape[0]
        if self.rotations.shape != (F, J, 4):
            raise GeoanimError(f"rotations have shape {self.rotations.shape}, expected ({F}, {J}, 4)")
        if self.translations.shape != (F, J, 3):
            raise GeoanimError(f"translations have shape {self.translations.shape}, expected ({F}, {J}, 3)")
        if self.scales is not None:
            self.scales = np.asarray(self.scales, dtype=np.float64)
            if self.scales.shape != (F, J, 3):
                raise GeoanimError(f"scales have shape {self.scales.shape}, expected ({F}, {J}, 3)")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise GeoanimError(f"frame rate {self.fps!r} is not a positive number")
        _check_range("translations", self.translations)
        if self.scales is not None:
            _check_range("scales", self.scales)
        for attr in ("animated_rotation", "animated_translation", "animated_scale"):
            v = getattr(self, attr)
            if v is None:
                v = np.zeros(J, dtype=bool)
                if attr == "animated_rotation":
                    v[:] = True
            setattr(self, attr, np.asarray(v, dtype=bool).reshape(J))
        self.rotations = qm.normalize_continuous(self.rotations)     # one copy (memory)

    @property
    def frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def joints(self) -> int:
        return self.skeleton.joints

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame, ``(frames - 1) / fps``."""
        return (self.frames - 1) / self.fps

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.frames) / self.fps

    def scales_or_ones(self) -> np.ndarray:
        return self.scales if self.scales is not None else np.ones(self.translations.shape)

    def world(self):
        """World positions (F, J, 3), rotations (F, J, 4) and scales by forward kinematics."""
        from .core.kinematics import forward
        return forward(self.skeleton.parents, self.rotations, self.translations, self.scales)

    def window(self, start: int, stop: int) -> "Clip":
        """Frames ``[start, stop)`` as a new clip (same skeleton and rate).

        Per-frame arrays in ``extra`` (NumPy arrays whose first axis is the frame
        axis, e.g. ``bvh_euler_deg``) are sliced with the tracks; other entries are
        kept as they are."""
        sl = slice(int(start), int(stop))
        extra = {k: (v[sl] if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == self.frames else v)
                 for k, v in (self.extra or {}).items()}
        return replace(self, rotations=self.rotations[sl], translations=self.translations[sl],
                       scales=None if self.scales is None else self.scales[sl], extra=extra)

    def copy_with(self, **changes) -> "Clip":
        return replace(self, **changes)
