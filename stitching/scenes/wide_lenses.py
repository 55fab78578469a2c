"""Wide-angle (pinhole-based) virtual lenses: the division model and OpenCV's
radial-tangential model. Conventions in :mod:`.lenses`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .calibrations import _scaled_intrinsics
from .lens_core import FramedLens, _centre, _float, _hfov_deg, _in_frame, _intrinsics, _pinhole


@dataclass(frozen=True)
class DivisionLens(FramedLens):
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
        return cls(width=width, height=height, f=f, **_centre(width, height, principal_offset), k=k)

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view through the principal point's row, in degrees."""
        return _hfov_deg(self)

    @property
    def theta_max(self) -> float:
        """Pinhole: the model images at most the front half-space."""
        return math.pi / 2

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

    def project_raw(self, dirs):
        """(x, y, in_model, theta): pixel coordinates even outside the frame."""
        xu, yu, front, theta = _pinhole(dirs)
        ru2 = xu * xu + yu * yu
        disc = 1.0 - 4.0 * self.k * ru2
        ok = front & (disc >= 0.0)
        # stable root of k r_u r_d^2 - r_d + r_u = 0 (the branch with r_d -> r_u as k -> 0)
        scale = 2.0 / (1.0 + np.sqrt(np.where(disc >= 0.0, disc, 1.0)))
        x = self.cx + self.f * xu * scale
        y = self.cy + self.f * yu * scale
        return x, y, ok, theta


