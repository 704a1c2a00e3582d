"""geoanim: skeletal animation codec with per-bone geodesic interpolation on SO(3).

The public API::

    import geoanim
    clip = geoanim.read("walk.bvh")              # BVH, glTF/GLB or .geoanim -> Clip
    data, report = geoanim.encode(clip)          # Clip -> .geoanim bytes (smooth mode)
    back = geoanim.decode(data)                  # .geoanim bytes -> Clip
    geoanim.write(back, "walk.glb")              # Clip -> BVH, glTF or GLB by extension

Errors of input are :class:`GeoanimError`.  Quaternions are ``(w, x, y, z)``, float64, unit,
hemisphere-continuous along time (``docs/design.md``).  ``decode`` is the function; the decoder
module is ``sys.modules["geoanim.decode"]`` (``from geoanim.decode import decode_bytes``).
"""

__version__ = "0.1.0"

import sys as _sys
import types as _types

from .errors import GeoanimError

__all__ = ["encode", "decode", "open", "read", "write", "Clip", "Skeleton", "GeoanimError", "__version__"]


def __getattr__(name):
    """``Clip`` and ``Skeleton`` on first use: ``import geoanim`` (and the command line's
    start-up) loads no NumPy."""
    if name in ("Clip", "Skeleton"):
        from . import clip
        return getattr(clip, name)
    raise AttributeError(f"module 'geoanim' has no attribute {name!r}")


def encode(clip, **options):
    """Encode ``clip`` into ``.geoanim`` bytes; returns ``(data, report)``.

    ``options`` are those of :func:`geoanim.encoder.encode.encode_clip`: ``step``, ``rate``,
    ``objective``, ``bits``, ``interp`` (``smooth`` default, ``geodesic``), ``max_error``,
    ``error_metric``, ``shell``, ``progress``.  The encoder is imported on the first call."""
    from .encoder.encode import encode_clip
    return encode_clip(clip, **options)


def decode(data: bytes, path=None, **options):
    """Decode ``.geoanim`` bytes into a :class:`Clip` (options of
    :func:`geoanim.decode.decode_bytes`: ``fps``, ``metric``, ``max_samples``, ``force``)."""
    from .decode import decode_bytes
    return decode_bytes(data, path, **options)


def open(source, animation=None):
    """Random access to a version-3 ``.geoanim`` container (a path or bytes): an object with
    ``joints`` (names), ``fps``, ``frames``, ``duration`` and ``sample(times)`` ->
    ``(rotations (T, J, 4), translations (T, J, 3), scales (T, J, 3))``, each joint's local
    transform at each time in seconds (:class:`geoanim.sampler.Animation`).  ``animation`` (a
    name or an index) picks one animation of a file of several."""
    from .sampler import open_animation
    return open_animation(source, animation)


def read(path: str, *, animation=None, fps=None):
    """Read a BVH, glTF/GLB or ``.geoanim`` file (``-`` for stdin) into a :class:`Clip`."""
    from .io.formats import read_clip
    return read_clip(path, animation=animation, fps=fps)


def write(clip, path: str, *, format=None, base=None) -> None:
    """Write ``clip`` to ``path`` (``-`` for stdout) as BVH, glTF or GLB; ``format`` defaults to
    the extension of ``path``; ``base`` a glTF/GLB model to merge the animation into."""
    from .fileio import write_bytes_atomic
    from .io.formats import output_format, write_clip
    write_bytes_atomic(path, write_clip(clip, output_format(path, format), base=base))


class _Package(_types.ModuleType):
    """The package keeps the function :func:`decode` under that name when the submodule
    ``geoanim.decode`` is imported (the import system would bind the module there)."""

    def __setattr__(self, name, value):
        if name == "decode" and isinstance(value, _types.ModuleType):
            return
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package
