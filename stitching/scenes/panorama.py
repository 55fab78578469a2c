"""Panorama scene: a real equirectangular photo at infinity (no parallax).

A world direction ``d`` (x forward, y left, z up) maps to the panorama point
``a = ((azimuth / 2 pi + forward_u) mod 1) * W``, ``b = (1/2 - elevation / pi) * H`` (continuous
coordinates, pixel edges at integers), with ``azimuth = atan2(-d_y, d_x)`` (positive to the
right, i.e. clockwise seen from above, as a panorama is read left to right) and
``elevation = asin(d_z)``. ``forward_u`` is the fraction of the panorama's width that world
``+x`` looks at. The robot's translation has no effect (everything is at infinity); a heading
change only shifts ``a`` by ``-heading / 2 pi * W``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import Box

__all__ = ["PanoramaScene", "equirect_coords"]


@dataclass(frozen=True)
class PanoramaScene:
    """``panorama``: shipped equirect photo name; ``forward_u``: see module docstring;
    ``boxes``: optional static boxes (world frame) in front of the panorama."""

    panorama: str = "deck"
    forward_u: float = 0.5
    boxes: tuple[Box, ...] = field(default_factory=tuple)

    kind = "panorama"


def equirect_coords(
    dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, width: int, height: int, forward_u: float
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous panorama coordinates ``(a, b)`` of world directions (need not be unit)."""
    az = np.arctan2(-dy, dx)
    el = np.arctan2(dz, np.sqrt(dx * dx + dy * dy))
    a = np.mod(az / (2.0 * math.pi) + forward_u, 1.0) * width
    b = (0.5 - el / math.pi) * height
    return a, b
