"""Build of the optional C extension geoanim.core._ckernel (metadata: pyproject.toml).

The extension needs only a C compiler and the Python headers (no NumPy headers).
``optional=True``: where it cannot be built the install still succeeds and
geoanim.core.geodesic uses its NumPy path.  No -ffast-math: IEEE results;
-ffp-contract=off: no fused multiply-add, the same bits on every platform.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "geoanim.core._ckernel",
            ["src/geoanim/core/_ckernel.c"],
            optional=True,
            extra_compile_args=["-O2", "-ffp-contract=off"],
        )
    ],
)
