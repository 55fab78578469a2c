"""The seam between the two warped images (docs/design.md steps 8-9, paper section 3.2).

Orientation: the overlap is a horizontal band (FF above, DF below), so the seam runs from the
left edge of the overlap to its right edge. Cost arrays are (rows, cols) like images.

A *path* (what eq. 10 optimises, in our orientation) visits every column once with a vertical
run: in column i it enters at row ``entry[i]`` from column i-1 (from row exit[i-1]-1, exit[i-1]
or exit[i-1]+1: the three moves C[i-1, j-1], C[i-1, j], C[i-1, j+1]), then moves up or down
within the column (the two within-row moves C[i, j-1], C[i, j+1] of eq. 10) to ``exit[i]``,
from where it steps to column i+1. Its cost is the sum of ``e`` over every pixel it visits. In
column 0 it may start at any row. With e >= 0, the fixed point of eq. 10 is exactly the
cheapest such path (a shortest path never turns back within a column).

Per column the DP takes, for every row k, the best of the three moves from column i-1, then
one sweep down (paths entering above and running down) and one sweep up (entering below): for
e >= 0 that is the fixed point of eq. 10. It is a loop over every cell, compiled by numba: in
numpy the per-column work is too small to pay for the ten or so array calls per column it
takes there (the best numpy formulation was many times slower).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

#: Cost of a pixel the seam may not use (outside the overlap); e is normalised to mean ~2.
BLOCKED = 1.0e4


@dataclass(frozen=True)
class SeamPath:
    """One seam: per column the row where it enters and the row where it leaves, and its cost."""

    entry: np.ndarray  # (cols,) int
    exit: np.ndarray  # (cols,) int
    cost: float

    @property
    def low(self) -> np.ndarray:
        return np.minimum(self.entry, self.exit)

    @property
    def high(self) -> np.ndarray:
        return np.maximum(self.entry, self.exit)


def path_cost(cost: np.ndarray, entry: np.ndarray, exit_: np.ndarray) -> float:
    """Sum of ``cost`` over every pixel of the path (vertical runs included)."""
    total = 0.0
    for i, (a, b) in enumerate(zip(entry, exit_, strict=True)):
        lo, hi = min(a, b), max(a, b)
        total += float(cost[lo : hi + 1, i].sum())
    return total


def _cheapest_path(e):
    """(entry, exit, cost) of the cheapest path through ``e`` (rows, cols), e >= 0. Ties:
    the straight move from column i-1 first, then the run entering in the row itself."""
    rows, cols = e.shape
    C = np.empty((rows, cols))  # cheapest cost of a path leaving column i at row j
    entry = np.empty((rows, cols), np.int64)  # where that path entered column i
    came = np.empty((rows, cols), np.int64)  # and the row of column i-1 it came from
    mk = np.full(rows, -1)  # per row of column i, the best row of column i-1 to enter from
    for i in range(cols):
        for k in range(rows):
            best, arg = 0.0, -1  # column 0: a path may start at any row
            if i:
                best, arg = C[k, i - 1], k
                above, below = max(k - 1, 0), min(k + 1, rows - 1)
                if C[above, i - 1] < best:
                    best, arg = C[above, i - 1], above
                if C[below, i - 1] < best:
                    best, arg = C[below, i - 1], below
            mk[k] = arg
            C[k, i] = best + e[k, i]
            entry[k, i] = k
        for j in range(1, rows):  # entering above, running down
            c = C[j - 1, i] + e[j, i]
            if c < C[j, i]:
                C[j, i], entry[j, i] = c, entry[j - 1, i]
        for j in range(rows - 2, -1, -1):  # entering below, running up
            c = C[j + 1, i] + e[j, i]
            if c < C[j, i]:
                C[j, i], entry[j, i] = c, entry[j + 1, i]
        for j in range(rows):
            came[j, i] = mk[entry[j, i]]
    j = np.argmin(C[:, cols - 1])  # the first of equal ends
    total = C[j, cols - 1]
    entries = np.empty(cols, np.int64)
    exits = np.empty(cols, np.int64)
    for i in range(cols - 1, -1, -1):
        exits[i] = j
        entries[i] = entry[j, i]
        j = came[j, i]
    return entries, exits, total


@functools.cache
def _compiled_cheapest_path():
    """numba's compiled :func:`_cheapest_path`, cached on disk when there is a writable cache
    directory (numba refuses to define a cached function without one). numba is imported
    here, not with the module: its memory is paid only by the processes that find seams."""
    import numba

    try:
        return numba.njit(cache=True, nogil=True)(_cheapest_path)
    except RuntimeError:
        return numba.njit(nogil=True)(_cheapest_path)


class EnhancedDP:
    """The enhanced dynamic programming of eq. 10 for a fixed (rows, cols) grid, in
    O(rows * cols)."""

    def __init__(self, shape: tuple[int, int]):
        rows, cols = shape
        if rows < 1 or cols < 1:
            raise ValueError(f"seam grid must be at least 1x1, got {shape}")
        self.shape = (rows, cols)
        # Compiled here, not on the first frame: once per machine, then loaded from numba's
        # disk cache once per process.
        self._solve = _compiled_cheapest_path()
        self._solve(np.zeros((1, 1)))

    def solve(self, cost: np.ndarray) -> SeamPath:
        """The cheapest path (see the module docstring) through ``cost`` (rows, cols), e >= 0."""
        if cost.shape != self.shape:
            raise ValueError(f"cost has shape {cost.shape}, expected {self.shape}")
        entry, exit_, total = self._solve(np.ascontiguousarray(cost, np.float64))
        return SeamPath(entry, exit_, float(total))


def enhanced_dp(cost: np.ndarray) -> SeamPath:
    """The cheapest path through ``cost`` under eq. 10 (one-off; see :class:`EnhancedDP`)."""
    cost = np.asarray(cost, np.float64)
    return EnhancedDP(cost.shape).solve(cost)


def gradient_cost(
    a: np.ndarray,
    b: np.ndarray,
    allowed: np.ndarray | None = None,
    difference_weight: float = 0.0,
) -> np.ndarray:
    """e = Sm + Sd (eqs. 11-13) for two aligned grey images ``a`` = Is and ``b`` = It.

    Sm = |grad(Is + It)| / mean|grad(Is + It)|, Sd = |grad(Is - It)| / mean|grad(Is - It)|,
    the means taken over ``allowed``; pixels outside ``allowed`` cost :data:`BLOCKED`.
    ``difference_weight`` > 0 adds that times Sc = |Is - It| / mean|Is - It| (not in the
    paper: it keeps the seam off flat regions where the images show different things).
    """
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    use = allowed if allowed is not None and allowed.any() else None

    def normalised(x: np.ndarray) -> np.ndarray:
        mean = float(x[use].mean()) if use is not None else float(x.mean())
        x *= 1.0 / (mean + 1e-3)
        return x

    out = None
    for img in (a + b, a - b):
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
        mag = normalised(cv2.magnitude(gx, gy))
        out = mag if out is None else cv2.add(out, mag, dst=out)
    if difference_weight > 0:
        out += difference_weight * normalised(cv2.absdiff(a, b))
    if allowed is not None:
        out[~allowed] = BLOCKED
    return out


def temporal_penalty(previous: SeamPath, rows: int, weight: float) -> np.ndarray:
    """D of eq. 14: ``weight`` x the distance (in rows) of every pixel to the previous seam in
    its column (zero on the previous seam's run), as a (rows, cols) array."""
    j = np.arange(rows, dtype=np.float32)[:, None]
    lo = previous.low.astype(np.float32)[None, :]
    hi = previous.high.astype(np.float32)[None, :]
    return weight * np.maximum(np.maximum(lo - j, j - hi), 0.0)


class DPSeamFinder:
    """Seam stage: cost (eqs. 11-13) + enhanced DP (eq. 10) + temporal propagation (eq. 14).

    ``allowed`` (rows, cols) bool marks the working-resolution pixels inside the overlap.
    Columns with no allowed pixel cost nothing (the seam is free there). ``temporal_weight`` is
    the penalty per row of distance to the previous frame's seam (0 turns eq. 14 off).
    The stitcher's default :class:`~stitching.stages.SeamFinder`, made once per model from
    the model's working grid (``allowed``).
    """

    def __init__(
        self, allowed: np.ndarray, temporal_weight: float = 0.5, difference_weight: float = 0.0
    ):
        self.allowed = np.asarray(allowed, bool)
        self.difference_weight = float(difference_weight)
        self.free_columns = ~self.allowed.any(axis=0)
        self.temporal_weight = float(temporal_weight)
        self._dp = EnhancedDP(self.allowed.shape)
        self.previous: SeamPath | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.allowed.shape

    def reset(self) -> None:
        self.previous = None

    def cost(self, ff: np.ndarray, df: np.ndarray) -> np.ndarray:
        """e of eqs. 11-14 on the working grid: gradients, free columns, temporal term."""
        e = gradient_cost(ff, df, self.allowed, self.difference_weight)
        if self.free_columns.any():
            e[:, self.free_columns] = 0.0
        if self.temporal_weight > 0 and self.previous is not None:
            e += temporal_penalty(self.previous, e.shape[0], self.temporal_weight)
        return e

    def find(self, ff: np.ndarray, df: np.ndarray) -> SeamPath:
        """The seam between FF's and DF's grey working-resolution overlap images."""
        path = self._dp.solve(self.cost(ff, df))
        self.previous = path
        return path
