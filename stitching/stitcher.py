"""Per-frame compositing (docs/design.md steps 8-10): one FDF frame from an FF and a DF frame.

A row of stages, as in OpenCV's stitching pipeline, each behind one small interface
(:mod:`stitching.stages`) and passed in, with defaults:

1. exposure -- an :class:`~stitching.stages.ExposureCompensator` scales DF to FF's
   brightness, measured at fixed overlap points;
2. warp -- DF is remapped over the canvas pixels it shows, in tiles; FF is copied (its table
   is a pure translation in the default mode), warped affinely or remapped;
3. seam -- a :class:`~stitching.stages.SeamFinder` finds the seam on the overlap at its
   working resolution;
4. compose -- FF is written above the blend band (and where only FF shows);
5. blend -- a :class:`~stitching.stages.Blender` blends the band: the rows from the seam's
   top minus the blend radius to its bottom plus the radius, over the overlap's columns.
   Outside the band the output is exactly the warped images (DF after gain).

Everything that does not change per frame is the model's :class:`~stitching.plan.
CompositingPlan`, made once (it works on a canvas where FF is above DF; other layouts are
transposed or flipped through the remap tables, and the output back). Rectangles are
``(x0, y0, x1, y1)``, end exclusive.
"""

from __future__ import annotations

import functools
import itertools
import time

import cv2
import numpy as np

from .blend import FIXED_BITS, FIXED_STEPS, MultiBandBlender
from .errors import FrameSizeError
from .exposure import GainCompensator
from .layout import Rect, intersection
from .plan import CompositingPlan
from .seam import DPSeamFinder
from .stages import Blender, ExposureCompensator, SeamFinderFactory
from .tiling import band_tiles

STAGES = ("exposure", "warp", "seam", "compose", "blend", "output")
DEFAULT_TEMPORAL_WEIGHT = 0.5
#: Multi-band levels: 3 give a transition of about 2 x 23 px, enough to hide the gain residue
#: and small misalignment once gains are compensated; each level more doubles the band.
DEFAULT_BANDS = 3
#: Blend tiling: the fixed cost of one more tile, in pixels of band area.
TILE_OVERHEAD_PX = 5000


class _Workspace:
    """The arrays a stitcher works in frame after frame, allocated once for its plan."""

    def __init__(self, plan: CompositingPlan):
        height, width = plan.shape
        self.canvas = np.zeros((height, width, 3), np.uint8)
        self.frame = self.canvas.view()  # what stitch(copy=False) returns
        self.frame.flags.writeable = False
        # DF after gain, with two black rows below it that DF's table reads where DF shows
        # nothing (cv2.remap is slow on pixels that read outside the image).
        dw, dh = plan.image_sizes["df"]
        self.df_source = np.zeros((dh + 2, dw, 3), np.uint8)
        self.df_image = self.df_source[:dh]
        self.ff = None if plan.ff.offset else np.zeros(plan.ff.shape, np.uint8)
        if plan.seam is None:
            return
        x0, y0, x1, y1 = plan.seam.box
        self.grey_ff = np.zeros((y1 - y0, x1 - x0), np.uint8)
        self.grey_df = np.zeros((y1 - y0, x1 - x0), np.uint8)
        band_width = plan.band_x[1] - plan.band_x[0]
        # FF - DF on the overlap in 1/FIXED_STEPS grey levels, 0 elsewhere (never written).
        self.difference = np.zeros((height, band_width, 3), np.int16)
        self.take_ff = np.zeros((height, band_width), bool)  # the band's "above the seam"
        self.zeros = np.zeros((height, band_width, 3), np.uint8)
        self.rows = np.arange(height)[:, None]
        self.cols = np.arange(width)


