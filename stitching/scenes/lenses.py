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

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DivisionLens", "EquidistantFisheye", "Lens", "pixel_grid"]


def pixel_grid(width: int, height: int, dtype=np.float64) -> np.ndarray:
    """``(height, width, 2)`` array of the (x, y) pixel-centre coordinates of an image."""
    xs = np.arange(width, dtype=dtype)
    ys = np.arange(height, dtype=dtype)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], axis=-1)


def _float(a) -> np.ndarray:
    a = np.asarray(a)
    return a if a.dtype in (np.float32, np.float64) else a.astype(np.float64)


def _in_frame(x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
    return (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)


@dataclass(frozen=True)
class DivisionLens:
    """Wide-angle lens: pinhole plus the one-parameter division distortion model.

    With normalised distorted coordinates ``x_d = (x - cx) / f``, ``y_d = (y - cy) / f`` and
    ``r_d = |(x_d, y_d)|``, the undistorted (pinhole) radius is
    ``r_u = r_d / (1 + k r_d^2)`` and ``r_u = tan(theta)``, theta the angle between the ray and
    the optical axis. ``k < 0`` is barrel distortion (the usual wide-angle look). ``f`` in
    pixels, ``k`` in units of the normalised coordinates (dimensionless).
    """

    width: int
    height: int
    f: float
    cx: float
    cy: float
    k: float

    @classmethod
    def from_fov(
        cls,
        hfov_deg: float,
        edge_distortion: float,
        width: int = 640,
        height: int = 480,
        principal_offset: tuple[float, float] = (0.0, 0.0),
    ) -> DivisionLens:
        """Lens whose horizontal field of view (edge to edge, through the centre row) is
        ``hfov_deg`` and whose distortion at the left/right image edge is
        ``edge_distortion = k * r_d_edge^2`` (e.g. -0.3: the edge radius is 30 % shorter than
        a pinhole's ``1 + kappa`` times). ``principal_offset`` moves (cx, cy) off the centre."""
        half_width = width / 2.0
        rd_edge = math.tan(math.radians(hfov_deg) / 2.0) * (1.0 + edge_distortion)
        f = half_width / rd_edge
        k = edge_distortion / rd_edge**2
        cx = (width - 1) / 2.0 + principal_offset[0]
        cy = (height - 1) / 2.0 + principal_offset[1]
        return cls(width=width, height=height, f=f, cx=cx, cy=cy, k=k)

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view through the principal point's row, in degrees."""
        left = self.unproject(np.array([-0.5, self.cy]))[0]
        right = self.unproject(np.array([self.width - 0.5, self.cy]))[0]
        return math.degrees(math.acos(np.clip(left @ right, -1.0, 1.0)))

    def unproject(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays (camera frame) of ``(..., 2)`` pixels; mask False where the model has
        no ray (beyond the distortion pole ``1 + k r_d^2 <= 0``) or outside the frame."""
        p = _float(pixels)
        xd = (p[..., 0] - self.cx) / self.f
        yd = (p[..., 1] - self.cy) / self.f
        denom = 1.0 + self.k * (xd * xd + yd * yd)
        valid = (denom > 1e-6) & _in_frame(p[..., 0], p[..., 1], self.width, self.height)
        safe = np.where(denom > 1e-6, denom, 1.0)
        xu = xd / safe
        yu = yd / safe
        norm = np.sqrt(xu * xu + yu * yu + 1.0)
        rays = np.stack([xu / norm, yu / norm, 1.0 / norm], axis=-1)
        return rays, valid

    def project(self, dirs) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of ``(..., 3)`` camera-frame directions; mask False behind the camera,
        where the model has no solution, or outside the frame."""
        x, y, valid, _ = self.project_raw(dirs)
        return np.stack([x, y], axis=-1), valid & _in_frame(x, y, self.width, self.height)

    def project_raw(self, dirs):
        """(x, y, in_model, theta): pixel coordinates even outside the frame."""
        d = _float(dirs)
        dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
        front = dz > 1e-9
        sz = np.where(front, dz, 1.0)
        xu = dx / sz
        yu = dy / sz
        ru2 = xu * xu + yu * yu
        disc = 1.0 - 4.0 * self.k * ru2
        ok = front & (disc >= 0.0)
        # stable root of k r_u r_d^2 - r_d + r_u = 0 (the branch with r_d -> r_u as k -> 0)
        scale = 2.0 / (1.0 + np.sqrt(np.where(disc >= 0.0, disc, 1.0)))
        x = self.cx + self.f * xu * scale
        y = self.cy + self.f * yu * scale
        theta = np.arctan2(np.sqrt(dx * dx + dy * dy), dz)
        return x, y, ok, theta


@dataclass(frozen=True)
class EquidistantFisheye:
    """Fisheye lens with the equidistant model ``r = f * theta`` (r in pixels from the centre
    (cx, cy), theta the angle from the optical axis in radians), field of view ``fov_deg``
    (full angle, may exceed 180). The image circle has radius ``f * fov/2`` pixels; it may lie
    inside the frame (black corners and sides) or be cropped by the frame."""

    width: int
    height: int
    f: float
    cx: float
    cy: float
    fov_deg: float

    @classmethod
    def from_circle(
        cls,
        fov_deg: float,
        circle_radius: float,
        width: int = 640,
        height: int = 480,
        centre_offset: tuple[float, float] = (0.0, 0.0),
    ) -> EquidistantFisheye:
        """Fisheye whose ``fov_deg`` image circle has ``circle_radius`` pixels."""
        f = circle_radius / math.radians(fov_deg / 2.0)
        cx = (width - 1) / 2.0 + centre_offset[0]
        cy = (height - 1) / 2.0 + centre_offset[1]
        return cls(width=width, height=height, f=f, cx=cx, cy=cy, fov_deg=fov_deg)

    @property
    def theta_max(self) -> float:
        return math.radians(self.fov_deg / 2.0)

    @property
    def circle_radius(self) -> float:
        return self.f * self.theta_max

    @property
    def circle_inside_frame(self) -> bool:
        """True for a full circular image (the circle fits in the frame)."""
        r = self.circle_radius
        return (
            self.cx - r >= -0.5
            and self.cx + r <= self.width - 0.5
            and self.cy - r >= -0.5
            and self.cy + r <= self.height - 0.5
        )

    def unproject(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays of ``(..., 2)`` pixels; mask False outside the image circle or frame."""
        p = _float(pixels)
        ux = p[..., 0] - self.cx
        uy = p[..., 1] - self.cy
        r = np.sqrt(ux * ux + uy * uy)
        theta = r / self.f
        valid = (theta <= self.theta_max) & _in_frame(p[..., 0], p[..., 1], self.width, self.height)
        safe_r = np.where(r > 0, r, 1.0)
        s = np.sin(theta) / safe_r
        rays = np.stack([ux * s, uy * s, np.cos(theta)], axis=-1)
        return rays, valid

    def project(self, dirs) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of ``(..., 3)`` camera-frame directions; mask False beyond the field of
        view or outside the frame."""
        x, y, ok, _ = self.project_raw(dirs)
        return np.stack([x, y], axis=-1), ok & _in_frame(x, y, self.width, self.height)

    def project_raw(self, dirs):
        """(x, y, in_fov, theta): pixel coordinates even outside the frame."""
        d = _float(dirs)
        dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
        rho = np.sqrt(dx * dx + dy * dy)
        theta = np.arctan2(rho, dz)
        safe = np.where(rho > 0, rho, 1.0)
        s = self.f * theta / safe
        x = self.cx + dx * s
        y = self.cy + dy * s
        ok = theta <= self.theta_max
        return x, y, ok, theta


Lens = DivisionLens | EquidistantFisheye
