"""Stage 6: dense correspondences where features are sparse, by DIS optical flow.

Alignment accuracy is limited by how densely the overlap is covered by matches, not by the
warp model. Once the DF image is pre-aligned to FF by the first warp, the remaining
displacement in the overlap is small and smooth (residual distortion and parallax), which
dense inverse-search optical flow recovers to a fraction of a pixel even on weak texture.
A flow vector is kept only where it passes a forward-backward consistency check; DIS's
variational refinement carries the flow into weak texture, and the aligner's robust refit
drops the vectors that no smooth warp explains.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .features import Matches, SiftMatcher
from .mesh import MeshWarp


@dataclass(frozen=True)
class FlowDensifier:
    """``spacing``: px between sampled correspondences; ``consistency``: max forward-backward
    disagreement in px; ``margin``: px kept clear of the overlap's border."""

    spacing: int = 6
    consistency: float = 1.0
    margin: int = 4

    def correspondences(
        self,
        ff: np.ndarray,
        df: np.ndarray,
        df_mesh: MeshWarp,
        ff_valid: np.ndarray,
        df_valid: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(ff_points, df_points), both (N, 2), over the overlap of FF with the warped DF.

        ``df_mesh`` maps DF pixels to FF pixel coordinates (the pre-alignment).
        """
        h, w = ff.shape[:2]
        map_x, map_y = df_mesh.inverse_maps((w, h), df_valid)
        ff_gray = cv2.cvtColor(ff, cv2.COLOR_BGR2GRAY)
        df_gray = cv2.cvtColor(df, cv2.COLOR_BGR2GRAY)
        warped = cv2.remap(df_gray, map_x, map_y, cv2.INTER_LINEAR, borderValue=0)
        seen = cv2.remap(df_valid.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST) > 0
        overlap = seen & (map_x >= 0) & ff_valid
        overlap = (
            cv2.erode(overlap.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=self.margin)
            > 0
        )
        if overlap.sum() < 100:
            return np.zeros((0, 2)), np.zeros((0, 2))
        # Outside the overlap the flow would chase black borders; fill it with FF itself.
        warped = np.where(overlap, warped, ff_gray)
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        forward = dis.calc(ff_gray, warped, None)
        backward = dis.calc(warped, ff_gray, None)
        ys, xs = np.mgrid[
            self.margin : h - self.margin : self.spacing,
            self.margin : w - self.margin : self.spacing,
        ]
        xs, ys = xs.ravel(), ys.ravel()
        keep = overlap[ys, xs]
        xs, ys = xs[keep], ys[keep]
        f = forward[ys, xs]
        tx = (xs + f[:, 0]).astype(np.float32)
        ty = (ys + f[:, 1]).astype(np.float32)
        back = cv2.remap(backward, tx[:, None], ty[:, None], cv2.INTER_LINEAR)[:, 0]
        consistent = np.linalg.norm(f + back, axis=1) < self.consistency
        df_x = cv2.remap(map_x, tx[:, None], ty[:, None], cv2.INTER_LINEAR)[:, 0]
        df_y = cv2.remap(map_y, tx[:, None], ty[:, None], cv2.INTER_LINEAR)[:, 0]
        inside = overlap[
            np.clip(np.round(ty).astype(int), 0, h - 1), np.clip(np.round(tx).astype(int), 0, w - 1)
        ]
        good = consistent & inside & (df_x >= 0) & (df_y >= 0)
        ff_pts = np.stack([xs[good], ys[good]], axis=1).astype(np.float64)
        df_pts = np.stack([df_x[good], df_y[good]], axis=1).astype(np.float64)
        return ff_pts, df_pts


@dataclass(frozen=True)
class PrewarpMatcher:
    """Guided re-matching: SIFT again between FF and the DF image pre-warped into FF's frame.

    After the first warp the two views have nearly the same local geometry, so descriptors
    that failed across the fisheye's compression now match; candidates must lie within
    ``radius`` px of each other on FF's frame. The DF points are mapped back to DF pixels
    through the pre-warp's own inverse map.
    """

    matcher: SiftMatcher
    radius: float = 40.0

    def matches(
        self,
        ff: np.ndarray,
        df: np.ndarray,
        df_mesh: MeshWarp,
        ff_valid: np.ndarray,
        df_valid: np.ndarray,
        ff_features: tuple[np.ndarray, np.ndarray],
    ) -> Matches:
        h, w = ff.shape[:2]
        map_x, map_y = df_mesh.inverse_maps((w, h), df_valid)
        warped = cv2.remap(df, map_x, map_y, cv2.INTER_LINEAR, borderValue=0)
        seen = cv2.remap(df_valid.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST) > 0
        overlap = seen & (map_x >= 0) & ff_valid
        if overlap.sum() < 100:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        pts, desc = self.matcher.detect(
            warped, cv2.erode(overlap.astype(np.uint8), np.ones((9, 9)))
        )
        ff_pts, ff_desc = ff_features
        found = self.matcher.match_descriptors(ff_pts, ff_desc, pts, desc, radius=self.radius)
        x = found.df[:, 0:1].astype(np.float32)
        y = found.df[:, 1:2].astype(np.float32)
        df_x = cv2.remap(map_x, x, y, cv2.INTER_LINEAR)[:, 0]
        df_y = cv2.remap(map_y, x, y, cv2.INTER_LINEAR)[:, 0]
        ok = (df_x >= 0) & (df_y >= 0)
        df_pts = np.stack([df_x, df_y], axis=1).astype(np.float64)
        return Matches(found.ff[ok], df_pts[ok], found.score[ok])
