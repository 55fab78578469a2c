"""The alignment model: both images' mesh warps onto one FDF canvas, and their remap tables."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from .errors import AlignmentError
from .mesh import MeshWarp

NAMES = ("ff", "df")


@dataclass(frozen=True)
class WarpTables:
    """Fixed-point remap tables of one image over its region of interest on the canvas.

    ``roi`` = (x0, y0, x1, y1) canvas pixels, end exclusive; ``map1`` (h, w, 2) int16 and
    ``map2`` (h, w) uint16 as made by ``cv2.convertMaps(..., cv2.CV_16SC2)``; ``mask`` (h, w)
    bool is True where the canvas pixel shows a valid pixel of the image.
    """

    roi: tuple[int, int, int, int]
    map1: np.ndarray
    map2: np.ndarray
    mask: np.ndarray

    def warp(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The image resampled (bilinear) over the ROI: an (h, w, C) array."""
        return cv2.remap(
            image,
            self.map1,
            self.map2,
            cv2.INTER_LINEAR,
            dst=out,
            borderMode=cv2.BORDER_CONSTANT,
        )


@dataclass
class AlignmentModel:
    """Where every FF and DF pixel lands on the FDF canvas.

    ``canvas_size`` is (width, height) in pixels. ``warps`` holds one :class:`MeshWarp` per
    image ("ff", "df") in canvas pixels; ``valid`` the (H, W) bool masks of the pixels of each
    input that image the scene (a fisheye's black surround is False). ``stats`` describes how
    the model was found (matches, inliers, residuals in px, seconds, ...).
    """

    canvas_size: tuple[int, int]
    warps: dict[str, MeshWarp]
    valid: dict[str, np.ndarray]
    stats: dict = field(default_factory=dict)
    #: The inlier feature matches the model was fitted to: (FF points, DF points), (N, 2) each.
    inlier_matches: tuple[np.ndarray, np.ndarray] = field(
        default_factory=lambda: (np.zeros((0, 2)), np.zeros((0, 2)))
    )

    def scaled_to(self, size: tuple[int, int]) -> AlignmentModel:
        """The same alignment on a canvas of ``size`` (width, height) pixels: every canvas
        point ``p`` moves to ``(p + 0.5) * size / canvas_size - 0.5`` (pixel centres stay
        centres). Stitching straight onto the video's size costs only the pixels shown, and
        resamples each input once instead of twice."""
        w, h = self.canvas_size
        sw, sh = int(size[0]), int(size[1])
        if sw < 1 or sh < 1:
            raise ValueError(f"canvas size must be positive, got {size}")
        ratio = np.array([sw / w, sh / h])
        warps = {
            n: MeshWarp(m.image_size, m.step, (m.vertices + 0.5) * ratio - 0.5)
            for n, m in self.warps.items()
        }
        stats = {**self.stats, "canvas_scale": [round(float(r), 6) for r in ratio]}
        return AlignmentModel((sw, sh), warps, self.valid, stats, self.inlier_matches)

    def for_images(self, ff_size: tuple[int, int], df_size: tuple[int, int]) -> AlignmentModel:
        """The same alignment for FF and DF images of ``ff_size`` and ``df_size`` (width,
        height): the model's own images scaled, each by one factor k = new width / old width
        (its height must follow to within a pixel). An image point ``p`` stands for
        ``(p + 0.5) * k - 0.5`` (pixel centres stay centres); the canvas scales with FF, so FF
        keeps its resolution on it. ``stats`` stay as measured (pixels of the old images) and
        gain ``input_scale``."""
        sizes = {"ff": tuple(int(v) for v in ff_size), "df": tuple(int(v) for v in df_size)}
        scale = {}
        for n, (w, h) in sizes.items():
            ow, oh = self.image_size(n)
            k = w / ow
            if w < 1 or abs(h - k * oh) > max(1.0, k / 2):
                raise ValueError(
                    f"{n.upper()} size {w}x{h} is not the model's {ow}x{oh} scaled (the aspect "
                    "ratio must stay)"
                )
            scale[n] = k
        kc = scale["ff"]
        W, H = self.canvas_size
        warps = {n: self.warps[n].for_image(sizes[n], scale[n], kc) for n in NAMES}
        valid = {
            n: cv2.resize(self.valid[n].view(np.uint8), sizes[n], interpolation=cv2.INTER_NEAREST)
            > 0
            for n in NAMES
        }
        matches = zip(self.inlier_matches, NAMES, strict=True)
        ff_pts, df_pts = ((p + 0.5) * scale[n] - 0.5 for p, n in matches)
        stats = {**self.stats, "input_scale": {n: round(float(k), 6) for n, k in scale.items()}}
        canvas = (max(1, round(W * kc)), max(1, round(H * kc)))
        return AlignmentModel(canvas, warps, valid, stats, (ff_pts, df_pts))

    def image_size(self, name: str) -> tuple[int, int]:
        """(width, height) of the input image ``name`` the model was made for."""
        return self._warp(name).image_size

    def _warp(self, name: str) -> MeshWarp:
        if name not in NAMES:
            raise ValueError(f"image name must be 'ff' or 'df', got {name!r}")
        return self.warps[name]

    def map_points(self, name: str, points: np.ndarray) -> np.ndarray:
        """(N, 2) image pixels of ``name`` -> (N, 2) canvas pixels; NaN rows for points outside
        the image or landing outside the canvas."""
        out = self._warp(name).map_points(points)
        w, h = self.canvas_size
        off = ~(
            (out[:, 0] >= -0.5)
            & (out[:, 0] <= w - 0.5)
            & (out[:, 1] >= -0.5)
            & (out[:, 1] <= h - 0.5)
        )
        out[off] = np.nan
        return out

    def jacobians(self, name: str, points: np.ndarray) -> np.ndarray:
        """(N, 2, 2) Jacobians of ``map_points`` (canvas px per image px)."""
        return self._warp(name).jacobians(points)

    @cached_property
    def _float_maps(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {n: self.warps[n].inverse_maps(self.canvas_size, self.valid[n]) for n in NAMES}

    def float_maps(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Full-canvas float32 ``map_x, map_y`` (canvas -> image pixel, -1 where none)."""
        self._warp(name)
        return self._float_maps[name]

    @cached_property
    def _tables(self) -> dict[str, WarpTables]:
        return {n: self._make_tables(n) for n in NAMES}

    def tables(self, name: str) -> WarpTables:
        """Cached fixed-point remap tables of image ``name`` over its canvas ROI."""
        self._warp(name)
        return self._tables[name]

    def _make_tables(self, name: str) -> WarpTables:
        map_x, map_y = self.float_maps(name)
        valid = self.valid[name].astype(np.uint8)
        shown = cv2.remap(valid, map_x, map_y, cv2.INTER_NEAREST, borderValue=0) > 0
        shown &= map_x >= 0
        ys, xs = np.nonzero(shown)
        if len(xs) == 0:
            raise AlignmentError(f"the {name.upper()} image does not land on the canvas")
        x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
        mx, my = map_x[y0:y1, x0:x1], map_y[y0:y1, x0:x1]
        mask = shown[y0:y1, x0:x1]
        # Pixels that show nothing read from outside the image: constant border (black).
        mx = np.where(mask, mx, -8.0).astype(np.float32)
        my = np.where(mask, my, -8.0).astype(np.float32)
        map1, map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        return WarpTables((int(x0), int(y0), int(x1), int(y1)), map1, map2, mask)

    def coverage_mask(self, name: str) -> np.ndarray:
        """(height, width) bool: canvas pixels that show a valid pixel of image ``name``."""
        t = self.tables(name)
        w, h = self.canvas_size
        mask = np.zeros((h, w), bool)
        x0, y0, x1, y1 = t.roi
        mask[y0:y1, x0:x1] = t.mask
        return mask

    def warp(self, name: str, image: np.ndarray) -> np.ndarray:
        """Image ``name`` on a full black canvas (for previews and benchmarks)."""
        t = self.tables(name)
        w, h = self.canvas_size
        canvas = np.zeros((h, w) + image.shape[2:], image.dtype)
        x0, y0, x1, y1 = t.roi
        canvas[y0:y1, x0:x1] = t.warp(image)
        return canvas

    def save(self, path: str | Path) -> None:
        """Write the model to a ``.npz`` file (meshes, masks, stats); tables are rebuilt on load."""
        arrays = {}
        for n in NAMES:
            arrays[f"{n}_vertices"] = self.warps[n].vertices
            arrays[f"{n}_valid"] = np.packbits(self.valid[n], axis=None)
            arrays[f"{n}_meta"] = np.array(
                [*self.warps[n].image_size, self.warps[n].step], dtype=np.float64
            )
        arrays["inliers_ff"], arrays["inliers_df"] = self.inlier_matches
        meta = {"format": 1, "canvas_size": list(self.canvas_size), "stats": self.stats}
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        with open(path, "wb") as f:
            np.savez_compressed(f, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> AlignmentModel:
        """Read a model written by :meth:`save`; :class:`AlignmentError` if it is not one."""
        try:
            with np.load(path) as data:
                meta = json.loads(bytes(data["meta"]).decode())
                warps, valid = {}, {}
                for n in NAMES:
                    w, h, step = data[f"{n}_meta"]
                    size = (int(w), int(h))
                    warps[n] = MeshWarp(size, float(step), data[f"{n}_vertices"])
                    bits = np.unpackbits(data[f"{n}_valid"], count=size[0] * size[1])
                    valid[n] = bits.reshape(size[1], size[0]).astype(bool)
                inliers = (data["inliers_ff"], data["inliers_df"])
        except (OSError, KeyError, ValueError) as exc:
            raise AlignmentError(f"{path} is not a telestitch alignment model: {exc}") from exc
        return cls(tuple(meta["canvas_size"]), warps, valid, meta["stats"], inliers)
