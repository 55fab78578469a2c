"""The alignment's estimate of its own error, from correspondences it was not fitted to
(:meth:`stitching.align.Aligner.holdout` predicts each from the warp built without it): the
summary that goes into ``stats["holdout_px"]`` and the map of where the warp is unsure."""

from __future__ import annotations

import numpy as np

#: A held-out correspondence predicted this far off (DF px) is a wrong match, not a measure
#: of the warp's error, as long as such are at most GROSS_SHARE of them.
GROSS_PX = 30.0
GROSS_SHARE = 0.01

#: Cell (FF px) of the held-out error map in stats["holdout_px"]["map"].
HOLDOUT_CELL = 32


def holdout_summary(errors: np.ndarray, ff_pts: np.ndarray, ff_size) -> dict:
    """``stats["holdout_px"]`` from the held-out errors (DF px, NaN: not predicted): RMS and
    p90 over the correspondences the warp predicts within GROSS_PX, when those it misses
    by more are at most GROSS_SHARE of them (``gross`` counts them). One wrong match in a
    few hundred, predicted 100 px off, says nothing of the warp's error but would swamp the
    RMS; more of them are a region the warp gets wrong, and they all count."""
    known = np.isfinite(errors)
    e = errors[known]
    gross = e > GROSS_PX
    used = e[~gross] if len(e) and gross.mean() <= GROSS_SHARE else e
    return {
        "rms": float(np.sqrt(np.mean(used**2))) if len(used) else float("inf"),
        "p90": float(np.percentile(used, 90)) if len(used) else float("inf"),
        "n": int(known.sum()),
        "gross": int(gross.sum()),
        "map": holdout_map(ff_pts[known], e, ff_size),
    }


def holdout_map(ff_pts: np.ndarray, errors: np.ndarray, ff_size) -> dict:
    """Where the model is unsure: the median held-out error (DF px) of the correspondences
    in each HOLDOUT_CELL x HOLDOUT_CELL square of the FF image, as JSON-ready rows (None
    where the square has none)."""
    cols, rows = (int(np.ceil(n / HOLDOUT_CELL)) for n in ff_size)
    cell = np.clip((ff_pts // HOLDOUT_CELL).astype(int), 0, [cols - 1, rows - 1])
    index = cell[:, 1] * cols + cell[:, 0]
    grid: list[float | None] = [None] * (rows * cols)
    for i in np.unique(index):
        grid[i] = round(float(np.median(errors[index == i])), 3)
    return {"cell": HOLDOUT_CELL, "rows": [grid[r * cols : (r + 1) * cols] for r in range(rows)]}
