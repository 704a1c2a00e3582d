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

from .clip import Clip, Skeleton
from .decode import decode_bytes as decode
from .errors import GeoanimError

__all__ = ["encode", "decode", "read", "write", "Clip", "Skeleton", "GeoanimError", "__version__"]


def encode(clip: Clip, **options):
    """Encode ``clip`` into ``.geoanim`` bytes; returns ``(data, report)``.

    ``options`` are those of :func:`geoanim.encoder.encode.encode_clip`: ``step``, ``rate``,
    ``objective``, ``bits``, ``interp`` (``smooth`` default, ``geodesic``), ``max_error``,
    ``error_metric``, ``shell``, ``progress``.  The encoder is imported on the first call."""
    from .encoder.encode import encode_clip
    return encode_clip(clip, **options)


def read(path: str, *, animation=None, fps=None) -> Clip:
    """Read a BVH, glTF/GLB or ``.geoanim`` file (``-`` for stdin) into a :class:`Clip`."""
    from .io.formats import read_clip
    return read_clip(path, animation=animation, fps=fps)


def write(clip: Clip, path: str, *, format=None, base=None) -> None:
    """Write ``clip`` to ``path`` (``-`` for stdout) as BVH, glTF or GLB; ``format`` defaults to
    the extension of ``path``; ``base`` a glTF/GLB model to merge the animation into."""
    from .fileio import write_bytes_atomic
    from .io.formats import output_format, write_clip
    write_bytes_atomic(path, write_clip(clip, output_format(path, format), base=base))
