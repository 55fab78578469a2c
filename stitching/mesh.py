"""A piecewise-affine mesh warp: where a regular grid of image vertices lands on the canvas.

Every warp model (global homography, Moving DLT, the integrated multi-homography warp) is
reduced to this one representation: vertices on a square grid of ``step`` pixels over the
image, each with its canvas position; inside each grid cell the two triangles are mapped
affinely. The forward map (image -> canvas, for ``map_points``) is barycentric interpolation;
the inverse map (canvas -> image, for ``cv2.remap``) is built by rasterising the canvas
triangles once, so the per-frame cost never depends on how the warp was found.
With ``step`` = 8 px the piecewise-affine error of a smooth lens mapping is far below 0.1 px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Fixed-point bits of the vertex coordinates handed to the rasteriser.
_SHIFT = 4


@dataclass(frozen=True)
class MeshWarp:
    """``vertices[r, c]`` is the canvas position of image point (-0.5 + c*step, -0.5 + r*step).

    ``image_size`` is (width, height) in pixels; pixel centres are at integer coordinates, so
    the image domain is [-0.5, width - 0.5] x [-0.5, height - 0.5]. The grid covers it.
    """

    image_size: tuple[int, int]
    step: float
    vertices: np.ndarray  # (rows, cols, 2) float64 canvas pixels

    @staticmethod
    def grid(image_size: tuple[int, int], step: float) -> np.ndarray:
        """(rows, cols, 2) image coordinates of the vertices of a grid covering the image."""
        w, h = image_size
        cols = int(np.ceil(w / step)) + 1
        rows = int(np.ceil(h / step)) + 1
        xs = -0.5 + step * np.arange(cols)
        ys = -0.5 + step * np.arange(rows)
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx, gy], axis=-1)

    @classmethod
    def from_function(cls, image_size, step, mapping) -> MeshWarp:
        """Sample ``mapping`` ((N, 2) image points -> (N, 2) canvas points) at the vertices."""
        g = cls.grid(image_size, step)
        return cls(tuple(image_size), float(step), mapping(g.reshape(-1, 2)).reshape(g.shape))

    def translated(self, offset: np.ndarray) -> MeshWarp:
        return MeshWarp(self.image_size, self.step, self.vertices + np.asarray(offset, float))

    def for_image(self, image_size: tuple[int, int], scale: float, canvas_scale: float):
        """This warp for the image scaled by ``scale`` to ``image_size``, onto the canvas scaled
        by ``canvas_scale`` (pixel-edge convention: p -> (p + 0.5) * scale - 0.5 in both). When
        the new height is not exactly ``scale`` times the old one, the grid gains or loses its
        last row (extrapolated linearly from the two before it)."""
        step = self.step * scale
        vertices = (self.vertices + 0.5) * canvas_scale - 0.5
        rows, cols = self.grid(image_size, step).shape[:2]
        while vertices.shape[0] < rows:
            vertices = np.concatenate([vertices, 2 * vertices[-1:] - vertices[-2:-1]], axis=0)
        while vertices.shape[1] < cols:
            vertices = np.concatenate([vertices, 2 * vertices[:, -1:] - vertices[:, -2:-1]], 1)
        return MeshWarp(tuple(image_size), float(step), vertices[:rows, :cols].copy())

    def _locate(self, points: np.ndarray):
        """Cell indices, in-cell coordinates (a, b) in [0, 1] and the inside-domain mask."""
        w, h = self.image_size
        x = points[:, 0] + 0.5
        y = points[:, 1] + 0.5
        inside = (x >= 0) & (x <= w) & (y >= 0) & (y <= h)
        rows, cols = self.vertices.shape[:2]
        fx = np.where(inside, x, 0) / self.step
        fy = np.where(inside, y, 0) / self.step
        c = np.clip(np.floor(fx).astype(int), 0, cols - 2)
        r = np.clip(np.floor(fy).astype(int), 0, rows - 2)
        return r, c, fx - c, fy - r, inside

    def map_points(self, points: np.ndarray) -> np.ndarray:
        """Canvas positions of (N, 2) image points; NaN rows outside the image domain."""
        points = np.asarray(points, float).reshape(-1, 2)
        r, c, a, b, inside = self._locate(points)
        v = self.vertices
        v00, v01, v10, v11 = v[r, c], v[r, c + 1], v[r + 1, c], v[r + 1, c + 1]
        lower = (a + b) <= 1.0
        a_, b_ = a[:, None], b[:, None]
        first = v00 + a_ * (v01 - v00) + b_ * (v10 - v00)
        second = v11 + (1 - a_) * (v10 - v11) + (1 - b_) * (v01 - v11)
        out = np.where(lower[:, None], first, second)
        out[~inside] = np.nan
        return out

    def jacobians(self, points: np.ndarray) -> np.ndarray:
        """(N, 2, 2) Jacobians d(canvas)/d(image) of the affine piece holding each point."""
        points = np.asarray(points, float).reshape(-1, 2)
        r, c, a, b, inside = self._locate(points)
        v = self.vertices
        v00, v01, v10, v11 = v[r, c], v[r, c + 1], v[r + 1, c], v[r + 1, c + 1]
        lower = ((a + b) <= 1.0)[:, None]
        d_dx = np.where(lower, v01 - v00, v11 - v10) / self.step
        d_dy = np.where(lower, v10 - v00, v11 - v01) / self.step
        jac = np.stack([d_dx, d_dy], axis=2)
        jac[~inside] = np.nan
        return jac

    def triangles(self):
        """Canvas (T, 3, 2) and image (T, 3, 2) triangles of the mesh, two per cell."""
        v = self.vertices
        g = self.grid(self.image_size, self.step)

        def split(a):
            lower = np.stack([a[:-1, :-1], a[:-1, 1:], a[1:, :-1]], axis=2)
            upper = np.stack([a[1:, 1:], a[1:, :-1], a[:-1, 1:]], axis=2)
            return np.concatenate([lower.reshape(-1, 3, 2), upper.reshape(-1, 3, 2)])

        return split(v), split(g)

    def forward_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Float32 (H, W) ``map_x, map_y`` of the image: where each of its pixels lands on the
        canvas (-10 where the warp has no finite image)."""
        w, h = self.image_size
        rows, cols = self.vertices.shape[:2]
        # The pixel grid is separable: a pixel's cell and in-cell coordinates are its column's
        # and its row's (the piecewise-linear map of map_points, without a gather per pixel).
        fx, fy = ((np.arange(n) + 0.5) / self.step for n in (w, h))
        c = np.clip(np.floor(fx).astype(int), 0, cols - 2)
        r = np.clip(np.floor(fy).astype(int), 0, rows - 2)
        a = (fx - c).astype(np.float32)[None, :, None]
        b = (fy - r).astype(np.float32)[:, None, None]
        v = self.vertices.astype(np.float32)
        top, bottom = v[r], v[r + 1]
        v00, v01, v10, v11 = top[:, c], top[:, c + 1], bottom[:, c], bottom[:, c + 1]
        first = v00 + a * (v01 - v00) + b * (v10 - v00)
        second = v11 + (1 - a) * (v10 - v11) + (1 - b) * (v01 - v11)
        pos = np.where(a + b <= 1.0, first, second)
        pos = np.nan_to_num(pos, nan=-10.0, posinf=-10.0, neginf=-10.0)
        return np.ascontiguousarray(pos[..., 0]), np.ascontiguousarray(pos[..., 1])

    def inverse_maps(
        self, canvas_size: tuple[int, int], source_valid: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Float32 (H, W) ``map_x, map_y`` for ``cv2.remap``: the image pixel each canvas pixel
        shows, -1 where no triangle covers it. Triangles whose three image vertices all lie
        outside ``source_valid`` (e.g. the black surround of a fisheye) are skipped."""
        width, height = canvas_size
        canvas_tri, image_tri = self.triangles()
        keep = np.isfinite(canvas_tri).all(axis=(1, 2))
        if source_valid is not None:
            keep &= _touches_mask(image_tri, source_valid, self.step)
        canvas_tri, image_tri = canvas_tri[keep], image_tri[keep]
        ones = np.ones((len(canvas_tri), 1, 3))
        C = np.concatenate([canvas_tri.transpose(0, 2, 1), ones], axis=1)
        det = np.linalg.det(C)
        good = np.abs(det) > 1e-9
        canvas_tri, image_tri, C = canvas_tri[good], image_tri[good], C[good]
        affine = image_tri.transpose(0, 2, 1) @ np.linalg.inv(C)  # (T, 2, 3) canvas -> image
        if len(affine) == 0:
            return tuple(np.full((height, width), -1.0, np.float32) for _ in "xy")
        labels = np.full((height, width), -1, np.int32)
        fixed = np.round(canvas_tri * (1 << _SHIFT)).astype(np.int32)
        lo = fixed.min(axis=1) >> _SHIFT
        hi = fixed.max(axis=1) >> _SHIFT
        visible = (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < width) & (lo[:, 1] < height)
        shown = np.flatnonzero(visible)
        for t, corners in zip(shown.tolist(), fixed[shown], strict=True):
            cv2.fillConvexPoly(labels, corners, t, lineType=cv2.LINE_8, shift=_SHIFT)
        # Over the whole canvas (label -1 reads the last triangle, then is masked): one
        # gather per coefficient, no scatter of the covered pixels.
        a = affine.reshape(-1, 6).T
        xs, ys = np.arange(width)[None, :], np.arange(height)[:, None]
        covered = labels >= 0
        map_x = np.where(covered, a[0][labels] * xs + a[1][labels] * ys + a[2][labels], -1.0)
        map_y = np.where(covered, a[3][labels] * xs + a[4][labels] * ys + a[5][labels], -1.0)
        return map_x.astype(np.float32), map_y.astype(np.float32)


def _touches_mask(image_tri: np.ndarray, mask: np.ndarray, step: float) -> np.ndarray:
    """Triangles with a vertex within one cell of a True pixel of ``mask``."""
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=int(step) + 1)
    h, w = mask.shape
    x = np.clip(np.round(image_tri[..., 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(image_tri[..., 1]).astype(int), 0, h - 1)
    return grown[y, x].any(axis=1).astype(bool)


def resample(
    image: np.ndarray, valid: np.ndarray, map_x: np.ndarray, map_y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``image`` resampled (bilinear, black outside) by float32 maps, and where it is shown.

    The second array is (H, W) bool: the map points at a pixel of ``valid`` (nearest), and
    is not the -1 (or other negative) "nothing here" value of :meth:`MeshWarp.inverse_maps`.
    """
    warped = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderValue=0)
    seen = cv2.remap(valid.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST) > 0
    return warped, seen & (map_x >= 0)


def sample(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear values of ``image`` at the (N,) points (x, y): (N,) or (N, C).

    The points go in as a map of rows of 4096: cv2.remap refuses maps of more than 32767
    rows or columns.
    """
    n, width = np.size(x), 4096
    rows = max(1, -(-n // width))
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = np.ravel(x), np.ravel(y)
    out = cv2.remap(image, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR)
    return out.reshape(rows * width, *out.shape[2:])[:n]
