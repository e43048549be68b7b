"""Mergeable per-episode partials for the report: histograms, occupancy grids, their merge.

A histogram's bins must be fixed before the data is seen for partials to merge, yet most
keys have no declared range. Bins here are *dyadic*: of width ``2**k``, anchored at 0, so
bin ``i`` at exponent ``k`` is exactly bins ``2i`` and ``2i+1`` at ``k-1``. Each episode
picks the finest ``k`` that fits its own values into ``EPISODE_BINS`` bins; the driver
re-bins to the coarsest exponent it has seen by an integer shift. Counts stay exact
integers, so the merge is independent of order and worker count, and one pass suffices.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

EPISODE_BINS = 256  # bins one episode's partial may use per dimension
MAX_BINS = 4096  # bins the merged histogram may hold before it coarsens
MIN_EXP = -40  # finest bin width, 2**-40: a dimension that never varies
DISPLAY_BINS = 48  # at most this many bars per dimension in a figure
CELL_M = 0.01  # occupancy grid cell, metres


def dyadic_partial(x: np.ndarray) -> dict[str, Any]:
    """One dimension of one episode: ``{"k", "start", "counts", "nonfinite", "min", "max"}``."""
    x = np.asarray(x, dtype=np.float64).ravel()
    finite = x[np.isfinite(x)]
    nonfinite = int(x.size - finite.size)
    if not finite.size:
        return {"k": None, "start": 0, "counts": [], "nonfinite": nonfinite}
    lo, hi = float(finite.min()), float(finite.max())
    span = hi - lo
    k = MIN_EXP if span <= 0 else max(MIN_EXP, math.ceil(math.log2(span / (EPISODE_BINS - 1))))
    idx = np.floor(finite / 2.0**k).astype(np.int64)
    start = int(idx.min())
    counts = np.bincount(idx - start)
    while counts.size > EPISODE_BINS + 1:  # float rounding at the edges
        k += 1
        idx = np.floor(finite / 2.0**k).astype(np.int64)
        start = int(idx.min())
        counts = np.bincount(idx - start)
    return {"k": k, "start": start, "counts": counts.tolist(), "nonfinite": nonfinite, "min": lo, "max": hi}


def _rebin(start: int, counts: np.ndarray, shift: int) -> tuple[int, np.ndarray]:
    if shift == 0 or counts.size == 0:
        return start, counts
    idx = (start + np.arange(counts.size, dtype=np.int64)) >> shift  # arithmetic shift: floor
    new_start = int(idx[0])
    return new_start, np.bincount(idx - new_start, weights=counts).astype(np.int64)


class Histogram:
    """The merge of dyadic partials of one dimension."""

    def __init__(self) -> None:
        self.k: int | None = None
        self.start = 0
        self.counts = np.zeros(0, dtype=np.int64)
        self.nonfinite = 0
        self.min = math.inf
        self.max = -math.inf

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def add(self, p: dict[str, Any]) -> None:
        self.nonfinite += int(p["nonfinite"])
        if p["k"] is None or not p["counts"]:
            return
        k, start, counts = int(p["k"]), int(p["start"]), np.asarray(p["counts"], dtype=np.int64)
        self.min = min(self.min, float(p["min"]))
        self.max = max(self.max, float(p["max"]))
        if self.k is None:
            self.k, self.start, self.counts = k, start, counts
            self._cap()
            return
        target = common_exponent((self.k, self.start, self.counts.size), (k, start, counts.size))
        self.start, self.counts = _rebin(self.start, self.counts, target - self.k)
        start, counts = _rebin(start, counts, target - k)
        self.k = target
        lo = min(self.start, start)
        hi = max(self.start + self.counts.size, start + counts.size)
        merged = np.zeros(hi - lo, dtype=np.int64)
        merged[self.start - lo : self.start - lo + self.counts.size] += self.counts
        merged[start - lo : start - lo + counts.size] += counts
        self.start, self.counts = lo, merged

    def _cap(self) -> None:
        while self.counts.size > MAX_BINS:
            self.start, self.counts = _rebin(self.start, self.counts, 1)
            self.k += 1

    def at(self, k: int) -> tuple[int, np.ndarray]:
        """(start, counts) re-binned to exponent ``k`` (at least this histogram's own)."""
        if self.k is None:
            return 0, np.zeros(0, dtype=np.int64)
        return _rebin(self.start, self.counts, max(0, k - self.k))

    def display(self, bins: int = DISPLAY_BINS) -> tuple[list[float], list[int]]:
        """(edges, counts) coarsened to at most ``bins`` bars: edges are multiples of a power of two."""
        if self.k is None:
            return [], []
        k, (start, counts) = self.k, (self.start, self.counts)
        while counts.size > bins:
            start, counts = _rebin(start, counts, 1)
            k += 1
        width = 2.0**k
        # trim empty bins at either end (the anchor at 0 can leave one)
        nz = np.flatnonzero(counts)
        first, last = int(nz[0]), int(nz[-1])
        counts = counts[first : last + 1]
        start += first
        return [float((start + i) * width) for i in range(counts.size + 1)], [int(c) for c in counts]


def common_exponent(a: tuple[int, int, int], b: tuple[int, int, int], limit: int = MAX_BINS) -> int:
    """The finest exponent at which two (k, start, bins) histograms fit together in ``limit`` bins.

    Decided on the index bounds alone, before anything is allocated: two episodes whose values
    are each constant but far apart are both at the finest exponent, and merging them as they
    are would span 2**40 bins."""
    k = max(a[0], b[0])
    while True:
        lo = min(a[1] >> (k - a[0]), b[1] >> (k - b[0]))
        hi = max((a[1] + a[2] - 1) >> (k - a[0]), (b[1] + b[2] - 1) >> (k - b[0]))
        if hi - lo + 1 <= limit:
            return k
        k += 1


def emd(a: Histogram, b: Histogram) -> float | None:
    """Earth mover's distance (1-D Wasserstein) between two histograms at their common resolution."""
    if a.k is None or b.k is None or a.total == 0 or b.total == 0:
        return None
    k = common_exponent((a.k, a.start, a.counts.size), (b.k, b.start, b.counts.size))
    sa, ca = a.at(k)
    sb, cb = b.at(k)
    lo = min(sa, sb)
    hi = max(sa + ca.size, sb + cb.size)
    pa = np.zeros(hi - lo)
    pb = np.zeros(hi - lo)
    pa[sa - lo : sa - lo + ca.size] = ca / ca.sum()
    pb[sb - lo : sb - lo + cb.size] = cb / cb.sum()
    return float(np.abs(np.cumsum(pa) - np.cumsum(pb)).sum() * 2.0**k)


def is_bimodal(counts: list[int]) -> bool:
    """Two separated modes: the two highest peaks of the [1,2,1]-smoothed bars each hold at least
    10% of the samples within two bars of them, and the valley between them falls below half
    the lower peak. A rule of thumb for 'two behaviours mixed in one dimension'."""
    c = np.asarray(counts, dtype=np.float64)
    if c.size < 5 or c.sum() == 0:
        return False
    s = np.convolve(np.pad(c, 1, mode="edge"), [0.25, 0.5, 0.25], mode="valid")
    peaks = [
        i for i in range(s.size) if s[i] > 0 and (i == 0 or s[i] > s[i - 1]) and (i == s.size - 1 or s[i] >= s[i + 1])
    ]
    total = c.sum()
    strong = [i for i in peaks if c[max(0, i - 2) : i + 3].sum() >= 0.1 * total]
    if len(strong) < 2:
        return False
    strong.sort(key=lambda i: -s[i])
    a, b = sorted(strong[:2])
    if b - a < 3:
        return False
    return bool(s[a : b + 1].min() < 0.5 * min(s[a], s[b]))


def occupancy_partial(pos: np.ndarray, cell: float = CELL_M) -> list[list[int]]:
    """An episode's (T, 3) positions as occupied grid cells: rows ``[i, j, k, frames]``, sorted."""
    pos = np.asarray(pos, dtype=np.float64)
    pos = pos[np.isfinite(pos).all(axis=1)]
    if not pos.size:
        return []
    idx = np.floor(pos / cell).astype(np.int64)
    cells, counts = np.unique(idx, axis=0, return_counts=True)
    return [[int(a), int(b), int(c), int(n)] for (a, b, c), n in zip(cells, counts)]


class Occupancy:
    """The merge of occupancy partials: a sparse 3-D grid of frame counts."""

    def __init__(self, cell: float = CELL_M) -> None:
        self.cell = cell
        self.cells: dict[tuple[int, int, int], int] = {}

    def add(self, rows: list[list[int]]) -> None:
        for i, j, k, n in rows:
            self.cells[(i, j, k)] = self.cells.get((i, j, k), 0) + n

    @property
    def total(self) -> int:
        return sum(self.cells.values())

    def factor(self) -> int:
        """How many grid cells per side a displayed cell merges: few frames per visited cell (a small
        dataset) or a wide workspace make 1 cm cells speckle; merging is exact, the counts are integers."""
        idx = np.array(sorted(self.cells), dtype=np.int64)
        n = np.array([self.cells[tuple(c)] for c in idx.tolist()], dtype=np.int64)
        for f in DISPLAY_FACTORS:
            cells = idx // f
            extent = int((cells.max(axis=0) - cells.min(axis=0)).max()) + 1
            visited = len({(a, b) for a, b in cells[:, :2].tolist()})
            if extent <= MAX_DISPLAY_CELLS and n.sum() / visited >= MIN_FRAMES_PER_CELL:
                return f
        return DISPLAY_FACTORS[-1]

    def projections(self) -> dict[str, dict[str, Any]]:
        """xy, xz, yz frame counts (rows: the second axis, columns: the first), with their edges, on
        display cells of ``factor()`` grid cells a side."""
        if not self.cells:
            return {}
        f = self.factor()
        cell = self.cell * f
        fine = np.array(sorted(self.cells), dtype=np.int64)
        n = np.array([self.cells[tuple(c)] for c in fine.tolist()], dtype=np.int64)
        idx = fine // f
        lo = idx.min(axis=0)
        size = idx.max(axis=0) - lo + 1
        out = {}
        for name, (a, b) in (("xy", (0, 1)), ("xz", (0, 2)), ("yz", (1, 2))):
            grid = np.zeros((size[b], size[a]), dtype=np.int64)
            np.add.at(grid, (idx[:, b] - lo[b], idx[:, a] - lo[a]), n)
            out[name] = {
                "cell_m": cell,
                "x_edges": [float((lo[a] + i) * cell) for i in range(size[a] + 1)],
                "y_edges": [float((lo[b] + i) * cell) for i in range(size[b] + 1)],
                "counts": grid.tolist(),
                "sparse": sparse_cells(grid),
            }
        return out


DISPLAY_FACTORS = (1, 2, 3, 4, 5, 10, 20, 50, 100)
MAX_DISPLAY_CELLS = 60  # display cells along the widest axis
MIN_FRAMES_PER_CELL = 20  # mean frames per visited xy display cell
SPARSE_SHARE = 0.05  # a visited cell with fewer frames than this share of the busy cells' count


def sparse_cells(grid: np.ndarray) -> list[list[int]]:
    """[row, col] of visited cells holding under SPARSE_SHARE of the 90th-percentile visited cell:
    the fringe of the workspace that a policy sees too rarely to learn."""
    nz = grid[grid > 0]
    if not nz.size:
        return []
    threshold = SPARSE_SHARE * float(np.percentile(nz, 90))
    rows, cols = np.nonzero((grid > 0) & (grid < threshold))
    return [[int(r), int(c)] for r, c in zip(rows, cols)]
