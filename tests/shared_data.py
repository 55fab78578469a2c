"""Access to the real images of ../shared/data (development checkout and CI only)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def real_image(relative: str, width: int = 640) -> np.ndarray:
    """The image at ``SHARED/relative`` resized to ``width`` px; skips the test if absent."""
    path = SHARED / relative
    if not path.is_file():
        pytest.skip(f"{path} is not there (../shared/data comes with the development checkout)")
    image = cv2.imread(str(path))
    scale = width / image.shape[1]
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
