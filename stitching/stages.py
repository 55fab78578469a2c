"""The stitcher's replaceable stages, each behind one small interface (as in OpenCV's
stitching pipeline: ``ExposureCompensator``, ``SeamFinder``, ``Blender``).

=========  ==============================================  =================================
stage      interface                                       default
=========  ==============================================  =================================
exposure   :class:`ExposureCompensator`: ``update``,       :class:`~.exposure.GainCompensator`
           ``apply``, ``reset``
seam       :class:`SeamFinder`: ``find(ff, df)``,          :class:`~.seam.DPSeamFinder`
           ``reset``; made per model by a
           :data:`SeamFinderFactory`
blend      :class:`Blender`: ``radius``, ``grid``,         :class:`~.blend.MultiBandBlender`
           ``correction(d, mask)``
=========  ==============================================  =================================

Images are BGR uint8 unless said otherwise; FF comes first wherever both images are passed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from .seam import SeamPath


class ExposureCompensator(Protocol):
    """Makes DF's brightness agree with FF's (FF is the reference)."""

    def update(self, ff_samples: np.ndarray, df_samples: np.ndarray) -> object:
        """Fold in one frame's (N, 3) uint8 samples of both images at the same overlap
        points."""

    def apply(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """DF ``image`` with the current correction (into ``out`` if given; the image itself
        when there is nothing to correct)."""

    def reset(self) -> None:
        """Forget the history (a cut in the video)."""


class SeamFinder(Protocol):
    """Finds the seam on the overlap's working grid, frame after frame."""

    def find(self, ff: np.ndarray, df: np.ndarray) -> SeamPath:
        """The seam between the (rows, cols) float32 grey working-resolution images of the
        overlap, FF's and DF's."""

    def reset(self) -> None:
        """Forget the previous seams (a cut in the video)."""


#: Makes a model's seam finder from its working grid: (rows, cols) bool, True on the cells
#: inside the overlap.
SeamFinderFactory = Callable[[np.ndarray], SeamFinder]


class Blender(Protocol):
    """Blends FF and DF across the seam, within a band around it.

    The stitcher composes the hard composite (FF above the seam, DF below) and adds the
    blender's correction over a band: ``radius`` rows either side of the seam, with the band's
    corners on multiples of ``grid`` (so the band's blend equals the whole canvas's there).
    """

    #: Distance (px) from the seam beyond which the correction rounds to zero.
    radius: int
    #: Band corners on multiples of this leave the correction as on the whole canvas.
    grid: int

    def correction(self, d: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Blend minus hard composite, like ``d`` = FF - DF ((h, w, 3) int16 in
        1/``blend.FIXED_STEPS`` grey levels), for the (h, w) bool ``mask`` (True: FF)."""
