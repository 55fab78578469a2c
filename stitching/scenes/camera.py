"""What a real camera does to the light a lens gathers: exposure, white balance, sensor noise
and compression, so that the bench's two views differ as two real cameras' images do.

Order as in a camera pipeline: exposure gain on the light, saturating (the views are
sRGB-encoded; a stop doubles the light, which multiplies their grey levels by about 1.37:
doubling the grey levels would be 2.2 stops); sensor noise (Gaussian read noise plus
Poisson-like shot noise, in grey levels of the 0-255 scale); white-balance gains per channel
on the grey levels; then JPEG compression. Truth and geometry do not change.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["CameraResponse", "random_response"]


@dataclass(frozen=True)
class CameraResponse:
    """``ev``: exposure in stops (the light times 2**ev); ``wb``: (b, g, r) channel gains;
    ``read_noise`` (grey levels, std) and ``shot_noise`` (std = shot_noise * sqrt(level));
    ``jpeg``: JPEG quality 1-100, or None for none."""

    ev: float = 0.0
    wb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    read_noise: float = 0.0
    shot_noise: float = 0.0
    jpeg: int | None = None

    def apply(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The (H, W, 3) uint8 BGR ``image`` as this camera would deliver it (uint8)."""
        level = cv2.LUT(image, self._exposure_lut())
        std = np.sqrt(self.read_noise**2 + self.shot_noise**2 * level)
        level += std * rng.standard_normal(image.shape, dtype=np.float32)
        level *= np.asarray(self.wb, np.float32)
        out = np.clip(np.rint(level), 0, 255).astype(np.uint8)
        if self.jpeg is not None:
            ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg)])
            out = cv2.imdecode(data, cv2.IMREAD_COLOR)
        return out

    def _exposure_lut(self) -> np.ndarray:
        """(256,) float32: grey level v (0-255) exposed ``ev`` stops,
        ``255 * srgb_encode(min(1, 2**ev * srgb_decode(v / 255)))`` (IEC 61966-2-1)."""
        v = np.arange(256, dtype=np.float64) / 255.0
        light = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
        light = np.minimum(light * 2.0**self.ev, 1.0)
        encoded = np.where(light <= 0.0031308, 12.92 * light, 1.055 * light ** (1 / 2.4) - 0.055)
        return (255.0 * encoded).astype(np.float32)


def random_response(rng: np.random.Generator, max_ev: float = 1.0) -> CameraResponse:
    """A camera drawn at random: exposure within +-``max_ev`` stops, white-balance gains
    0.85-1.15 per channel, read noise 1-3 grey levels, shot noise 0.1-0.3, JPEG quality 70-92
    (what webcams and robot cameras stream)."""
    return CameraResponse(
        ev=float(rng.uniform(-max_ev, max_ev)),
        wb=tuple(float(g) for g in rng.uniform(0.85, 1.15, 3)),
        read_noise=float(rng.uniform(1.0, 3.0)),
        shot_noise=float(rng.uniform(0.1, 0.3)),
        jpeg=int(rng.integers(70, 93)),
    )
