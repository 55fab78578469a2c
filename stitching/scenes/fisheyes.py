"""Fisheye virtual lenses: equidistant and Kannala-Brandt with a choice of mappings.
Conventions in :mod:`.lenses`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .calibrations import _scaled_intrinsics
from .lens_core import (
    FramedLens,
    _centre,
    _ellipse_inside,
    _float,
    _hfov_deg,
    _in_frame,
    _intrinsics,
    _polar,
)


@dataclass(frozen=True)
class EquidistantFisheye(FramedLens):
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
        centre = _centre(width, height, centre_offset)
        return cls(width=width, height=height, f=f, **centre, fov_deg=fov_deg)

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
        return _ellipse_inside(self.cx, self.cy, r, r, self.width, self.height)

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

    def project_raw(self, dirs):
        """(x, y, in_fov, theta): pixel coordinates even outside the frame."""
        dx, dy, theta, rho = _polar(dirs)
        s = self.f * theta / rho
        x = self.cx + dx * s
        y = self.cy + dy * s
        ok = theta <= self.theta_max
        return x, y, ok, theta


#: Mappings r(theta) / f of :class:`KannalaBrandtFisheye` (theta the ray's angle, radians).
FISHEYE_MAPPINGS = {
    "equidistant": (lambda t: t, lambda t: np.ones_like(t)),
    "equisolid": (lambda t: 2 * np.sin(t / 2), lambda t: np.cos(t / 2)),
    "stereographic": (lambda t: 2 * np.tan(t / 2), lambda t: 1 / np.cos(t / 2) ** 2),
    # sin(a t) / a with a = 0.8: as compressing towards the rim as an orthographic lens,
    # but still growing at 100 degrees (a true orthographic lens stops at 90).
    "orthographic-like": (lambda t: np.sin(0.8 * t) / 0.8, lambda t: np.cos(0.8 * t)),
}


@dataclass(frozen=True)
class KannalaBrandtFisheye(FramedLens):
    """Fisheye lens, Kannala-Brandt generic model.

    A ray at angle theta from the optical axis and azimuth phi lands at
    ``(cx + fx m cos phi, cy + fy m sin phi)`` with
    ``m = g(theta) + theta (k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` and g the
    ``mapping`` (FISHEYE_MAPPINGS: theta, 2 sin(theta/2), 2 tan(theta/2), sin(0.8 theta)/0.8).
    Equidistant with k1..k4 is exactly the OpenCV fisheye / Kannala-Brandt polynomial.
    Pixels beyond ``fov_deg`` / 2 (full angle) are outside the image circle. fx, fy, cx, cy
    in pixels, theta in radians, k dimensionless.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    fov_deg: float
    mapping: str = "equidistant"
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0

    @classmethod
    def from_circle(
        cls,
        fov_deg: float,
        circle_radius: float,
        mapping: str,
        width: int = 640,
        height: int = 480,
        centre_offset: tuple[float, float] = (0.0, 0.0),
        aspect: float = 1.0,
    ) -> KannalaBrandtFisheye:
        """A ``mapping`` fisheye whose ``fov_deg`` image circle has ``circle_radius`` px
        horizontally (``aspect`` = fy / fx)."""
        f = circle_radius / float(FISHEYE_MAPPINGS[mapping][0](math.radians(fov_deg / 2)))
        return cls(
            width=width,
            height=height,
            **_intrinsics(width, height, f, aspect, centre_offset),
            fov_deg=fov_deg,
            mapping=mapping,
        )

    @classmethod
    def scaled(cls, calibration: dict, fov_deg: float, width: int = 640, height: int = 480):
        """A published OpenCV-fisheye calibration (equidistant + k1..k4) at another size."""
        return cls(
            width=width,
            height=height,
            fov_deg=fov_deg,
            **_scaled_intrinsics(calibration, width, height),
            **{k: calibration[k] for k in ("k1", "k2", "k3", "k4")},
        )

    @property
    def theta_max(self) -> float:
        return math.radians(self.fov_deg / 2.0)

    @property
    def hfov_deg(self) -> float:
        return _hfov_deg(self)

    @property
    def circle_radius(self) -> float:
        """Horizontal radius (px) of the image circle."""
        return float(self.fx * self._m(np.array(self.theta_max)))

    @property
    def circle_inside_frame(self) -> bool:
        r = self.circle_radius
        return _ellipse_inside(self.cx, self.cy, r, r * self.fy / self.fx, self.width, self.height)

    def _m(self, t):
        t2 = t * t
        poly = t * t2 * (self.k1 + t2 * (self.k2 + t2 * (self.k3 + t2 * self.k4)))
        return FISHEYE_MAPPINGS[self.mapping][0](t) + poly

    def _dm(self, t):
        t2 = t * t
        poly = t2 * (3 * self.k1 + t2 * (5 * self.k2 + t2 * (7 * self.k3 + t2 * 9 * self.k4)))
        return FISHEYE_MAPPINGS[self.mapping][1](t) + poly

    def _theta_of(self, rho: np.ndarray) -> np.ndarray:
        """theta in [0, theta_max] with m(theta) = rho, for 1-D ``rho`` <= m(theta_max) (m
        grows there): Newton's method, safeguarded by bisection. Each value is iterated only
        until it is solved to 1e-11 px (quadratic convergence: a handful of steps), so the
        cost follows the pixels still unsolved, not a fixed count over the whole frame."""
        solved = np.empty_like(rho)
        todo = np.arange(len(rho))
        t = np.clip(rho, 0.0, self.theta_max)
        lo, hi = np.zeros_like(rho), np.full_like(rho, self.theta_max)
        for _ in range(60):
            e = self._m(t) - rho
            done = np.abs(e) * self.fx < 1e-11
            if done.any():
                solved[todo[done]] = t[done]
                keep = ~done
                todo, t, rho, lo, hi, e = (a[keep] for a in (todo, t, rho, lo, hi, e))
                if not len(todo):
                    return solved
            lo, hi = np.where(e < 0, t, lo), np.where(e >= 0, t, hi)
            step = t - e / np.maximum(self._dm(t), 1e-9)
            t = np.where((step > lo) & (step < hi), step, 0.5 * (lo + hi))
        solved[todo] = t
        return solved

    def project_raw(self, dirs):
        """(x, y, in_fov, theta): pixel coordinates even outside the frame."""
        dx, dy, theta, rho = _polar(dirs)
        m = self._m(theta) / rho
        return (
            self.cx + self.fx * dx * m,
            self.cy + self.fy * dy * m,
            theta <= self.theta_max,
            theta,
        )

    def unproject(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays of ``(..., 2)`` pixels: m(theta) = |normalised offset| solved by
        :meth:`_theta_of`; mask False outside the image circle or the frame."""
        p = _float(pixels)
        ux = (p[..., 0].astype(np.float64) - self.cx) / self.fx
        uy = (p[..., 1].astype(np.float64) - self.cy) / self.fy
        rho = np.sqrt(ux * ux + uy * uy)
        inside = rho <= self._m(np.array(self.theta_max)) + 1e-12
        # Beyond the image circle the iteration would end at the rim: theta_max.
        t = np.full_like(rho, self.theta_max)
        t[inside] = self._theta_of(rho[inside])
        valid = (np.abs(self._m(t) - rho) * self.fx < 1e-9) & _in_frame(
            p[..., 0], p[..., 1], self.width, self.height
        )
        valid &= inside
        safe = np.where(rho > 0, rho, 1.0)
        s = np.sin(t) / safe
        rays = np.stack([ux * s, uy * s, np.cos(t)], axis=-1)
        return rays.astype(p.dtype), valid
