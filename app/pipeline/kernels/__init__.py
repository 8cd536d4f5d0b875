"""Compiled (Cython) per-cell loops of the pipeline; built by ``pip install`` (setup.py).

Each module is the one-pass version of a numpy computation whose straightforward form the
tests keep beside it and compare: ``normals`` (range-image normals, used by
:mod:`app.pipeline.geometry`), ``points`` (per-point preparation, geometric α, ego-box
members), ``checks`` (the range-image plausibility statistics) and ``features`` (the fused
classifier's features and neighbourhood smoothing, :mod:`app.pipeline.features` and
:mod:`app.pipeline.fused`).
"""

import numpy as np
import numpy.typing as npt


def as_u8(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.uint8]:
    """A bool array as contiguous uint8 (the kernels' bool memoryviews)."""
    return np.ascontiguousarray(mask, dtype=np.bool_).view(np.uint8)
