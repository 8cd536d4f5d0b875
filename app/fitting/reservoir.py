"""Bounded, seeded, mergeable samples of training rows: bottom-k by a per-row hash key.

A fit over thousands of scans cannot keep every scan's rows, yet its model must not depend on
the order the scans arrive in or on how many processes computed them. Every training row gets
a 64-bit key from a hash of (seed, its scan's content digest, its grouping, its row index);
a sample keeps, per (subset, class), the ``capacity`` rows with the smallest keys. That is a
uniform sample without replacement of the rows seen (the keys are independent uniform draws),
and because "the k smallest keys of a union" is the k smallest of the parts' k smallest, two
samples merge exactly: any split of the scans across workers and any merge order give the same
rows. Rows are handed to the estimator in (class, key) order, so the model bytes are reproducible.

A row can belong to several subsets at once (the training blocks of every validation fold, and
the "everything" subset of the final model); a bit mask per row says which, so a row kept by
several subsets is stored once.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
U64 = npt.NDArray[np.uint64]
Bits = npt.NDArray[np.uint32]

#: At most 32 subsets (validation folds + the final model) per sample.
MAX_SUBSETS = 32


def _splitmix64(x: U64) -> U64:
    """SplitMix64 finaliser: a bijective mix of uint64 values (uniform-looking output)."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def row_keys(digest: str, seed: int, grouping: int, n: int) -> U64:
    """(n,) uint64 sample keys of the rows 0..n-1 of one grouping of one scan.

    Args:
        digest: the scan's content digest (hex), so identical content gets identical keys
            wherever it is computed. seed: the fit's seed. grouping: which feature grouping of
            the scan the rows come from (rows of different groupings get independent keys).
    """
    h = hashlib.sha256(f"{int(seed)}:{digest}:{int(grouping)}".encode()).digest()
    base = np.uint64(int.from_bytes(h[:8], "little"))
    with np.errstate(over="ignore"):
        return _splitmix64(base + np.arange(n, dtype=np.uint64))


