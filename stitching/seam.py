"""The seam between the two warped images (DESIGN.md steps 8-9, paper section 3.2).

Orientation: the overlap is a horizontal band (FF above, DF below), so the seam runs from the
left edge of the overlap to its right edge. Cost arrays are (rows, cols) like images.

A *path* (what eq. 10 optimises, in our orientation) visits every column once with a vertical
run: in column i it enters at row ``entry[i]`` from column i-1 (from row exit[i-1]-1, exit[i-1]
or exit[i-1]+1: the three moves C[i-1, j-1], C[i-1, j], C[i-1, j+1]), then moves up or down
within the column (the two within-row moves C[i, j-1], C[i, j+1] of eq. 10) to ``exit[i]``,
from where it steps to column i+1. Its cost is the sum of ``e`` over every pixel it visits. In
column 0 it may start at any row. With e >= 0, the fixed point of eq. 10 is exactly the
cheapest such path (a shortest path never turns back within a column).

Vectorisation: with S the inclusive and S' = S - e the exclusive prefix sums of e down a column,
and m[k] the best of the three moves into row k, the cost of entering at k and running to j is
m[k] + S[j] - S'[k] (k <= j) or m[k] + S[k] - S'[j] (k >= j), so
C[j] = min(S[j] + min_{k<=j}(m[k] - S'[k]), -S'[j] + min_{k>=j}(m[k] + S[k])):
one top-to-bottom and one bottom-to-top running minimum per column (``np.minimum.accumulate``).
The argmins are recovered after the loop for all columns at once, so the Python loop does
nine small ufunc calls per column and the backtracking is pure index chasing.
"""

from __future__ import annotations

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


class EnhancedDP:
    """The enhanced dynamic programming of eq. 10 for a fixed (rows, cols) grid.

    Buffers are allocated once; :meth:`solve` runs in O(rows * cols) with one Python
    iteration per column.
    """

    def __init__(self, shape: tuple[int, int]):
        rows, cols = shape
        if rows < 1 or cols < 1:
            raise ValueError(f"seam grid must be at least 1x1, got {shape}")
        self.shape = (rows, cols)
        self._e = np.empty((cols, rows))
        self._S = np.empty((cols, rows))
        self._Sx = np.empty((cols, rows))
        self._negSx = np.empty((cols, rows))
        self._C = np.full((cols, rows + 2), np.inf)  # padded with +inf above and below
        self._M = np.zeros((cols, rows))
        self._X = np.empty(rows)
        self._Y = np.empty(rows)
        # Per-column views, made once: slicing in the loop would cost as much as the ufuncs.
        C = self._C
        self._views = [
            (
                self._M[i],
                C[i - 1, :-2] if i else None,
                C[i - 1, 2:] if i else None,
                C[i - 1, 1:-1] if i else None,
                self._negSx[i],
                self._S[i],
                self._Sx[i],
                C[i, 1:-1],
            )
            for i in range(cols)
        ]
        self._rows = np.arange(rows)

    def solve(self, cost: np.ndarray) -> SeamPath:
        """The cheapest path (see the module docstring) through ``cost`` (rows, cols), e >= 0."""
        if cost.shape != self.shape:
            raise ValueError(f"cost has shape {cost.shape}, expected {self.shape}")
        e, S, Sx, negSx = self._e, self._S, self._Sx, self._negSx
        np.copyto(e, cost.T)
        np.cumsum(e, axis=1, out=S)
        np.subtract(S, e, out=Sx)
        np.negative(Sx, out=negSx)
        X, Y = self._X, self._Y
        Yr = Y[::-1]
        minimum, add, subtract, acc = np.minimum, np.add, np.subtract, np.minimum.accumulate
        for m, up, down, mid, nSx_i, S_i, Sx_i, C_i in self._views:
            if up is not None:
                minimum(up, down, out=m)
                minimum(m, mid, out=m)
            add(m, nSx_i, out=X)
            acc(X, out=X)
            add(X, S_i, out=X)
            add(m, S_i, out=Y)
            acc(Yr, out=Yr)
            subtract(Y, Sx_i, out=Y)
            minimum(X, Y, out=C_i)
        return self._backtrack()

    def _backtrack(self) -> SeamPath:
        rows, cols = self.shape
        S, Sx, C, M = self._S, self._Sx, self._C, self._M
        idx = self._rows
        # Entry row of the cheapest run ending at j, from above (k <= j) and from below (k >= j).
        X = M - Sx
        runX = np.minimum.accumulate(X, axis=1)
        k_down = np.maximum.accumulate(np.where(runX == X, idx, 0), axis=1)
        Y = (M + S)[:, ::-1]
        runY = np.minimum.accumulate(Y, axis=1)
        k_up = rows - 1 - np.maximum.accumulate(np.where(runY == Y, idx, 0), axis=1)[:, ::-1]
        down = runX + S
        up = runY[:, ::-1] - Sx
        entry_of = np.where(down <= up, k_down, k_up)
        # Which of the three previous-column rows (straight first on ties) gave m[k].
        prev = np.stack([C[:-1, 1:-1], C[:-1, :-2], C[:-1, 2:]])  # (3, cols-1, rows)
        step = np.array([0, -1, 1])[np.argmin(prev, axis=0)]
        last = C[-1, 1:-1]
        j = int(np.argmin(last))
        total = float(last[j])
        entry = np.empty(cols, np.int64)
        exit_ = np.empty(cols, np.int64)
        for i in range(cols - 1, -1, -1):
            exit_[i] = j
            k = int(entry_of[i, j])
            entry[i] = k
            if i:
                j = k + int(step[i - 1, k])
        return SeamPath(entry, exit_, total)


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

    def cost(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        e = gradient_cost(a, b, self.allowed, self.difference_weight)
        if self.free_columns.any():
            e[:, self.free_columns] = 0.0
        if self.temporal_weight > 0 and self.previous is not None:
            e += temporal_penalty(self.previous, e.shape[0], self.temporal_weight)
        return e

    def find(self, a: np.ndarray, b: np.ndarray) -> SeamPath:
        """The seam between grey working-resolution overlap images ``a`` (FF) and ``b`` (DF)."""
        path = self._dp.solve(self.cost(a, b))
        self.previous = path
        return path
