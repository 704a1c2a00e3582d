"""What a ``.geoanim`` container holds (:class:`Contents`), its codes and its limits
(``docs/format-v1.md``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..clip import Skeleton
from .quantize import RATE_QUANTUM


MAGIC = b"GEOANIM\x00"


VERSION = (1, 0)


VERSION_KEY_MASK = (1, 1)
"""Version written when the file has a section that 1.1 added: the per-bone key mask
(KMSK) or the smooth mode's key-velocity rules (VRUL)."""


VERSION_RATES = (1, 2)
"""Version written when the file has the smooth mode's fitted key-velocity corrections
(VRAT, rule 2 in VRUL)."""


HEADER_SIZE = 32


TRAILER_SIZE = 4


COMPRESSION = {0: "none", 1: "zlib", 2: "xz"}


INTERP_CODES = {"geodesic": 0, "smooth": 1}
"""Container byte of each interpolation mode (0 = piecewise geodesic)."""


OBJECTIVE_CODES = {"rot": 0, "pos": 1, "hybrid": 2}


SOURCE_CODES = {"": 0, "bvh": 1, "gltf": 2, "glb": 3, "geoanim": 4}


ROT_BITS = tuple(range(8, 17)) + (32,)


MAX_JOINTS = 1 << 16


MAX_FRAMES = 1 << 28


MAX_RAW = 1 << 30          # largest decompressed payload accepted (1 GiB)


FLAG_REQUIRED = 1


METRIC_RANGE = (1e-6, 1e6)
"""Accepted range of a stored (or overriding) beta and gamma."""


@dataclass
class Contents:
    """Everything a container holds (decoded values).

    fps:          source frame rate (> 0).
    frames:       source frame count F (>= 1).
    key_frames:   (K,) int64 source frame index of each key, strictly
                  increasing, ``key_frames[0] == 0`` and ``key_frames[-1] == F - 1``.
    skeleton:     :class:`~geoanim.clip.Skeleton` (names, parents, rest pose,
                  BVH channels, End Sites, glTF node indices).
    animated_rotation / animated_translation / animated_scale: (J,) bool.
    beta, gamma:  (J,) float64 metric ratios (> 0); side: (J,) int8 0 left, 1 right.
    rotations:    (K, J, 4) key rotations.  ``rot_const[j]``: joint j's track
                  is constant, stored once (``rotations[:, j]`` all equal).
    translations: (K, J, 3) key translations; ``trans_const`` likewise.
    scales:       (K, J, 3) key scales or ``None``; ``scale_const`` likewise.
    bits:         rotation bits per stored component (8..16, or 32).
    interp:       interpolation mode name (key of :data:`INTERP_CODES`).
    objective:    the fit objective (``rot``, ``pos``, ``hybrid``), informational.
    name:         source animation name.
    source_format: ``bvh``, ``gltf``, ``glb`` or ``""``.
    extra:        JSON-serialisable writer hints (``Clip.extra``).
    filter:       1 = delta-code keyed integer streams along keys, 0 = none,
                  -1 = auto (the smaller file; the default).
    compression:  ``"auto"`` (smallest of none/zlib/xz), ``"none"``, ``"zlib"``, ``"xz"``.
    """

    fps: float
    frames: int
    key_frames: np.ndarray
    skeleton: Skeleton
    animated_rotation: np.ndarray
    animated_translation: np.ndarray
    animated_scale: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray
    side: np.ndarray
    rotations: np.ndarray
    rot_const: np.ndarray
    translations: np.ndarray
    trans_const: np.ndarray
    scales: np.ndarray | None = None
    scale_const: np.ndarray | None = None
    bits: int = 16
    interp: str = "geodesic"
    objective: str = "hybrid"
    name: str = ""
    source_format: str = ""
    extra: dict = field(default_factory=dict)
    filter: int = -1
    compression: str = "auto"
    version: tuple = VERSION
    stored_compression: str = ""   # set by unpack / pack: the method actually used
    # (J,) key-velocity scales of the smooth mode (multiples of 1/8 in
    # [0, 31.875]; section VSCL, written only when some scale is not 1), or None = all 1.
    vscale: np.ndarray | None = None
    # (J,) key-velocity rules of the smooth mode (0 spline, 1 bessel; section
    # VRUL, written only when some rule is not 0), or None = all 0.
    vrule: np.ndarray | None = None
    # (K, J, 3) int64 stored rate offsets of the smooth mode's rule-2 joints (units of
    # vrate_quantum rad; section VRAT, version 1.2, written only when some rule is 2; the
    # entries of the other joints are ignored and read as 0), or None.
    vrate: np.ndarray | None = None
    vrate_quantum: float = RATE_QUANTUM
    # (K, J, 3) int64 stored slope offsets of the smooth mode's translation tracks
    # (units of trate_quantum, file units; section TRAT, version 1.2; entries of constant
    # tracks ignored and read as 0), or None = no TRAT: translations are interpolated linearly.
    trate: np.ndarray | None = None
    trate_quantum: float = 1.0
    # (K, J) bool per-bone key mask over KEYS (True: joint j has a rotation key at
    # KEYS[k]; section KMSK, version 1.1, written only when some keyed joint drops a key;
    # piecewise geodesic mode only), or None = every joint has every key.  After unpack the
    # masked rotation entries are NaN: codec.decode_contents fills them (fill_masked_keys).
    key_mask: np.ndarray | None = None

    @property
    def joints(self) -> int:
        return self.skeleton.joints

    @property
    def keyframes(self) -> int:
        return int(len(self.key_frames))