@dataclass
class RowSample:
    """Bottom-``capacity`` rows per (subset, class) of every row offered so far.

    Attributes:
        capacity: rows kept per subset and class. n_subsets: number of subsets (bits).
        x: (R, F) float32 rows; y: (R,) int64 class ids; keys: (R,) uint64; member: (R,)
            uint32, bit s set when the row is among subset s's kept rows.
        seen: {class id: (n_subsets,) int64} rows offered per subset and class (before the cap).
    """

    capacity: int
    n_subsets: int
    n_features: int
    x: F32
    y: I64
    keys: U64
    member: Bits
    seen: dict[int, I64]

    @classmethod
    def empty(cls, capacity: int, n_subsets: int, n_features: int) -> RowSample:
        if capacity < 1:
            raise InvalidParameter(f"the sample capacity must be >= 1, got {capacity}")
        if not 1 <= n_subsets <= MAX_SUBSETS:
            raise InvalidParameter(f"a sample holds 1 to {MAX_SUBSETS} subsets, got {n_subsets}")
        return cls(capacity, n_subsets, n_features, np.zeros((0, n_features), np.float32),
                   np.zeros(0, np.int64), np.zeros(0, np.uint64), np.zeros(0, np.uint32), {})

    @classmethod
    def of_rows(cls, capacity: int, n_subsets: int, x: npt.ArrayLike, y: npt.ArrayLike,
                keys: npt.ArrayLike, member: npt.ArrayLike) -> RowSample:
        """A sample of one batch of rows: (R, F) x, (R,) class ids, (R,) uint64 keys and (R,)
        uint32 subset bits (rows in no subset are dropped)."""
        xa = np.ascontiguousarray(x, dtype=np.float32)
        ya = np.asarray(y, dtype=np.int64)
        ka = np.asarray(keys, dtype=np.uint64)
        ma = np.asarray(member, dtype=np.uint32)
        if xa.ndim != 2 or not (ya.shape == ka.shape == ma.shape == (xa.shape[0],)):
            raise InvalidParameter("rows, classes, keys and subsets must have one entry per row")
        if n_subsets < MAX_SUBSETS and ma.size and int(ma.max()) >> n_subsets:
            raise InvalidParameter(f"subset bits beyond the {n_subsets} subsets")
        s = cls.empty(capacity, n_subsets, xa.shape[1])
        s.seen = _count(ya, ma, n_subsets)
        s.x, s.y, s.keys, s.member = xa, ya, ka, ma
        return s._compact()

    def merge(self, *others: RowSample) -> RowSample:
        """This sample and ``others`` as one (exact: the same as one sample of all their rows;
        merging many at once sorts once)."""
        for o in others:
            if (o.capacity, o.n_subsets, o.n_features) != (
                    self.capacity, self.n_subsets, self.n_features):
                raise InvalidParameter("cannot merge samples of different shapes")
            for c, n in o.seen.items():
                self.seen[c] = self.seen.get(c, np.zeros(self.n_subsets, np.int64)) + n
        parts = (self, *others)
        self.x = np.concatenate([p.x for p in parts])
        self.y = np.concatenate([p.y for p in parts])
        self.keys = np.concatenate([p.keys for p in parts])
        self.member = np.concatenate([p.member for p in parts])
        return self._compact()

    def _compact(self) -> RowSample:
        """Keep, per subset and class, the ``capacity`` smallest keys; drop rows kept by none;
        store the rest in (class, key) order."""
        if self.y.size == 0:
            return self
        by_key = np.argsort(self.keys)
        order = by_key[np.argsort(self.y[by_key], kind="stable")]  # by class, then key
        y, member = self.y[order], self.member[order]
        # Start of each row's class segment (rows are sorted by class).
        starts = np.flatnonzero(np.r_[True, y[1:] != y[:-1]])
        seg = np.repeat(starts, np.diff(np.r_[starts, y.size]))
        keep = np.zeros(y.shape, dtype=np.uint32)
        for s in range(self.n_subsets):
            bit = np.uint32(1 << s)
            inside = (member & bit) != 0
            cs = np.cumsum(inside)
            before = np.where(seg > 0, cs[seg - 1], 0)
            rank = cs - before  # 1-based rank of an inside row within its class
            keep[inside & (rank <= self.capacity)] |= bit
        used = keep != 0
        sel = order[used]  # one gather of the rows kept (the feature rows are most bytes)
        self.x, self.y, self.keys, self.member = self.x[sel], y[used], self.keys[sel], keep[used]
        return self

    def subset(self, s: int) -> tuple[F32, I64]:
        """(X (R, F) float32, y (R,) int64) of subset ``s``'s kept rows, in (class, key) order."""
        if not 0 <= s < self.n_subsets:
            raise InvalidParameter(f"no subset {s} in a sample of {self.n_subsets}")
        m = (self.member & np.uint32(1 << s)) != 0
        return self.x[m], self.y[m]

    def seen_counts(self, s: int) -> dict[int, int]:
        """{class id: rows offered to subset ``s``} (before the cap)."""
        return {c: int(n[s]) for c, n in sorted(self.seen.items()) if n[s] > 0}

    @property
    def nbytes(self) -> int:
        return int(self.x.nbytes + self.y.nbytes + self.keys.nbytes + self.member.nbytes)

    # ------------------------------------------------------------- on-disk form (npz, no pickle)
    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        classes = np.asarray(sorted(self.seen), dtype=np.int64)
        seen = (np.stack([self.seen[int(c)] for c in classes]) if classes.size
                else np.zeros((0, self.n_subsets), np.int64))
        return {f"{prefix}x": self.x, f"{prefix}y": self.y, f"{prefix}keys": self.keys,
                f"{prefix}member": self.member, f"{prefix}seen_classes": classes,
                f"{prefix}seen": seen,
                f"{prefix}shape": np.asarray([self.capacity, self.n_subsets, self.n_features],
                                             dtype=np.int64)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str) -> RowSample:
        cap, n_sub, n_feat = (int(v) for v in arrays[f"{prefix}shape"])
        s = cls.empty(cap, n_sub, n_feat)
        s.x = np.asarray(arrays[f"{prefix}x"], dtype=np.float32).reshape(-1, n_feat)
        s.y = np.asarray(arrays[f"{prefix}y"], dtype=np.int64)
        s.keys = np.asarray(arrays[f"{prefix}keys"], dtype=np.uint64)
        s.member = np.asarray(arrays[f"{prefix}member"], dtype=np.uint32)
        s.seen = {int(c): np.asarray(n, dtype=np.int64) for c, n in
                  zip(arrays[f"{prefix}seen_classes"], arrays[f"{prefix}seen"], strict=True)}
        return s


def _count(y: I64, member: Bits, n_subsets: int) -> dict[int, I64]:
    out = {}
    for c in np.unique(y):
        m = member[y == c]
        out[int(c)] = np.asarray([int(((m >> np.uint32(s)) & np.uint32(1)).sum())
                                  for s in range(n_subsets)], dtype=np.int64)
    return out
