"""What the virtual lenses (:mod:`.lenses`) share: the pixel grid, the polar form of
directions, the frame and image-circle tests, the principal point from an offset, and
:class:`FramedLens`, the ``project`` every lens builds on its ``project_raw``.

Conventions as in :mod:`.lenses` (OpenCV pixel centres, camera ``x`` right, ``y`` down,
``z`` forward).
"""

from __future__ import annotations

import math

import numpy as np


def pixel_grid(width: int, height: int, dtype=np.float64) -> np.ndarray:
    """``(height, width, 2)`` array of the (x, y) pixel-centre coordinates of an image."""
    xs = np.arange(width, dtype=dtype)
    ys = np.arange(height, dtype=dtype)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], axis=-1)


def _float(a) -> np.ndarray:
    a = np.asarray(a)
    return a if a.dtype in (np.float32, np.float64) else a.astype(np.float64)


def _polar(dirs):
    """(dx, dy, theta, rho) of ``(..., 3)`` directions: their x and y components, the angle
    from the optical axis (radians) and the length of (dx, dy), 1 on the axis itself so that
    dividing by it is safe there (dx = dy = 0: the pixel is the principal point)."""
    d = _float(dirs)
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    rho = np.sqrt(dx * dx + dy * dy)
    return dx, dy, np.arctan2(rho, dz), np.where(rho > 0, rho, 1.0)


def _pinhole(dirs):
    """(x, y, front, theta) of ``(..., 3)`` directions: the pinhole coordinates X/Z, Y/Z
    (X, Y where Z <= 0), True in front of the camera, and the angle from the optical axis."""
    d = _float(dirs)
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    front = dz > 1e-9
    sz = np.where(front, dz, 1.0)
    return dx / sz, dy / sz, front, np.arctan2(np.sqrt(dx * dx + dy * dy), dz)


def _in_frame(x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
    return (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)


def _ellipse_inside(cx, cy, rx, ry, width, height) -> bool:
    """True when the image ellipse (centre, radii in px) fits in the frame."""
    return (
        cx - rx >= -0.5 and cx + rx <= width - 0.5 and cy - ry >= -0.5 and cy + ry <= height - 0.5
    )


def _hfov_deg(lens) -> float:
    """Horizontal field of view through the principal point's row, in degrees."""
    left = lens.unproject(np.array([-0.5, lens.cy]))[0]
    right = lens.unproject(np.array([lens.width - 0.5, lens.cy]))[0]
    return math.degrees(math.acos(np.clip(left @ right, -1.0, 1.0)))


def _centre(width, height, offset) -> dict:
    """cx, cy: the principal point (or image-circle centre) ``offset`` (px) from the centre."""
    return {"cx": (width - 1) / 2.0 + offset[0], "cy": (height - 1) / 2.0 + offset[1]}


def _intrinsics(width, height, fx, aspect, offset) -> dict:
    """fx, fy = aspect fx and a principal point ``offset`` (px) from the image centre."""
    return {"fx": fx, "fy": fx * aspect, **_centre(width, height, offset)}


class FramedLens:
    """Base of the lens dataclasses (fields ``width``, ``height`` and ``project_raw``)."""

    def project(self, dirs) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of ``(..., 3)`` camera-frame directions; mask False where the model has no
        pixel for them (behind the camera, beyond the field of view or the model's range)
        or outside the frame."""
        x, y, ok, _ = self.project_raw(dirs)
        return np.stack([x, y], axis=-1), ok & _in_frame(x, y, self.width, self.height)
