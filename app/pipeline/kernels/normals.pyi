# Type stub of the compiled module normals.pyx (see its docstrings for shapes and units).
import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]
Index = npt.NDArray[np.intp]

def gather_ranges(rng: F32, valid: U8, idx: Index, rp: F32) -> None: ...
def smooth_ranges(
    rp: F32, vlo: F32, vhi: F32, lo_f: float | np.float32, hi_f: float | np.float32,
    start: int, length: int, wp: int, half_cols: int, rh: F32, rs: F32, direct: U8,
) -> None: ...
def moved_points(
    xyz: F32, valid: U8, idx: Index, rs: F32, start: int, length: int, xs: F32
) -> None: ...
def tangent_normals(
    xs: F32, direct: U8, back: Index, start: int, wp: int, cell_n: F32, cell_ok: U8,
    normals: F32, ok: U8,
) -> None: ...