class Stitcher:
    """Stitches FF + DF frames into FDF frames with a fixed :class:`AlignmentModel`.

    The stages (see the module docstring): ``compensator`` (default
    :class:`~stitching.exposure.GainCompensator` with ``gain_smoothing``, the weight of each
    new gain estimate; ``exposure=False`` turns the stage off), ``seam_finder`` (a factory
    called with the model's seam working grid; default :class:`~stitching.seam.DPSeamFinder`
    with ``temporal``, which switches eq. 14, the seam's temporal propagation, on or off,
    ``temporal_weight``, its penalty per working-grid row of distance to the previous seam,
    and ``difference_weight`` > 0, which adds a colour-difference term to the seam cost, not
    in the paper) and ``blender`` (default :class:`~stitching.blend.MultiBandBlender` with
    ``bands`` levels). ``seam_scale`` is the seam's working resolution along the seam (1/2,
    1/4, ...; default: the largest keeping the overlap at most 100 cells wide); rows are
    sampled twice as finely.

    After each :meth:`stitch`: :attr:`seam_mask`, :attr:`band` (the blended rectangle;
    outside it the frame is exactly the warped images) and :attr:`timings` (seconds per
    stage).
    """

    def __init__(
        self,
        model,
        temporal: bool = True,
        *,
        temporal_weight: float = DEFAULT_TEMPORAL_WEIGHT,
        bands: int | None = None,
        seam_scale: float | None = None,
        gain_smoothing: float = 0.1,
        exposure: bool = True,
        difference_weight: float = 0.0,
        blender: Blender | None = None,
        compensator: ExposureCompensator | None = None,
        seam_finder: SeamFinderFactory | None = None,
    ):
        self.model = model
        self.blender = blender or MultiBandBlender(bands or DEFAULT_BANDS)
        self.compensator = (compensator or GainCompensator(gain_smoothing)) if exposure else None
        self.plan = CompositingPlan.for_model(model, self.blender.grid, seam_scale)
        if seam_finder is None:
            seam_finder = functools.partial(
                DPSeamFinder,
                temporal_weight=temporal_weight if temporal else 0.0,
                difference_weight=difference_weight,
            )
        self.seam_finder = seam_finder(self.plan.seam.allowed) if self.plan.seam else None
        self._work = _Workspace(self.plan)
        height, width = self.plan.shape
        self._seam_rows = np.full(width, height, np.int64)
        #: The last frame's blended band on the model's canvas; outside it the frame is
        #: exactly the warped images (FF above the seam, DF below, after gain).
        self.band: Rect = (0, 0, 0, 0)
        self.timings: dict[str, float] = dict.fromkeys(STAGES, 0.0)

    def reset(self) -> None:
        """Forget the previous seam and the gain history (e.g. after a cut in the video)."""
        if self.seam_finder is not None:
            self.seam_finder.reset()
        if self.compensator is not None:
            self.compensator.reset()

    def stitch(
        self, ff: np.ndarray, df: np.ndarray, out: np.ndarray | None = None, *, copy: bool = True
    ) -> np.ndarray:
        """The (height, width, 3) uint8 FDF frame of one FF and one DF frame (BGR uint8).

        Raises :class:`FrameSizeError` if a frame does not have the size of the model's image.
        ``out`` (a C-contiguous (height, width, 3) uint8 array) receives the frame instead of a
        new array; either way the frame is composed straight into it, not copied.
        ``copy=False`` (without ``out``) may return the stitcher's own frame, read-only and
        rewritten by the next call: one frame copy less, for a caller that only reads it.
        """
        ff = self._check(ff, "ff")
        df = self._check(df, "df")
        clock = time.perf_counter
        ends = [clock()]  # the start, then the end of each stage in turn
        canvas = self._canvas(out, copy)
        self._compensate_exposure(ff, df)
        ends.append(clock())
        ff_warped = self._warp(ff, canvas)
        ends.append(clock())
        seam_rows = self._find_seam(ff_warped, canvas)
        ends.append(clock())
        band = self._band(seam_rows)
        _, band_top, _, band_bottom = band
        self._compose_ff(ff_warped, canvas, band_top)
        ends.append(clock())
        if band_bottom > band_top:
            self._blend(ff_warped, canvas, seam_rows, band)
        self.band = self.plan.layout.rect_to_model(band, self.plan.shape[0])
        ends.append(clock())
        frame = self._output(canvas, out)
        ends.append(clock())
        for stage, (start, end) in zip(STAGES, itertools.pairwise(ends), strict=True):
            self.timings[stage] = end - start
        return frame

    # ----------------------------------------------------------------- results
    @property
    def seam(self) -> np.ndarray:
        """(width,) per internal column: the first row that takes DF in the overlap."""
        return self._seam_rows

    @property
    def seam_mask(self) -> np.ndarray:
        """(height, width) bool on the model's canvas: True where the last frame takes FF."""
        plan = self.plan
        rows = np.arange(plan.shape[0])[:, None]
        internal = plan.ff_mask & (~plan.df_mask | (rows < self.seam[None, :]))
        return plan.layout.to_model(internal)

    def warped(self, name: str, image: np.ndarray) -> np.ndarray:
        """``image`` warped onto the model's canvas exactly as the stitcher composes it
        (DF with the current gains applied)."""
        if name == "df":
            if self.compensator is not None:
                image = self.compensator.apply(image)
            return self.model.warp(name, image)
        plan = self.plan
        x0, y0, x1, y1 = plan.ff.rect
        internal = np.zeros(plan.shape + image.shape[2:], image.dtype)
        internal[y0:y1, x0:x1] = plan.ff.apply(self._check(image, "ff"), self._work.ff)
        internal[~plan.ff_mask] = 0
        return plan.layout.to_model(internal)

    # ----------------------------------------------------------------- stages
    def _check(self, image, name: str) -> np.ndarray:
        w, h = self.plan.image_sizes[name]
        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3:
            shape = getattr(image, "shape", None)
            raise FrameSizeError(
                f"{name.upper()} frame must be an (height, width, 3) BGR uint8 array, got "
                f"{type(image).__name__} of shape {shape}"
            )
        if image.shape[:2] != (h, w):
            raise FrameSizeError(
                f"{name.upper()} frame is {image.shape[1]}x{image.shape[0]} but the alignment "
                f"model was made for {w}x{h}: resize the frames to {w}x{h} or realign"
            )
        if image.dtype != np.uint8:
            raise FrameSizeError(f"{name.upper()} frame has dtype {image.dtype}, expected uint8")
        return image if image.flags.c_contiguous else np.ascontiguousarray(image)

    def _canvas(self, out: np.ndarray | None, copy: bool) -> np.ndarray:
        """Where this frame is composed: on the model's orientation, straight into ``out`` or a
        new array (only its unwritten pixels zeroed, far less than copying a whole frame), or
        the stitcher's own frame for ``copy=False``; otherwise the stitcher's internal canvas."""
        own = self._work.canvas
        if not self.plan.layout.identity or (out is None and not copy):
            return own
        if out is None:
            canvas = np.empty(own.shape, np.uint8)
        elif out.shape != own.shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(
                f"out must be a C-contiguous {own.shape} uint8 array, got {out.dtype} {out.shape}"
            )
        else:
            canvas = out
        for unwritten in self.plan.unwritten:
            canvas[unwritten] = 0
        return canvas

    def _compensate_exposure(self, ff: np.ndarray, df: np.ndarray) -> None:
        """DF, after gain, into the DF warp's source image."""
        image = self._work.df_image
        samples = self.plan.gain_samples
        if self.compensator is not None and samples is not None:
            ff_index, df_index = samples
            self.compensator.update(ff.reshape(-1, 3)[ff_index], df.reshape(-1, 3)[df_index])
            df = self.compensator.apply(df, out=image)
        if df is not image:
            np.copyto(image, df)

    def _warp(self, ff: np.ndarray, canvas: np.ndarray) -> np.ndarray:
        """DF remapped into ``canvas``; returns FF warped over its rect."""
        source = self._work.df_source
        for map1, map2, region in self.plan.df_tiles:
            dst = canvas[region]
            cv2.remap(source, map1, map2, cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_CONSTANT)
        return self.plan.ff.apply(ff, self._work.ff)

    def _find_seam(self, ff_warped: np.ndarray, canvas: np.ndarray) -> np.ndarray:
        """Per internal canvas column, the first row that does not take FF (in the overlap)."""
        work, grid = self._work, self.plan.seam
        if self.seam_finder is None:
            return self._seam_rows
        height, width = self.plan.shape
        x0, y0, x1, y1 = grid.box
        # FF's grey over the part of the box within FF's rect, DF's within the canvas.
        fx0, fy0 = self.plan.ff.rect[:2]
        ax0, ay0, ax1, ay1 = intersection(grid.box, self.plan.ff.rect)
        cv2.cvtColor(
            ff_warped[ay0 - fy0 : ay1 - fy0, ax0 - fx0 : ax1 - fx0],
            cv2.COLOR_BGR2GRAY,
            dst=work.grey_ff[ay0 - y0 : ay1 - y0, ax0 - x0 : ax1 - x0],
        )
        cx1, cy1 = min(x1, width), min(y1, height)
        cv2.cvtColor(
            canvas[y0:cy1, x0:cx1], cv2.COLOR_BGR2GRAY, dst=work.grey_df[: cy1 - y0, : cx1 - x0]
        )
        cv2.bitwise_and(work.grey_df, grid.df_shows, dst=work.grey_df)
        rows, cols = grid.shape
        ff_cells, df_cells = (
            cv2.resize(grey, (cols, rows), interpolation=cv2.INTER_AREA).astype(np.float32)
            for grey in (work.grey_ff, work.grey_df)
        )
        path = self.seam_finder.find(ff_cells, df_cells)
        # Boundary: rows above the middle of the seam's working cell take FF. In each working
        # column the boundary goes from the entry row (left edge) to the exit row (right edge).
        cell_h = grid.cell[1]
        ys = np.stack([path.entry, path.exit], axis=1).ravel() * cell_h + (y0 + cell_h / 2)
        self._seam_rows = np.ceil(np.interp(work.cols, grid.edges_x, ys)).astype(np.int64)
        return self._seam_rows

    def _band(self, seam_rows: np.ndarray) -> Rect:
        """The rows the blend can change, from the seam's top minus the blend radius (on the
        blender's grid) to its bottom plus the radius, over the band's columns (an empty
        rectangle at the canvas's bottom without an overlap)."""
        height = self.plan.shape[0]
        if self.plan.overlap is None:
            return (0, height, 0, height)
        radius, grid = self.blender.radius, self.blender.grid
        x0, x1 = self.plan.band_x
        seam = seam_rows[x0:x1]
        y0 = max(0, (int(seam.min()) - radius) // grid * grid)
        y1 = min(height, int(seam.max()) + radius)
        return (x0, y0, x1, y1)

    def _compose_ff(self, ff_warped: np.ndarray, canvas: np.ndarray, band_y0: int) -> None:
        """FF above the band (whole rows of its rect, except the few pixels of the rect that
        FF does not show) and the FF-only pixels from the band down."""
        x0, y0, x1, y1 = self.plan.ff.rect
        top = min(max(band_y0, y0), y1)
        if top > y0:
            hole_ys, hole_xs = self.plan.ff_holes
            n = int(np.searchsorted(hole_ys, top))
            keep = canvas[hole_ys[:n], hole_xs[:n]]
            canvas[y0:top, x0:x1] = ff_warped[: top - y0]
            canvas[hole_ys[:n], hole_xs[:n]] = keep
        if y1 > top:
            cv2.copyTo(
                ff_warped[top - y0 :], self.plan.ff_only8[top:y1, x0:x1], canvas[top:y1, x0:x1]
            )

    def _blend(self, ff_warped: np.ndarray, canvas: np.ndarray, seam_rows, band: Rect) -> None:
        """The multi-band blend of ``band`` in ``canvas``: the hard composite, then the
        blender's correction tile by tile."""
        plan, work = self.plan, self._work
        bx0, by0, bx1, by1 = band
        np.less(work.rows[by0:by1], seam_rows[None, bx0:bx1], out=work.take_ff[by0:by1])
        self._hard_composite(ff_warped, canvas, band)
        tiles = band_tiles(
            seam_rows,
            band,
            self.blender.radius,
            self.blender.grid,
            plan.tile_widths,
            TILE_OVERHEAD_PX,
        )
        for x0, y0, x1, y1, cx0, cx1 in tiles:
            # The correction is computed on the tile plus a blend radius of context on each
            # side (same pyramid grid as one big box) and added on the tile's own columns.
            context = (slice(y0, y1), slice(cx0 - bx0, cx1 - bx0))
            correction = self.blender.correction(work.difference[context], work.take_ff[context])
            dst = canvas[y0:y1, x0:x1]
            cv2.addWeighted(
                dst,
                1.0,
                correction[:, x0 - cx0 : x1 - cx0],
                1 / FIXED_STEPS,
                0.0,
                dst=dst,
                dtype=cv2.CV_8U,
            )
        cv2.copyTo(
            work.zeros[: by1 - by0], plan.neither8[by0:by1, bx0:bx1], canvas[by0:by1, bx0:bx1]
        )

    def _hard_composite(self, ff_warped: np.ndarray, canvas: np.ndarray, band: Rect) -> None:
        """Within the band, FF - DF on the overlap into the workspace's difference (the canvas
        still holds DF there), then FF above the seam into the canvas, except the few pixels
        of FF's rect that FF does not show (kept as they are)."""
        plan, work = self.plan, self._work
        bx0, by0 = band[:2]
        fx0, fy0 = plan.ff.rect[:2]
        x0, y0, x1, y1 = intersection(band, plan.ff.rect)
        if x1 <= x0 or y1 <= y0:
            return
        ff_part = ff_warped[y0 - fy0 : y1 - fy0, x0 - fx0 : x1 - fx0]
        canvas_part = canvas[y0:y1, x0:x1]
        in_band = (slice(y0, y1), slice(x0 - bx0, x1 - bx0))
        difference = work.difference[in_band]
        cv2.subtract(
            ff_part, canvas_part, dst=difference, mask=plan.overlap8[y0:y1, x0:x1], dtype=cv2.CV_16S
        )
        np.left_shift(difference, FIXED_BITS, out=difference)
        hole_ys, hole_xs = plan.ff_holes
        i0, i1 = np.searchsorted(hole_ys, (y0, y1))
        hole_ys, hole_xs = hole_ys[i0:i1], hole_xs[i0:i1]
        inside = (hole_xs >= x0) & (hole_xs < x1)
        hole_ys, hole_xs = hole_ys[inside], hole_xs[inside]
        keep = canvas[hole_ys, hole_xs]
        cv2.copyTo(ff_part, work.take_ff[in_band].view(np.uint8), canvas_part)
        canvas[hole_ys, hole_xs] = keep

    def _output(self, canvas: np.ndarray, out: np.ndarray | None) -> np.ndarray:
        """The frame on the model's canvas: ``canvas`` itself when it is, else turned."""
        work = self._work
        if canvas is not work.canvas:
            return canvas
        if self.plan.layout.identity:
            return work.frame
        return self.plan.layout.to_model(canvas, out)
