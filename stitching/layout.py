"""The compositor's canvas orientation: FF above DF.

The compositor works on an *internal* canvas where FF lies above DF, so that the overlap is a
horizontal band and the seam runs from its left edge to its right edge. A model whose DF lies
below FF uses its canvas as it is; one whose DF lies above, left or right of FF is flipped
(rows reversed) and/or transposed (rows and columns swapped) onto the internal canvas through
its remap tables, and the composed frame is turned back.

Rectangles are ``(x0, y0, x1, y1)`` canvas pixels, end exclusive, here as everywhere in the
stitcher.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: ``(x0, y0, x1, y1)`` pixels, end exclusive.
Rect = tuple[int, int, int, int]


def intersection(a: Rect, b: Rect) -> Rect:
    """The rectangle both ``a`` and ``b`` cover (empty: x1 <= x0 or y1 <= y0)."""
    return max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])


@dataclass(frozen=True)
class Layout:
    """How the internal canvas (FF above DF) relates to the model's canvas: internal =
    flip(transpose(model)), each step only when set."""

    transpose: bool
    flip: bool

    @classmethod
    def of(cls, ff_mask: np.ndarray, df_mask: np.ndarray) -> Layout:
        """The layout that puts FF above DF, from where the two images' canvas masks lie:
        along the axis on which their centroids lie furthest apart."""
        ys, xs = np.nonzero(ff_mask)
        yd, xd = np.nonzero(df_mask)
        dy = yd.mean() - ys.mean()
        dx = xd.mean() - xs.mean()
        if abs(dy) >= abs(dx):
            return cls(False, dy < 0)
        return cls(True, dx < 0)

    @property
    def identity(self) -> bool:
        return not (self.transpose or self.flip)

    def to_internal(self, a: np.ndarray) -> np.ndarray:
        """A per-canvas-pixel array (H, W, ...) in internal orientation."""
        if self.transpose:
            a = np.swapaxes(a, 0, 1)
        if self.flip:
            a = a[::-1]
        return np.ascontiguousarray(a)

    def to_model(self, a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Internal -> model orientation, into ``out`` if given. uint8 images go through
        OpenCV's rotate, transpose and flip: one pass over the frame, where numpy's strided
        copy is many times slower."""
        if a.dtype == np.uint8 and a.ndim == 3:
            if self.flip and self.transpose:
                return cv2.rotate(a, cv2.ROTATE_90_CLOCKWISE, dst=out)
            if self.transpose:
                return cv2.transpose(a, dst=out)
            if self.flip:
                return cv2.flip(a, 0, dst=out)
        if self.flip:
            a = a[::-1]
        if self.transpose:
            a = np.swapaxes(a, 0, 1)
        a = np.ascontiguousarray(a)
        if out is not None:
            np.copyto(out, a)
            return out
        return a

    def rect_to_model(self, rect: Rect, internal_height: int) -> Rect:
        """An internal rectangle in model canvas coordinates."""
        x0, y0, x1, y1 = (int(v) for v in rect)
        if self.flip:
            y0, y1 = internal_height - y1, internal_height - y0
        if self.transpose:
            x0, y0, x1, y1 = y0, x0, y1, x1
        return x0, y0, x1, y1

    def table_to_internal(
        self, roi: Rect, map1: np.ndarray, map2: np.ndarray, canvas_size: tuple[int, int]
    ) -> tuple[Rect, np.ndarray, np.ndarray]:
        """Fixed-point remap tables (``roi`` on a model canvas of ``canvas_size`` = (width,
        height), ``map1``, ``map2`` as ``cv2.convertMaps`` makes them) in internal
        orientation: (roi, map1, map2), C-contiguous."""
        x0, y0, x1, y1 = roi
        height = canvas_size[1]
        if self.transpose:
            x0, y0, x1, y1 = y0, x0, y1, x1
            map1 = np.swapaxes(map1, 0, 1)
            map2 = map2.T
            height = canvas_size[0]
        if self.flip:
            y0, y1 = height - y1, height - y0
            map1 = map1[::-1]
            map2 = map2[::-1]
        return (x0, y0, x1, y1), np.ascontiguousarray(map1), np.ascontiguousarray(map2)
