"""The compositing plan: everything about stitching with one alignment model that does not
change from frame to frame, computed once per model (docs/design.md steps 8-10).

All of it is on the *internal* canvas (FF above DF, :mod:`stitching.layout`): which pixels
each image shows, how FF reaches its rectangle (a copy, ``cv2.warpAffine`` or
``cv2.remap``), the tiles DF is remapped in, the pixels that nothing writes, the overlap and
the seam's working grid on it, the columns of the blend band, and the overlap points the
exposure is measured at. Rectangles are ``(x0, y0, x1, y1)``, end exclusive; a *region* is
the same rectangle as a numpy index, ``(rows, cols)`` slices.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from .layout import Layout, Rect
from .tiling import cover

#: Seam working grid: the overlap is scaled down so that its width is at most this many cells
#: (the DP's cost grows with the cells); rows are sampled twice as finely.
SEAM_COLUMNS = 100
#: ``cv2.convertMaps(..., CV_16SC2)`` tables: 2**TABLE_BITS sub-pixel steps per pixel.
TABLE_BITS = 5
TABLE_STEPS = 1 << TABLE_BITS
#: A table is affine when a fitted affine map is within this of it (its steps: 1/32 px).
AFFINE_TOLERANCE_PX = 0.05
#: DF remap tiling: the fixed cost of one more ``cv2.remap`` call, in pixels remapped.
REMAP_TILE_OVERHEAD_PX = 3000
#: Overlap pixel pairs the gain is estimated from per frame. Each is a cache miss in both
#: frames; a few hundred already make the smoothed gain steady to well under a grey level.
GAIN_SAMPLES = 500
#: Widths (px) of the column tiles the blend band may be split into.
BAND_TILE_WIDTHS = (512, 384, 256, 192, 128)

Region = tuple[slice, slice]


def region(rect: Rect) -> Region:
    """The numpy index ``[rows, cols]`` of a rectangle."""
    x0, y0, x1, y1 = rect
    return slice(y0, y1), slice(x0, x1)


def _pow2_at_least(x: float) -> int:
    return 1 << max(0, int(np.ceil(np.log2(max(x, 1.0)))))


@dataclass(frozen=True, eq=False)
class FFWarp:
    """How FF reaches its rectangle ``rect`` of the internal canvas, the cheapest way its
    table allows: a copy when the table is a pure integer translation (``offset`` = (sx, sy):
    canvas pixel (x, y) shows FF's (x - x0 + sx, y - y0 + sy)), ``cv2.warpAffine`` when it is
    an affine map (``affine``, 2x3: FF pixel = ``affine @ (x - x0, y - y0, 1)``), else
    ``cv2.remap`` through ``map1``, ``map2``. A warp's pixels that FF does not show
    (``blank8``) are blanked afterwards, from ``zeros``; its table reads FF's pixel (0, 0)
    there, since ``cv2.remap`` is slow on pixels that read outside the image."""

    rect: Rect
    offset: tuple[int, int] | None
    affine: np.ndarray | None
    map1: np.ndarray
    map2: np.ndarray
    blank8: np.ndarray
    zeros: np.ndarray

    @property
    def shape(self) -> tuple[int, int, int]:
        x0, y0, x1, y1 = self.rect
        return (y1 - y0, x1 - x0, 3)

    def apply(self, ff: np.ndarray, out: np.ndarray | None) -> np.ndarray:
        """FF over its rect, as the stitcher composes it (black where FF does not show):
        a view of ``ff`` for a translation, else warped into ``out``."""
        x0, y0, x1, y1 = self.rect
        if self.offset is not None:
            sx, sy = self.offset
            return ff[sy : sy + y1 - y0, sx : sx + x1 - x0]
        if self.affine is not None:
            warped = cv2.warpAffine(
                ff,
                self.affine,
                (x1 - x0, y1 - y0),
                dst=out,
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
            )
        else:
            warped = cv2.remap(
                ff, self.map1, self.map2, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_CONSTANT
            )
        cv2.copyTo(self.zeros, self.blank8, warped)
        return warped


class RemapTile(NamedTuple):
    """One ``cv2.remap`` call of the DF warp: its tables and its canvas region."""

    map1: np.ndarray
    map2: np.ndarray
    region: Region


@dataclass(frozen=True, eq=False)
class SeamGrid:
    """The seam's working grid: ``box`` (whole cells from the overlap's top left corner; it
    may reach past the canvas) in cells of ``cell`` = (width, height) canvas pixels.
    ``allowed`` (rows, cols) marks the cells wholly inside the overlap; ``df_shows`` is 255
    on the box's pixels that DF shows, else 0; ``edges_x`` the canvas x of the left and of
    the right pixel of every cell column, in turn."""

    box: Rect
    cell: tuple[int, int]
    allowed: np.ndarray
    df_shows: np.ndarray
    edges_x: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.allowed.shape


@dataclass(frozen=True, eq=False)
class CompositingPlan:
    """What the stitcher does with every pixel of one model's internal canvas; see the module
    docstring. Made by :meth:`for_model`; its arrays are read-only."""

    layout: Layout
    #: The internal canvas, (height, width).
    shape: tuple[int, int]
    #: Each image's (width, height).
    image_sizes: dict[str, tuple[int, int]]
    #: (H, W) bool: where each image shows.
    ff_mask: np.ndarray
    df_mask: np.ndarray
    ff: FFWarp
    #: DF's tables (rect, map1, map2); its pixels that DF does not show read the two black
    #: rows the stitcher keeps below its copy of DF.
    df_table: tuple[Rect, np.ndarray, np.ndarray]
    #: The DF warp: its table only where DF shows (its ROI also spans FF-only and empty canvas).
    df_tiles: tuple[RemapTile, ...]
    #: Regions that neither a DF tile nor FF writes (zeroed in a frame composed afresh).
    unwritten: tuple[Region, ...]
    #: Pixels of FF's rect that FF does not show, (rows, cols), sorted by row.
    ff_holes: tuple[np.ndarray, np.ndarray]
    #: uint8 (H, W) masks: FF only, neither image, both (the overlap).
    ff_only8: np.ndarray
    neither8: np.ndarray
    overlap8: np.ndarray
    #: The overlap's bounding box, None without an overlap (then there is no seam or band).
    overlap: Rect | None
    seam: SeamGrid | None
    #: The blend band's columns: the overlap's, starting on the blender's grid.
    band_x: tuple[int, int]
    #: Column tile widths of the band narrower than the band itself.
    tile_widths: tuple[int, ...]
    #: Flat pixel indices into FF and DF of the overlap points the gain is measured at, None
    #: when there are too few.
    gain_samples: tuple[np.ndarray, np.ndarray] | None

    def __post_init__(self):
        _freeze(self)

    @classmethod
    def for_model(cls, model, blend_grid: int, seam_scale: float | None = None):
        """The plan of ``model`` (an :class:`~stitching.model.AlignmentModel`) for a blender
        whose band corners sit on multiples of ``blend_grid``; ``seam_scale``: the seam's
        working resolution along the seam (1/2, 1/4, ...; None: the largest keeping the
        overlap at most :data:`SEAM_COLUMNS` cells wide)."""
        if seam_scale is not None and not 0 < seam_scale <= 1:
            raise ValueError(f"seam_scale must be in (0, 1], got {seam_scale}")
        sizes = {n: tuple(model.image_size(n)) for n in ("ff", "df")}
        tables = {n: model.tables(n) for n in ("ff", "df")}
        full = {n: model.coverage_mask(n) for n in ("ff", "df")}
        layout = Layout.of(full["ff"], full["df"])
        ff_mask = layout.to_internal(full["ff"])
        df_mask = layout.to_internal(full["df"])
        internal = {
            n: layout.table_to_internal(t.roi, t.map1, t.map2, model.canvas_size)
            for n, t in tables.items()
        }
        df_table = _reading(internal["df"], df_mask, (0, sizes["df"][1]))
        ff = _ff_warp(_reading(internal["ff"], ff_mask, (0, 0)), ff_mask, sizes["ff"], layout)
        df_tiles = _remap_tiles(df_table, df_mask)
        overlap = ff_mask & df_mask
        box = _bounding_box(overlap)
        band_x = (box[0] // blend_grid * blend_grid, box[2]) if box else (0, 0)
        rect_mask = np.zeros_like(ff_mask)
        rect_mask[region(ff.rect)] = True
        return cls(
            layout=layout,
            shape=ff_mask.shape,
            image_sizes=sizes,
            ff_mask=ff_mask,
            df_mask=df_mask,
            ff=ff,
            df_table=df_table,
            df_tiles=df_tiles,
            unwritten=_unwritten(ff_mask, df_tiles),
            ff_holes=np.nonzero(rect_mask & ~ff_mask),  # row-major: sorted by row
            ff_only8=(ff_mask & ~df_mask).view(np.uint8),
            neither8=(~(ff_mask | df_mask)).view(np.uint8),
            overlap8=overlap.view(np.uint8),
            overlap=box,
            seam=_seam_grid(overlap, box, df_mask, seam_scale) if box else None,
            band_x=band_x,
            tile_widths=tuple(w for w in BAND_TILE_WIDTHS if w < band_x[1] - band_x[0]),
            gain_samples=_gain_samples(model, full["ff"] & full["df"], sizes),
        )


def _freeze(value) -> None:
    """Every array in ``value`` (a plan, its parts, tuples and dicts of them) read-only."""
    if isinstance(value, np.ndarray):
        value.flags.writeable = False
    elif isinstance(value, tuple | list):
        for item in value:
            _freeze(item)
    elif isinstance(value, dict):
        _freeze(tuple(value.values()))
    elif dataclasses.is_dataclass(value):
        _freeze(tuple(getattr(value, f.name) for f in dataclasses.fields(value)))


def _reading(table, mask: np.ndarray, pixel: tuple[int, int]):
    """The table with the pixels outside ``mask`` (canvas) reading image ``pixel``."""
    rect, map1, map2 = table
    outside = ~mask[region(rect)]
    map1 = map1.copy()
    map2 = map2.copy()
    map1[outside] = pixel
    map2[outside] = 0
    return rect, map1, map2


def _ff_warp(table, ff_mask: np.ndarray, size: tuple[int, int], layout: Layout) -> FFWarp:
    rect, map1, map2 = table
    shown = ff_mask[region(rect)]
    offset = _translation(map1, map2, shown, size) if layout.identity else None
    affine = None if offset else _affine(map1, map2, shown)
    blank8 = np.ascontiguousarray(~shown).view(np.uint8)
    zeros = np.zeros((0, 0, 3) if offset else (*shown.shape, 3), np.uint8)
    return FFWarp(rect, offset, affine, map1, map2, blank8, zeros)


def _translation(map1, map2, shown: np.ndarray, size) -> tuple[int, int] | None:
    """(sx, sy) when the table reads image pixel (x - x0 + sx, y - y0 + sy) wherever the
    image shows, all inside the image of ``size``; else None."""
    if np.any(map2[shown]):
        return None
    h, w = shown.shape
    ys, xs = np.nonzero(shown)
    sx = int(map1[ys[0], xs[0], 0]) - int(xs[0])
    sy = int(map1[ys[0], xs[0], 1]) - int(ys[0])
    gx = np.arange(w)[None, :] + sx
    gy = np.arange(h)[:, None] + sy
    same = (map1[..., 0] == gx) & (map1[..., 1] == gy)
    iw, ih = size
    if not same[shown].all() or sx < 0 or sy < 0 or sx + w > iw or sy + h > ih:
        return None
    return sx, sy


def _affine(map1, map2, shown: np.ndarray) -> np.ndarray | None:
    """The 2x3 matrix ``M`` with image pixel = ``M @ (x - x0, y - y0, 1)`` when the table
    is an affine map to within its fixed-point steps (1/32 px), else None."""
    ys, xs = np.nonzero(shown)
    if len(xs) < 3:
        return None
    frac = map2[ys, xs].astype(np.int64)
    target = np.c_[
        map1[ys, xs, 0] + (frac & (TABLE_STEPS - 1)) / TABLE_STEPS,
        map1[ys, xs, 1] + (frac >> TABLE_BITS) / TABLE_STEPS,
    ]
    design = np.c_[xs, ys, np.ones(len(xs))]
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    if np.abs(design @ coef - target).max() > AFFINE_TOLERANCE_PX:
        return None
    return np.ascontiguousarray(coef.T)


def _remap_tiles(table, mask: np.ndarray) -> tuple[RemapTile, ...]:
    """The table cut into rectangles that cover the pixels of ``mask`` (canvas) in it."""
    rect, map1, map2 = table
    x0, y0 = rect[:2]
    tiles = []
    for tx0, ty0, tx1, ty1 in cover(mask[region(rect)], REMAP_TILE_OVERHEAD_PX):
        in_table = region((tx0, ty0, tx1, ty1))
        on_canvas = region((x0 + tx0, y0 + ty0, x0 + tx1, y0 + ty1))
        tiles.append(RemapTile(map1[in_table], map2[in_table], on_canvas))
    return tuple(tiles)


def _unwritten(ff_mask: np.ndarray, df_tiles) -> tuple[Region, ...]:
    """Not capped at REMAP_MAX_ROWS (that suits remap, not a fill): fewer, taller ones."""
    written = ff_mask.copy()
    for tile in df_tiles:
        written[tile.region] = True
    return tuple(
        region(rect) for rect in cover(~written, REMAP_TILE_OVERHEAD_PX, max_rows=ff_mask.shape[0])
    )


def _bounding_box(mask: np.ndarray) -> Rect | None:
    if not mask.any():
        return None
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def _seam_grid(overlap: np.ndarray, box: Rect, df_mask: np.ndarray, seam_scale) -> SeamGrid:
    height, width = overlap.shape
    ox0, oy0, ox1, oy1 = box
    if seam_scale is None:
        cell_w = _pow2_at_least((ox1 - ox0) / SEAM_COLUMNS)
    else:
        cell_w = _pow2_at_least(1.0 / seam_scale)
    cell_h = max(1, cell_w // 2)
    rows = -(-(oy1 - oy0) // cell_h)
    cols = -(-(ox1 - ox0) // cell_w)
    bh, bw = rows * cell_h, cols * cell_w
    # 255 where DF shows in the seam box: elsewhere its grey is 0, not whatever the canvas
    # holds there before FF is composed (the last frame's FF, or nothing yet).
    df_shows = np.zeros((bh, bw), np.uint8)
    inside = df_mask[oy0 : oy0 + bh, ox0 : ox0 + bw]
    df_shows[: inside.shape[0], : inside.shape[1]] = np.where(inside, 255, 0)
    share = np.zeros((bh, bw), np.float32)
    ih = min(oy0 + bh, height) - oy0
    iw = min(ox0 + bw, width) - ox0
    share[:ih, :iw] = overlap[oy0 : oy0 + ih, ox0 : ox0 + iw]
    allowed = cv2.resize(share, (cols, rows), interpolation=cv2.INTER_AREA) > 0.999
    i = np.arange(cols)
    edges_x = np.stack([ox0 + i * cell_w, ox0 + (i + 1) * cell_w - 1], axis=1).ravel()
    return SeamGrid((ox0, oy0, ox0 + bw, oy0 + bh), (cell_w, cell_h), allowed, df_shows, edges_x)


def _gain_samples(model, overlap: np.ndarray, sizes) -> tuple[np.ndarray, np.ndarray] | None:
    """Flat pixel indices of both images at about :data:`GAIN_SAMPLES` points inside the
    ``overlap`` (model canvas), away from its edges."""
    if not overlap.any():
        return None
    inner = cv2.erode(overlap.view(np.uint8), np.ones((5, 5), np.uint8)) > 0
    if not inner.any():
        inner = overlap
    step = max(1, int(np.sqrt(np.count_nonzero(inner) / GAIN_SAMPLES)))
    grid = np.zeros_like(inner)
    grid[::step, ::step] = True
    ys, xs = np.nonzero(inner & grid)
    points = {}
    for n in ("ff", "df"):
        mx, my = model.float_maps(n)
        px = np.rint(mx[ys, xs]).astype(np.int64)
        py = np.rint(my[ys, xs]).astype(np.int64)
        w, h = sizes[n]
        points[n] = (px, py, (px >= 0) & (py >= 0) & (px < w) & (py < h))
    ok = points["ff"][2] & points["df"][2]
    if np.count_nonzero(ok) < 32:
        return None
    ff_index, df_index = (points[n][1][ok] * sizes[n][0] + points[n][0][ok] for n in ("ff", "df"))
    return ff_index, df_index
