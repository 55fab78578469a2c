"""Access to the real images: ``../shared/data`` in a development checkout, else the copies
shipped with the tests (``tests/data``: the pairs whose licenses allow it) and with the
package (``stitching/data``: the scene textures)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SHIPPED = Path(__file__).resolve().parent / "data"
PACKAGE = Path(__file__).resolve().parents[1] / "stitching" / "data"


def data_path(relative: str) -> Path:
    """The first of ``SHARED/relative``, ``tests/data/relative`` and the package's copy of
    a texture that exists; skips the test when there is none."""
    for path in (SHARED / relative, SHIPPED / relative, PACKAGE / Path(relative).name):
        if path.is_file():
            return path
    pytest.skip(f"{relative} is only in ../shared/data (it comes with the development checkout)")


def real_image(relative: str, width: int = 640) -> np.ndarray:
    """The image ``relative`` (e.g. ``pairs/carpark_a.jpg``) resized to ``width`` px."""
    image = cv2.imread(str(data_path(relative)))
    scale = width / image.shape[1]
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
