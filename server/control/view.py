"""Where things are in the FDF video the operator touches: its size, the FF part, the ground
plane. It follows the alignment model (a realignment changes the canvas)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from stitching.images import fit_size

from .ground import GroundPlane, canvas_to_video


@dataclass(frozen=True)
class VideoView:
    """``size`` (w, h) of the video in pixels, the FF image's outline in it (``ff_outline``,
    (4, 2) pixels, clockwise from top left) and the ground plane (None until one is set)."""

    size: tuple[int, int]
    ff_outline: np.ndarray
    ground: GroundPlane | None
    model_id: str | None = None

    @classmethod
    def from_model(
        cls, model: Any, output_max: tuple[int, int], ground: GroundPlane | None, model_id: str
    ) -> VideoView:
        size = fit_size(model.canvas_size, output_max)
        w, h = model.image_size("ff")
        corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
        outline = canvas_to_video(model.map_points("ff", corners), model.canvas_size, size)
        return cls(size, outline, ground, model_id)

    def in_ff(self, u: float, v: float) -> bool:
        """True when pixel (u, v) shows the FF image."""
        contour = self.ff_outline.astype(np.float32).reshape(-1, 1, 2)
        return cv2.pointPolygonTest(contour, (float(u), float(v)), False) >= 0

    @property
    def ff_bottom(self) -> float:
        """The lowest video row of the FF image (pixels)."""
        return float(np.nanmax(self.ff_outline[:, 1]))

    def bearing(self, u: float) -> float | None:
        """The direction (radians, counter-clockwise from straight ahead) of video column
        ``u``: the floor point just below the FF image in that column, through the ground
        plane (the FF part is the scene above the floor, whose columns keep their azimuth)."""
        if self.ground is None:
            return None
        x, y = self.ground.floor_points(np.array([[u, self.ff_bottom + 2.0]]))[0]
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        return math.atan2(y, x)

    def as_dict(self) -> dict[str, Any]:
        return {
            "width": self.size[0],
            "height": self.size[1],
            "ff_outline": np.round(self.ff_outline, 1).tolist(),
        }
