"""Stage 1: keypoints, descriptors and putative matches between the FF and DF images."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Matches:
    """Putative correspondences: ``ff[i]`` in the FF image matches ``df[i]`` in the DF image.

    Both (N, 2) float64 pixel coordinates; ``score`` is the descriptor distance ratio
    (best / second best, lower is more distinctive).
    """

    ff: np.ndarray
    df: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return len(self.ff)

    def subset(self, keep: np.ndarray) -> Matches:
        return Matches(self.ff[keep], self.df[keep], self.score[keep])

    def concat(self, other: Matches) -> Matches:
        return Matches(
            np.concatenate([self.ff, other.ff]),
            np.concatenate([self.df, other.df]),
            np.concatenate([self.score, other.score]),
        )


class SiftMatcher:
    """SIFT keypoints (OpenCV main module), Lowe's ratio test and a mutual-nearest check.

    Descriptor distances are one float32 GEMM (||a||^2 + ||b||^2 - 2 a.b), which on one core
    beats a brute-force matcher run twice for the mutual check. ``max_features`` keeps the
    strongest responses: the descriptors, not the pyramid, are most of SIFT's cost (0.12 of
    0.20 s for 4000 in a 640x480 image, on one core), and past the first warp the dense flow
    supplies the correspondences, so 2500 align as accurately as 4000 (``bench align``).
    """

    def __init__(self, max_features: int = 2500, ratio: float = 0.8, contrast: float = 0.02):
        self.max_features = max_features
        self.ratio = ratio
        self.contrast = contrast

    def detect(self, image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) keypoint positions and (N, 128) float32 descriptors inside ``mask``."""
        sift = cv2.SIFT_create(nfeatures=self.max_features, contrastThreshold=self.contrast)
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        keypoints, descriptors = sift.detectAndCompute(gray, mask.astype(np.uint8) * 255)
        if descriptors is None or len(keypoints) == 0:
            return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
        points = np.array([k.pt for k in keypoints], dtype=np.float64)
        return points, descriptors.astype(np.float32)

    def match_descriptors(
        self,
        ff_pts: np.ndarray,
        ff_desc: np.ndarray,
        df_pts: np.ndarray,
        df_desc: np.ndarray,
        radius: float | None = None,
    ) -> Matches:
        """Ratio test and mutual check; with ``radius``, only pairs at most that many pixels
        apart compete (guided matching, for DF points already warped into FF's frame)."""
        if len(ff_pts) < 2 or len(df_pts) < 2:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        # Squared distances ||a||^2 + ||b||^2 - 2 a.b, built in place (the matrix is large).
        d2 = ff_desc @ df_desc.T
        d2 *= -2.0
        d2 += (df_desc**2).sum(1)[None, :]
        d2 += (ff_desc**2).sum(1)[:, None]
        np.maximum(d2, 0.0, out=d2)
        if radius is not None:
            a, b = ff_pts.astype(np.float32), df_pts.astype(np.float32)
            gap2 = (a[:, None, 0] - b[None, :, 0]) ** 2
            gap2 += (a[:, None, 1] - b[None, :, 1]) ** 2
            d2[gap2 > radius**2] = np.inf
        rows = np.arange(len(ff_pts))
        # Row and column minima are contiguous reductions; argmin along columns is not.
        nearest = np.argmin(d2, axis=1)
        first = d2[rows, nearest]
        column_min = d2.min(axis=0)
        d2[rows, nearest] = np.inf
        second = d2.min(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.sqrt(first / np.maximum(second, 1e-12))
        ratio[~np.isfinite(first)] = np.inf
        ratio[np.isfinite(first) & ~np.isfinite(second)] = 0.0
        mutual = first <= column_min[nearest]
        keep = mutual & (ratio < self.ratio) & np.isfinite(first)
        return Matches(ff_pts[keep], df_pts[nearest[keep]], ratio[keep])
