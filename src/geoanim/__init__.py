"""geoanim: skeletal animation codec with per-bone geodesic interpolation on SO(3).

Quaternions are ``(w, x, y, z)``, float64, unit, hemisphere-continuous along
time (see :mod:`geoanim.quaternion`).
"""

__version__ = "0.1.0"