@dataclass(frozen=True)
class RadialTangentialLens(FramedLens):
    """Wide-angle lens: pinhole with OpenCV's rational radial + tangential distortion.

    With the pinhole coordinates ``x = X/Z``, ``y = Y/Z``, ``r^2 = x^2 + y^2``, the
    distorted normalised coordinates are (OpenCV ``distortCoeffs`` k1 k2 p1 p2 k3 k4 k5 k6)
    ``x_d = x q + 2 p1 x y + p2 (r^2 + 2 x^2)``, ``y_d = y q + p1 (r^2 + 2 y^2) + 2 p2 x y``,
    ``q = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)``, and the pixel is
    ``(cx + fx x_d, cy + fy y_d)``. k4 = k5 = k6 = 0 is Brown-Conrady. ``fx``, ``fy``, ``cx``,
    ``cy`` in pixels (``fy / fx`` is the pixel aspect), the coefficients dimensionless.
    The model is used only up to ``r_max``, where the radial map r -> r q first stops
    growing (beyond it two rays would share a pixel; real calibrations hold inside it).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    k5: float = 0.0
    k6: float = 0.0

    @classmethod
    def scaled(cls, calibration: dict, width: int = 640, height: int = 480, **changes):
        """A calibration given at ``calibration["size"]`` = (w, h) for a ``width`` x ``height``
        image: fx, fy, cx, cy scale with the image, the coefficients stay (they act on
        normalised coordinates). ``changes`` override fields after scaling."""
        fields = dict(_scaled_intrinsics(calibration, width, height))
        fields.update(
            {k: calibration[k] for k in ("k1", "k2", "p1", "p2", "k3") if k in calibration}
        )
        fields.update(changes)
        return cls(width=width, height=height, **fields)

    @classmethod
    def from_fov(
        cls,
        hfov_deg: float,
        k1: float,
        k2: float = 0.0,
        k3: float = 0.0,
        p1: float = 0.0,
        p2: float = 0.0,
        width: int = 640,
        height: int = 480,
        principal_offset: tuple[float, float] = (0.0, 0.0),
        aspect: float = 1.0,
    ) -> RadialTangentialLens:
        """Brown-Conrady lens whose radial model alone puts the ray at ``hfov_deg`` / 2 on
        the left and right edges of the centre row (fx = (W/2) / (r q(r^2)), r = tan(hfov/2));
        ``aspect`` = fy / fx, ``principal_offset`` (px) moves (cx, cy) off the centre."""
        r = math.tan(math.radians(hfov_deg) / 2)
        r2 = r * r
        fx = width / 2 / (r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))))
        return cls(
            width=width,
            height=height,
            **_intrinsics(width, height, fx, aspect, principal_offset),
            k1=k1,
            k2=k2,
            p1=p1,
            p2=p2,
            k3=k3,
        )

    def _q(self, r2):
        num = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        den = 1.0 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6))
        return num / den

    @property
    def r_max(self) -> float:
        """Largest pinhole radius (tan of the ray angle) where r q(r^2) still grows."""
        r = np.linspace(0.0, 6.0, 60001)
        rd = r * self._q(r * r)
        falling = np.flatnonzero((np.diff(rd) <= 0) | (self._q(r[1:] ** 2) <= 0))
        return float(r[falling[0]]) if len(falling) else float(r[-1])

    @property
    def theta_max(self) -> float:
        return math.atan(self.r_max)

    @property
    def hfov_deg(self) -> float:
        return _hfov_deg(self)

    def _distort(self, x, y):
        r2 = x * x + y * y
        q = self._q(r2)
        xd = x * q + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * q + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return xd, yd

    def project_raw(self, dirs):
        """(x, y, in_model, theta): pixel coordinates even outside the frame."""
        x, y, front, theta = _pinhole(dirs)
        ok = front & (x * x + y * y <= self.r_max**2)
        xd, yd = self._distort(x, y)
        return self.cx + self.fx * xd, self.cy + self.fy * yd, ok, theta

    def unproject(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays of ``(..., 2)`` pixels by Newton's method on the distortion (analytic
        2x2 Jacobian, from the radial-only inverse as the start); mask False where it does
        not converge inside ``r_max`` or outside the frame."""
        p = _float(pixels).astype(np.float64)
        xd = (p[..., 0] - self.cx) / self.fx
        yd = (p[..., 1] - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        for _ in range(8):  # fixed point: a start inside the basin of Newton's method
            r2 = x * x + y * y
            q = self._q(r2)
            q = np.where(np.abs(q) > 1e-6, q, 1e-6)
            x = (xd - 2 * self.p1 * x * y - self.p2 * (r2 + 2 * x * x)) / q
            y = (yd - self.p1 * (r2 + 2 * y * y) - 2 * self.p2 * x * y) / q
            x, y = _clip_radius(x, y, self.r_max)
        x, y = self._newton(x.ravel(), y.ravel(), xd.ravel(), yd.ravel())
        x, y = x.reshape(xd.shape), y.reshape(xd.shape)
        fx, fy = self._distort(x, y)
        converged = np.hypot(fx - xd, fy - yd) * max(self.fx, self.fy) < 1e-9
        valid = (
            converged
            & (x * x + y * y < self.r_max**2)
            & _in_frame(p[..., 0], p[..., 1], self.width, self.height)
        )
        norm = np.sqrt(x * x + y * y + 1.0)
        rays = np.stack([x / norm, y / norm, 1.0 / norm], axis=-1)
        return rays.astype(_float(pixels).dtype), valid

    def _newton(self, x, y, xd, yd):
        """Undistorted (x, y) with distort(x, y) = (xd, yd), 1-D, from the start (x, y):
        Newton's method with the analytic 2x2 Jacobian, clipped to ``r_max``. Each point is
        iterated only until it is solved to 1e-11 px (quadratic convergence: a handful of
        steps), so the cost follows the points still unsolved; the rest get 30 steps."""
        tolerance = 1e-11 / max(self.fx, self.fy)
        x, y = x.copy(), y.copy()
        todo = np.arange(len(x))
        for _ in range(30):
            fx, fy = self._distort(x[todo], y[todo])
            ex, ey = fx - xd[todo], fy - yd[todo]
            keep = np.hypot(ex, ey) >= tolerance
            todo, ex, ey = todo[keep], ex[keep], ey[keep]
            if not len(todo):
                break
            (a, b), (c, d) = self._jacobian(x[todo], y[todo])
            det = a * d - b * c
            det = np.where(np.abs(det) > 1e-12, det, 1e-12)
            x[todo], y[todo] = _clip_radius(
                x[todo] - (d * ex - b * ey) / det, y[todo] - (a * ey - c * ex) / det, self.r_max
            )
        return x, y

    def _jacobian(self, x, y):
        """d(x_d, y_d) / d(x, y), elementwise: ((dxd/dx, dxd/dy), (dyd/dx, dyd/dy))."""
        r2 = x * x + y * y
        num = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        den = 1.0 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6))
        dnum = self.k1 + r2 * (2 * self.k2 + 3 * r2 * self.k3)
        dden = self.k4 + r2 * (2 * self.k5 + 3 * r2 * self.k6)
        q = num / den
        dq = (dnum * den - num * dden) / (den * den)  # dq / d(r^2)
        a = q + 2 * x * x * dq + 2 * self.p1 * y + 6 * self.p2 * x
        b = 2 * x * y * dq + 2 * self.p1 * x + 2 * self.p2 * y
        c = 2 * x * y * dq + 2 * self.p1 * x + 2 * self.p2 * y
        d = q + 2 * y * y * dq + 6 * self.p1 * y + 2 * self.p2 * x
        return (a, b), (c, d)


def _clip_radius(x, y, r_max):
    r = np.sqrt(x * x + y * y)
    s = np.where(r > r_max, r_max / np.maximum(r, 1e-300), 1.0)
    return x * s, y * s
