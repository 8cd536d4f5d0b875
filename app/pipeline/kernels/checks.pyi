# Type stub of the compiled module checks.pyx (see its docstrings for shapes and units).
import numpy as np
import numpy.typing as npt

def row_elevation_medians(
    xyz: npt.NDArray[np.float32], idx: npt.NDArray[np.intp], med: npt.NDArray[np.float64],
    spread: npt.NDArray[np.float64], counts: npt.NDArray[np.int64],
    min_range: float = ..., stop_below: int = ...,
) -> int: ...

def count_returns(xyz: npt.NDArray[np.float32]) -> int: ...

def sweep_coherence(
    xyz: npt.NDArray[np.float32], idx: npt.NDArray[np.intp], cos_c: npt.NDArray[np.float64],
    sin_c: npt.NDArray[np.float64], min_range: float,
) -> tuple[float, int]: ...
