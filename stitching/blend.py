"""Blending of the two warped images across the seam (docs/design.md step 10, paper section 3.3).

Multi-band blending (Burt & Adelson): Laplacian pyramids of both images, a Gaussian pyramid of
the seam mask as the per-level weights, collapse. It is linear in the images, so with
d = a - b the blend is ``b + collapse(G(mask)_k * L(d)_k)``: one Laplacian pyramid instead of
two. Where the mask pyramid is exactly 1 (0) at every level the result is exactly ``a``
(``b``); :attr:`MultiBandBlender.radius` is how far from the seam that holds, so a caller can
blend only a band around the seam and copy the rest.

The pyramids work in float32, or in int16 fixed point (``d`` in 1/``FIXED_STEPS`` grey
levels): half the memory traffic, within 0.07 grey levels of float32. The stitcher uses the
fixed point, through :meth:`MultiBandBlender.correction` (its
:class:`~stitching.stages.Blender` interface).
"""

from __future__ import annotations

import cv2
import numpy as np

#: Fixed-point steps per grey level of an int16 ``d`` (2**FIXED_BITS): |d| <= 255 * 16 and
#: its Laplacians (<= 2x that) stay far inside int16.
FIXED_BITS = 4
FIXED_STEPS = 1 << FIXED_BITS
#: The mask pyramid's 1.0 in int16 fixed point.
_WEIGHT_ONE = 1 << 14


class MultiBandBlender:
    """``bands`` pyramid levels below full resolution (OpenCV's stitcher uses 5).

    The stitcher's :class:`~stitching.stages.Blender`: :meth:`correction`, :attr:`radius`
    and :attr:`grid`; :meth:`blend` blends two whole images.
    """

    def __init__(self, bands: int = 4):
        if not 1 <= bands <= 8:
            raise ValueError(f"bands must be 1..8, got {bands}")
        self.bands = int(bands)
        self.radius = self._measure_radius()

    @property
    def grid(self) -> int:
        """Box corners on multiples of this keep the pyramid grid fixed on the canvas."""
        return 1 << self.bands

    def blend(
        self, a: np.ndarray, b: np.ndarray, mask: np.ndarray, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Blend uint8 (h, w, C) ``a`` (where the bool ``mask`` is True) and ``b`` (elsewhere).

        ``out`` (uint8, same shape) may be ``b`` itself.
        """
        mask = np.ascontiguousarray(mask, dtype=bool)
        d = cv2.subtract(a, b, dtype=cv2.CV_32F)
        if out is None:
            out = b.copy()
        elif out is not b:
            np.copyto(out, b)
        cv2.copyTo(a, mask.view(np.uint8), out)
        return self.add_correction(out, d, mask)

    def add_correction(self, hard: np.ndarray, d: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Turn ``hard`` -- the uint8 hard composite, a where ``mask`` else b -- into the blend,
        in place, given ``d`` = a - b (float32). Returns ``hard``."""
        return cv2.add(hard, self.correction(d, mask), dst=hard, dtype=cv2.CV_8U)

    def correction(self, d: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """blend - hard composite, like ``d`` (= a - b: float32, or int16 in 1/``FIXED_STEPS``
        grey levels), for the bool ``mask``.

        With the binary level-0 weight the finest level needs no weighting: the blend is
        ``a + up(r1 - G1)`` where ``mask`` is True and ``b + up(r1)`` elsewhere, r1 being the
        weighted collapse of the coarser levels and G1 the first Gaussian level of ``d``.
        """
        one = _WEIGHT_ONE if d.dtype == np.int16 else 1
        gauss = [d]
        m8 = mask.view(np.uint8)
        weights = [mask.astype(d.dtype) * d.dtype.type(one)]
        for _ in range(self.bands):
            gauss.append(cv2.pyrDown(gauss[-1]))
            weights.append(cv2.pyrDown(weights[-1]))
        acc = cv2.multiply(gauss[-1], _channels(weights[-1], gauss[-1]), scale=1 / one)
        for k in range(self.bands - 1, 0, -1):
            size = (gauss[k].shape[1], gauss[k].shape[0])
            lap = cv2.subtract(gauss[k], cv2.pyrUp(gauss[k + 1], dstsize=size))
            weighted = cv2.multiply(lap, _channels(weights[k], lap), scale=1 / one)
            acc = cv2.add(weighted, cv2.pyrUp(acc, dstsize=size))
        size = (d.shape[1], d.shape[0])
        up = cv2.pyrUp(acc, dstsize=size)
        cv2.copyTo(cv2.pyrUp(cv2.subtract(acc, gauss[1]), dstsize=size), m8, up)
        return up

    def _measure_radius(self) -> int:
        """Distance from a straight seam beyond which a full-contrast blend rounds to the hard
        composite (|error| < 0.5 grey level): measured once on a step edge."""
        n = 16 << self.bands
        rows = np.arange(n)[:, None]
        mask = np.ascontiguousarray(np.broadcast_to(rows < n // 2, (n, 8)))
        a = np.full((n, 8), 255, np.uint8)
        b = np.zeros((n, 8), np.uint8)
        out = self.blend(a, b, mask)
        hard = np.where(mask, 255, 0)
        off = np.nonzero(np.abs(out.astype(int) - hard).max(axis=1) > 0)[0]
        if len(off) == 0:
            return 1
        reach = max(n // 2 - off.min(), off.max() - n // 2 + 1)
        return int(np.ceil(reach * 1.1)) + 2


def _channels(weight: np.ndarray, like: np.ndarray) -> np.ndarray:
    """``weight`` (h, w) repeated over the channels of ``like`` for cv2.multiply."""
    if like.ndim == 3 and like.shape[2] > 1:
        return cv2.merge([weight] * like.shape[2])
    return weight.reshape(like.shape)
