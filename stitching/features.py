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


class SiftMatcher:
    """SIFT keypoints (OpenCV main module), Lowe's ratio test and a mutual-nearest check.

    Descriptor distances are one float32 GEMM (||a||^2 + ||b||^2 - 2 a.b), which on one core
    beats a brute-force matcher run twice for the mutual check.
    """

    def __init__(self, max_features: int = 4000, ratio: float = 0.8, contrast: float = 0.02):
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

    def match(
        self, ff: np.ndarray, df: np.ndarray, ff_mask: np.ndarray, df_mask: np.ndarray
    ) -> Matches:
        ff_pts, ff_desc = self.detect(ff, ff_mask)
        df_pts, df_desc = self.detect(df, df_mask)
        if len(ff_pts) < 2 or len(df_pts) < 2:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        d2 = (
            (ff_desc**2).sum(1)[:, None]
            + (df_desc**2).sum(1)[None, :]
            - 2.0 * (ff_desc @ df_desc.T)
        )
        np.maximum(d2, 0.0, out=d2)
        best_two = np.argpartition(d2, 1, axis=1)[:, :2]
        rows = np.arange(len(ff_pts))
        first = d2[rows, best_two[:, 0]]
        second = d2[rows, best_two[:, 1]]
        swap = second < first
        nearest = np.where(swap, best_two[:, 1], best_two[:, 0])
        first, second = np.minimum(first, second), np.maximum(first, second)
        ratio = np.sqrt(first / np.maximum(second, 1e-12))
        mutual = np.argmin(d2, axis=0)[nearest] == rows
        keep = mutual & (ratio < self.ratio)
        return Matches(ff_pts[keep], df_pts[nearest[keep]], ratio[keep])
