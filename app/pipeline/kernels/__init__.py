"""Compiled (Cython) per-cell loops of the pipeline; built by ``pip install`` (setup.py).

Each module is the one-pass version of a numpy computation whose straightforward form the
tests keep beside it and compare bit for bit: ``normals`` (range-image normals, used by
:mod:`app.pipeline.geometry`), ``points`` (per-point preparation, the same module), ``features``
(the fused classifier's features and neighbourhood smoothing, :mod:`app.pipeline.features`
and :mod:`app.pipeline.fused`).
"""
