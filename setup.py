"""Compiled kernels (Cython); everything else about the package is in pyproject.toml.

The kernels are the per-cell loops of the range-image pipeline (app/pipeline/kernels/*.pyx):
numpy needs ~150 passes over the image for them, C needs one or two. ``-ffp-contract=off``
keeps every float32 operation rounded on its own (no fused multiply-add), so the kernels give
the same bits as the numpy reference implementations the tests compare them with.
"""

from pathlib import Path

from Cython.Build import cythonize
from setuptools import Extension, setup

KERNELS = sorted(Path("app/pipeline/kernels").glob("*.pyx"))

extensions = [
    Extension(
        ".".join(p.with_suffix("").parts),
        [str(p)],
        extra_compile_args=["-O3", "-g0", "-ffp-contract=off", "-fno-math-errno"],
    )
    for p in KERNELS
]

setup(
    ext_modules=cythonize(
        extensions,
        language_level=3,
        compiler_directives={
            "boundscheck": False,
            "wraparound": False,
            "initializedcheck": False,
            "cdivision": True,
            "embedsignature": True,
        },
    ),
)
