"""Virtual lens models used only to render ground truth (the stitcher never sees them).

Conventions (OpenCV): image pixel ``(x, y)`` with pixel centres at integer coordinates, the
top-left pixel's centre at ``(0, 0)``, so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
Camera frame: ``x`` right, ``y`` down, ``z`` forward along the optical axis. Directions need
not be unit length; rays returned by ``unproject`` are unit length.

Both models are vectorised: ``project(dirs)`` takes ``(..., 3)`` directions and returns
``(..., 2)`` pixels plus a ``(...)`` bool mask; ``unproject(pixels)`` takes ``(..., 2)`` pixels
and returns ``(..., 3)`` unit rays plus a mask. Computations run in float64 unless the input
is float32, in which case float32 is kept (the fast rendering path).
"""

from __future__ import annotations

from .calibrations import CALIBRATIONS
from .fisheyes import FISHEYE_MAPPINGS, EquidistantFisheye, KannalaBrandtFisheye
from .lens_core import FramedLens, pixel_grid
from .wide_lenses import DivisionLens, RadialTangentialLens

__all__ = [
    "CALIBRATIONS",
    "DivisionLens",
    "EquidistantFisheye",
    "FISHEYE_MAPPINGS",
    "FramedLens",
    "KannalaBrandtFisheye",
    "Lens",
    "RadialTangentialLens",
    "pixel_grid",
]

Lens = DivisionLens | EquidistantFisheye | RadialTangentialLens | KannalaBrandtFisheye
