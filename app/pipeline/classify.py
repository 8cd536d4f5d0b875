"""The paper's mode classifier: each point gets the class whose calibrated-intensity mode is
nearest to its ρ̂ (paper §3, "neighbourhood prediction policy").

A :class:`ModeTable` is the fitted, JSON-serialisable table (see ``app.fitting.modes``);
:class:`ModeClassifier` applies it to a scan in O(N log K).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter

Space = Literal["linear", "log"]


@dataclass(frozen=True)
class ModeTable:
    """Per-class modes of calibrated intensity ρ̂ (counts·m²).

    Attributes:
        class_ids: K distinct RELLIS semantic ids.
        names: K class names.
        modes: K modes of ρ̂ in counts·m² (the histogram peak).
        spreads: K robust spreads in counts·m² (half the 16-84 percentile width).
        counts: K numbers of points each mode was fitted from.
        space: ``"linear"``: distances ``|ρ̂ - mode|`` (the paper); ``"log"``: distances
            ``|log ρ̂ - log mode|`` (the space the histogram was built in). Modes must be > 0
            in log space.
    """

    class_ids: tuple[int, ...]
    names: tuple[str, ...]
    modes: tuple[float, ...]
    spreads: tuple[float, ...]
    counts: tuple[int, ...]
    space: Space = "linear"

    def __post_init__(self) -> None:
        k = len(self.class_ids)
        if k == 0:
            raise InvalidParameter("a mode table needs at least one class")
        if not (len(self.names) == len(self.modes) == len(self.spreads) == len(self.counts) == k):
            raise InvalidParameter(
                "a mode table needs one name, mode, spread and count per class id"
            )
        if len(set(self.class_ids)) != k or any(not 0 < c <= 0xFFFFFFFF for c in self.class_ids):
            raise InvalidParameter(
                f"mode table class ids must be distinct positive uint32, got {self.class_ids}"
            )
        if self.space not in ("linear", "log"):
            raise InvalidParameter(f"mode table space must be 'linear' or 'log', not {self.space}")
        if not all(math.isfinite(m) for m in self.modes):
            raise InvalidParameter("mode table modes must be finite")
        if self.space == "log" and min(self.modes) <= 0:
            raise InvalidParameter("modes must be positive when distances are taken in log space")
        if any(not math.isfinite(s) or s < 0 for s in self.spreads):
            raise InvalidParameter("mode table spreads must be finite and non-negative")
        if any(c < 0 for c in self.counts):
            raise InvalidParameter("mode table counts must be non-negative")

    def mode_of(self, class_id: int) -> float:
        """Mode of ``class_id`` (counts·m²)."""
        return self.modes[self.class_ids.index(int(class_id))]

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe columnar form: ``class_ids``, ``names``, ``modes``, ``spreads``,
        ``counts`` (one entry per class, same order), ``space`` and ``units``."""
        return {
            "kind": "mode_table",
            "space": self.space,
            "units": "counts*m^2 (calibrated intensity I R^2 / cos alpha, Ouster raw counts)",
            "class_ids": list(self.class_ids),
            "names": list(self.names),
            "modes": list(self.modes),
            "spreads": list(self.spreads),
            "counts": list(self.counts),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ModeTable:
        """Inverse of :meth:`to_dict`; BadInput when malformed, InvalidParameter when invalid."""
        try:
            cols = {k: data[k] for k in ("class_ids", "names", "modes", "spreads", "counts")}
            if not all(isinstance(v, list) for v in cols.values()):
                raise TypeError("class_ids, names, modes, spreads and counts must be lists")
            space = data.get("space", "linear")
            return cls(
                class_ids=tuple(_as_int(v) for v in cols["class_ids"]),
                names=tuple(str(v) for v in cols["names"]),
                modes=tuple(float(v) for v in cols["modes"]),
                spreads=tuple(float(v) for v in cols["spreads"]),
                counts=tuple(_as_int(v) for v in cols["counts"]),
                space=space,
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise BadInput(f"mode table is malformed: {exc!r}") from exc


def _as_int(v: Any) -> int:
    """An integer from JSON (rejects 1.5 and booleans rather than truncating them)."""
    if isinstance(v, bool) or not float(v).is_integer():
        raise ValueError(f"{v!r} is not an integer")
    return int(v)


class ModeClassifier:
    """Nearest-mode classification of calibrated intensities.

    Rule: the class whose mode is nearest in the table's space. Ties (a value exactly halfway
    between two modes) go to the lower mode; among classes with identical modes the one listed
    first in the table wins (the other can never be predicted). Non-finite ρ̂ -> 0 (no label).
    In log space, ρ̂ <= 0 is nearest to the lowest mode (log ρ̂ = -inf).

    Implementation: modes sorted once; a point's class is ``searchsorted`` of its ρ̂ among the
    K-1 boundaries (arithmetic midpoints in linear space, geometric means in log space — the
    same boundaries as midpoints of log modes, without a log per point): O(N log K).
    """

    def __init__(self, table: ModeTable) -> None:
        self.table = table
        modes = np.asarray(table.modes, dtype=np.float64)
        # np.unique sorts and returns the first occurrence (table order) of each mode value.
        uniq, first = np.unique(modes, return_index=True)
        self._classes = np.asarray(table.class_ids, dtype=np.uint32)[first]
        if table.space == "log":
            self._bounds = np.sqrt(uniq[:-1] * uniq[1:])
        else:
            self._bounds = 0.5 * (uniq[:-1] + uniq[1:])

    @property
    def classes_(self) -> npt.NDArray[np.uint32]:
        """(K',) uint32 predictable class ids in ascending mode order."""
        return self._classes.copy()

    def predict(self, rho: npt.ArrayLike) -> npt.NDArray[np.uint32]:
        """Class id per point.

        Args:
            rho: (N,) float calibrated intensity ρ̂ in counts·m².
        Returns:
            (N,) uint32 RELLIS class ids, 0 where ρ̂ is not finite.
        """
        r = np.asarray(rho)
        if r.ndim != 1:
            raise BadInput(f"calibrated intensities must be a 1-D array, got shape {r.shape}")
        r64 = r.astype(np.float64, copy=False)
        # side="left": a value equal to a boundary maps to the lower mode (documented tie rule).
        idx = np.searchsorted(self._bounds, r64, side="left")
        out = self._classes[idx]
        finite = np.isfinite(r64)
        if not finite.all():
            out[~finite] = 0
        return out
