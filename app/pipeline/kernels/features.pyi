# Type stub of the compiled module features.pyx (see its docstrings for shapes and units).
import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]
U32 = npt.NDArray[np.uint32]
Index = npt.NDArray[np.intp]

def point_ranges(rng: F32, valid: U8, r_ext: F32) -> None: ...
def primary_cells(members: Index, r_ext: F32, cells: Index, rc: F32) -> None: ...
def row_maps(
    inner: Index, rc: F32, pad: Index, canon: Index, rows: Index, rid: Index
) -> int: ...
def gates(
    rc: F32, lo_f: float, hi_f: float, offs: Index, start: Index, stop: Index, g: U8
) -> None: ...
def to_cells(per_row: F32, rid: Index, out: F32) -> None: ...
def window_sums(
    ch: F32, g: U8, offs: Index, n_h: int, h0: int, h1: int, v0: int, v1: int, cw: float,
    hs: F32, out: F32,
) -> None: ...
def argmax_labels(scores: F32, rows: Index, ids: U32, out: U32) -> None: ...
def labels_to_points(
    row_lab: U32, rid: Index, cell_of: Index, r_ext: F32, rc: F32, jump: float, edges: bool,
    out: U32,
) -> None: ...
def transpose(fm: F32, mat: F32) -> None: ...
def point_block(
    pts: Index, xyz: F32, rng: F32, inten: F32, nrm: F32, bm: F32, nok: U8, near: float,
    cos_min: float, prim: F32, fm: F32, cols: Index,
) -> None: ...
def ground_block(
    px: F32, py: F32, z: F32, ext: float, inv_f: float, side_f: int, inv_c: float,
    side_c: int, ratio: int, lo_f: F32, hi_f: F32, lo_c: F32, hi_c: F32, min3: F32,
    coarse_of: Index, fm: F32, cols: Index,
) -> None: ...
def window_stats(
    s: F32, rows: Index, inv_size: float, inv: F32, fm: F32, cols: Index
) -> None: ...
