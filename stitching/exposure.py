"""Exposure compensation between the two cameras (docs/design.md step 10).

The FF camera is the reference (it shows the people the operator talks to); the DF image is
scaled by one gain (or, with ``per_channel=True``, one gain per channel: a white-balance
difference too, through a lookup table) so that both agree in the overlap. The gain is
estimated on each frame from pixel pairs sampled in the overlap, robustly (pairs that disagree
strongly -- a person seen by one camera only -- are dropped), and smoothed over time in the log
domain with a bounded step per frame, so it follows a lighting change within about a second
but never flickers.
"""

from __future__ import annotations

import cv2
import numpy as np


class GainCompensator:
    """Gain of DF relative to FF (one for all channels, or per channel).

    ``smoothing`` is the weight of the new estimate in the exponential moving average (1 =
    no smoothing); ``max_step`` bounds the change of log gain per frame after the first;
    ``limits`` bounds the gain itself.
    """

    def __init__(
        self,
        smoothing: float = 0.1,
        max_step: float = 0.02,
        limits: tuple[float, float] = (0.5, 2.0),
        outlier_log_ratio: float = 0.25,
        per_channel: bool = False,
    ):
        if not 0 < smoothing <= 1:
            raise ValueError(f"smoothing must be in (0, 1], got {smoothing}")
        self.smoothing = float(smoothing)
        self.max_step = float(max_step)
        self.limits = (float(limits[0]), float(limits[1]))
        self.outlier_log_ratio = float(outlier_log_ratio)
        self.per_channel = bool(per_channel)
        self._log_gain: np.ndarray | None = None
        self._lut = np.arange(256, dtype=np.uint8).reshape(1, 256, 1).repeat(3, axis=2)
        self._lut_gain = np.ones(3)

    @property
    def gains(self) -> np.ndarray:
        """Current (3,) gains applied to DF (B, G, R)."""
        return np.exp(self._log_gain) if self._log_gain is not None else np.ones(3)

    def reset(self) -> None:
        self._log_gain = None

    @staticmethod
    def estimate(
        ff: np.ndarray, df: np.ndarray, outlier_log_ratio: float = 0.25, per_channel: bool = False
    ) -> np.ndarray | None:
        """log(sum FF / sum DF) over corresponding (N, 3) uint8 samples: (3,) per channel or
        the same value three times; None when too few samples are usable.

        Pairs with a black or saturated channel, and pairs whose grey ratio is more than
        ``outlier_log_ratio`` (log units) from the median ratio, are left out; when that leaves
        fewer than half the pairs the two images do not show the same thing there (a person
        close to one camera, the robot's own body) and there is no estimate.
        """
        f = ff.astype(np.float32)
        d = df.astype(np.float32)
        f0, f1, f2 = f[:, 0], f[:, 1], f[:, 2]
        d0, d1, d2 = d[:, 0], d[:, 1], d[:, 2]
        lo = np.minimum(np.minimum(np.minimum(f0, f1), np.minimum(f2, d0)), np.minimum(d1, d2))
        hi = np.maximum(np.maximum(np.maximum(f0, f1), np.maximum(f2, d0)), np.maximum(d1, d2))
        fs = f0 + f1 + f2
        ds = d0 + d1 + d2
        ok = (lo > 8) & (hi < 247)
        if np.count_nonzero(ok) < 32:
            return None
        ratio = np.log(fs[ok] / ds[ok])
        keep = np.abs(ratio - np.median(ratio)) < outlier_log_ratio
        if np.count_nonzero(keep) < max(32, len(ratio) // 2):
            return None
        if not per_channel:
            return np.full(3, np.log(fs[ok][keep].sum() / ds[ok][keep].sum()))
        f, d = f[ok][keep], d[ok][keep]
        return np.log(f.sum(axis=0) / d.sum(axis=0))

    def update(self, ff_samples: np.ndarray, df_samples: np.ndarray) -> np.ndarray:
        """Fold in one frame's corresponding overlap samples; returns the smoothed gains."""
        new = self.estimate(ff_samples, df_samples, self.outlier_log_ratio, self.per_channel)
        if new is not None:
            lo, hi = np.log(self.limits[0]), np.log(self.limits[1])
            new = np.clip(new, lo, hi)
            if self._log_gain is None:
                self._log_gain = new
            else:
                step = self.smoothing * (new - self._log_gain)
                self._log_gain = self._log_gain + np.clip(step, -self.max_step, self.max_step)
        return self.gains

    def apply(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``image`` (BGR uint8) with the current gains; the image itself when they are ~1."""
        gains = self.gains
        if np.all(np.abs(gains - 1.0) < 2e-3):
            return image
        if not self.per_channel:
            return cv2.convertScaleAbs(image, dst=out, alpha=float(gains[0]))
        if np.any(np.abs(gains - self._lut_gain) > 1e-4):
            levels = np.arange(256, dtype=np.float64)[:, None] * gains[None, :]
            self._lut = np.clip(np.rint(levels), 0, 255).astype(np.uint8).reshape(1, 256, 3)
            self._lut_gain = gains
        return cv2.LUT(image, self._lut, dst=out)
