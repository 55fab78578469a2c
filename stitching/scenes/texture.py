"""Texture sampling: a pixel's colour from the scene's mip atlas (:mod:`.assets`).

Each pixel's ray hit gives a level-0 atlas point (a, b) and a footprint ``fp`` (level-0
texels the pixel covers on the surface, :mod:`.raycast`). The mip level is log2(fp): the
pixel is looked up bilinearly in the two levels either side of it and the two blended by
the fractional level (trilinear filtering) -- two ``cv2.remap`` calls on the atlas and one
``cv2.blendLinear`` per image. Pixels are anti-aliased where the fisheye compresses the scene.
"""

from __future__ import annotations

import cv2
import numpy as np

from . import assets
from .assets import Atlas
from .raycast import Hits, lut

_LMAX = assets.LEVELS - 1
#: Mip level bias (log2) for photos on surfaces: pyrDown's Gaussian blurs like a box filter
#: about twice the level's pixel, so half a level finer matches a supersampled render best
#: (tests/test_scenes.py compares the two).
TEXTURE_LOD_BIAS = -0.5


def angular_footprint(lens, grid: np.ndarray) -> np.ndarray:
    """Angle (radians) subtended by each pixel: the larger of the horizontal and vertical
    angles between the rays through its edges' midpoints."""
    out = np.zeros(grid.shape[:2])
    for dx, dy in ((0.5, 0.0), (0.0, 0.5)):
        off = np.array([dx, dy])
        r1, _ = lens.unproject(grid + off)
        r0, _ = lens.unproject(grid - off)
        cos = np.clip(np.sum(r0 * r1, axis=-1), -1.0, 1.0)
        out = np.maximum(out, np.arccos(cos))
    return np.maximum(out, 1e-5)


def level_luts(atlas: Atlas) -> tuple[np.ndarray, ...]:
    """LUTs indexed by ``clip(floor(log2 footprint), -1, LMAX) + 1``: scale and offset of
    the finer level (x, y), of the coarser one, and whether to blend towards the coarser."""
    idx = np.arange(_LMAX + 2)
    lvl0 = np.clip(idx - 1, 0, _LMAX)
    s0 = 2.0**-lvl0
    s1 = s0 / 2
    ox0 = np.where(lvl0 > 0, atlas.w0, 0.0)
    oy0 = np.maximum(atlas.hs * (1 - 2 * s0), 0.0)
    ox1 = np.full_like(s1, atlas.w0)
    oy1 = atlas.hs * (1 - 2 * s1)
    blend = ((idx - 1 >= 0) & (idx - 1 < _LMAX)).astype(np.float64)
    return tuple(
        lut(v)
        for v in (s0, ox0 - 0.5 * s0, oy0 - 0.5 * s0, s1, ox1 - 0.5 * s1, oy1 - 0.5 * s1, blend)
    )


def atlas_maps(luts: tuple[np.ndarray, ...], hits: Hits, with_scales: bool = False):
    """Remap coordinates of the finer and coarser mip level of every pixel's atlas point
    and their blend weights (shade included): (x0, y0, x1, y1, w0, w1[, s0, s1])."""
    s0l, cx0l, cy0l, s1l, cx1l, cy1l, bl = luts
    mant, expo = np.frexp(hits.fp)
    # floor(log2 fp) = expo - 1; LUT index = clip(expo - 1, -1, LMAX) + 1
    idx = np.clip(expo, 0, _LMAX + 1).astype(np.uint8)
    s0 = cv2.LUT(idx, s0l)
    s1 = cv2.LUT(idx, s1l)
    x0 = cv2.LUT(idx, cx0l)
    x0 += hits.a * s0
    y0 = cv2.LUT(idx, cy0l)
    y0 += hits.b * s0
    x1 = cv2.LUT(idx, cx1l)
    x1 += hits.a * s1
    y1 = cv2.LUT(idx, cy1l)
    y1 += hits.b * s1
    # fractional level: log2(fp) - floor(log2(fp)) ~ 2 * mant - 1 (mant in [0.5, 1))
    w1 = cv2.LUT(idx, bl)
    w1 *= 2.0 * mant - 1.0
    w1 *= hits.shade
    w0 = hits.shade - w1
    if with_scales:
        return x0, y0, x1, y1, w0, w1, s0, s1
    return x0, y0, x1, y1, w0, w1


def sample(atlas: Atlas, maps) -> np.ndarray:
    """Trilinear mip lookup: two remaps of the atlas, blended; (H, W, 3) uint8."""
    x0, y0, x1, y1, w0, w1 = maps
    src = atlas.image
    im0 = cv2.remap(src, x0, y0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    im1 = cv2.remap(src, x1, y1, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.cvtColor(cv2.blendLinear(im0, im1, w0, w1), cv2.COLOR_BGRA2BGR)
