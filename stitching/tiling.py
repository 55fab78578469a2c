"""Splitting the canvas work into rectangles: the DF remap's tiles and the blend band's.

Each OpenCV call has a fixed cost, and each pixel it works on a cost of its own; both
functions here choose rectangles that keep (pixels worked on + a fixed cost per rectangle,
counted in pixels) small. Rectangles are ``(x0, y0, x1, y1)``, end exclusive.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .layout import Rect

#: Rows per band of :func:`cover` before bands are joined.
REMAP_BAND_ROWS = 8
#: The tallest DF remap tile. ``cv2.remap`` works through a call in blocks of at most 2**14
#: pixels (square on a tall tile, short and wide on a short one); the short, wide blocks are
#: faster on every rig here, most on rotated maps, which read the source diagonally.
REMAP_MAX_ROWS = 16
#: A run of columns at least this wide without DF splits a band (narrower ones are bridged).
REMAP_MIN_GAP_PX = 24


def _width(spans: list[tuple[int, int]]) -> int:
    return sum(x1 - x0 for x0, x1 in spans)


def cover(
    mask: np.ndarray,
    overhead_px: int,
    band_rows: int = REMAP_BAND_ROWS,
    min_gap_px: int = REMAP_MIN_GAP_PX,
    max_rows: int = REMAP_MAX_ROWS,
) -> list[Rect]:
    """Rectangles that together cover every True pixel of ``mask``, chosen greedily to keep
    (area + ``overhead_px`` per rectangle) small: each band of ``band_rows`` rows is cut into
    column spans at gaps of ``min_gap_px`` or more, and a band joins the rectangles above it
    when it has as many spans, they stay at most ``max_rows`` tall, and widening them wastes
    fewer pixels than a rectangle costs. In row order, left to right within a row."""
    height = mask.shape[0]
    groups: list[list] = []  # [y0, y1, [(x0, x1), ...]]
    for y0 in range(0, height, band_rows):
        y1 = min(height, y0 + band_rows)
        cols = np.flatnonzero(mask[y0:y1].any(axis=0))
        if len(cols) == 0:
            continue
        cuts = np.flatnonzero(np.diff(cols) > min_gap_px)
        spans = [
            (int(cols[a]), int(cols[b]) + 1)
            for a, b in zip(np.r_[0, cuts + 1], np.r_[cuts, len(cols) - 1], strict=True)
        ]
        last = groups[-1] if groups else None
        if (
            last is not None
            and last[1] == y0
            and len(last[2]) == len(spans)
            and y1 - last[0] <= max_rows
        ):
            union = [
                (min(a0, b0), max(a1, b1))
                for (a0, a1), (b0, b1) in zip(last[2], spans, strict=True)
            ]
            wide = _width(union)
            waste = (wide - _width(last[2])) * (last[1] - last[0]) + (wide - _width(spans)) * (
                y1 - y0
            )
            if waste < overhead_px * len(spans):
                last[1], last[2] = y1, union
                continue
        groups.append([y0, y1, spans])
    return [(x0, y0, x1, y1) for y0, y1, spans in groups for x0, x1 in spans]


class BandTile(NamedTuple):
    """One column tile of the blend band: the blend is computed over the rows [y0, y1) of the
    columns [context_x0, context_x1) -- the tile plus a blend radius of context on each side,
    on the same pyramid grid as the whole band -- and kept on the tile's own columns [x0, x1).
    """

    x0: int
    y0: int
    x1: int
    y1: int
    context_x0: int
    context_x1: int


def band_tiles(
    seam_rows: np.ndarray,
    band: Rect,
    radius: int,
    grid: int,
    widths: tuple[int, ...],
    overhead_px: int,
) -> list[BandTile]:
    """The cheapest split of the blend ``band`` into column tiles of one of ``widths`` (or
    the band whole), each only as tall as the seam needs there: a slanted seam does not cost
    its whole height over the whole width.

    ``seam_rows`` is, per canvas column, the seam's first row below FF; ``radius`` and
    ``grid`` are the blender's (how far from the seam it changes pixels; the pyramid grid
    that rows and context start on). Cost: the area blended plus ``overhead_px`` a tile."""
    bx0, by0, bx1, by1 = band
    pad = -(-radius // grid) * grid
    seam = seam_rows[bx0:bx1]
    starts = np.arange(0, bx1 - bx0, grid)
    # The seam's extent per grid cell of columns: a tile's rows come from the cells it spans.
    lowest = np.minimum.reduceat(seam, starts)
    highest = np.maximum.reduceat(seam, starts)
    best = [BandTile(bx0, by0, bx1, by1, bx0, bx1)]
    best_cost = (bx1 - bx0) * (by1 - by0)
    for width in widths:
        plan, cost = [], 0
        for x0 in range(bx0, bx1, width):
            x1 = min(bx1, x0 + width)
            cx0, cx1 = max(bx0, x0 - pad), min(bx1, x1 + pad)
            g0, g1 = (cx0 - bx0) // grid, -(-(cx1 - bx0) // grid)
            y0 = max(by0, (int(lowest[g0:g1].min()) - radius) // grid * grid)
            y1 = min(by1, int(highest[g0:g1].max()) + radius)
            plan.append(BandTile(x0, y0, x1, y1, cx0, cx1))
            cost += (cx1 - cx0) * (y1 - y0) + overhead_px
        if cost < best_cost:
            best, best_cost = plan, cost
    return best
