# Type stub of the compiled module points.pyx (see its docstrings for shapes and units).
import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]

def prepare_points(
    xyz: F32, intensity: F32, scale: float, min_range: float, max_range: float, rng: F32,
    inten: F32, finite: U8, valid: U8, beams: F32,
) -> None: ...
def incidence_alpha(normals: F32, beams: F32, idx: npt.NDArray[np.intp], out: F32) -> None: ...
def box_members(
    xyz: F32, rng: F32, far: float, x0: float, x1: float, y0: float, y1: float, z0: float,
    z1: float, out: npt.NDArray[np.intp],
) -> int: ...
