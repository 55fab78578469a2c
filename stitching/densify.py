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
from .mesh import MeshWarp, resample, sample


@dataclass(frozen=True)
class FlowDensifier:
    """``spacing``: px between sampled correspondences in FF's frame (``df_spacing`` in DF's,
    where the fisheye compresses the overlap), widened so that no frame yields more than
    ``max_points`` samples: the warp's fit costs in proportion to the correspondences, and
    the Moving DLT kernel (sigma 12 px) already averages over ~20 of them at 6 px spacing,
    so a large overlap gains nothing from more. ``consistency``: max forward-backward
    disagreement in px; ``margin``: px kept clear of the overlap's border."""

    spacing: int = 6
    consistency: float = 1.0
    margin: int = 4
    df_spacing: int = 4
    max_points: int = 1500

    def correspondences(
        self,
        ff: np.ndarray,
        df: np.ndarray,
        df_mesh: MeshWarp,
        ff_valid: np.ndarray,
        df_valid: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(ff_points, df_points), both (N, 2): flow computed in FF's frame and in DF's.

        Each frame puts the other image's border inside the picture, where flow patches
        straddle it; in its own frame an image's border is the picture's edge, which DIS
        handles. So the FF-frame flow serves the overlap near FF's edges and the DF-frame
        flow the overlap near the fisheye's rim.
        """
        a_ff, a_df = self.in_ff_frame(ff, df, df_mesh, ff_valid, df_valid)
        b_ff, b_df = self.in_df_frame(ff, df, df_mesh, ff_valid, df_valid)
        return np.concatenate([a_ff, b_ff]), np.concatenate([a_df, b_df])

    def in_df_frame(self, ff, df, df_mesh, ff_valid, df_valid):
        """Correspondences from DIS flow between DF and FF resampled into DF's frame."""
        fh, fw = ff.shape[:2]
        map_x, map_y = df_mesh.forward_maps()
        inside = (map_x >= 0) & (map_x <= fw - 1) & (map_y >= 0) & (map_y <= fh - 1)
        ff_pts, df_pts = self._track(
            cv2.cvtColor(df, cv2.COLOR_BGR2GRAY),
            df_valid & inside,
            ff,
            ff_valid,
            map_x,
            map_y,
            self.df_spacing,
            margin=2,
        )
        return df_pts, ff_pts

    def in_ff_frame(
        self,
        ff: np.ndarray,
        df: np.ndarray,
        df_mesh: MeshWarp,
        ff_valid: np.ndarray,
        df_valid: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Correspondences from DIS flow between FF and DF pre-warped into FF's frame.

        ``df_mesh`` maps DF pixels to FF pixel coordinates (the pre-alignment).
        """
        h, w = ff.shape[:2]
        map_x, map_y = df_mesh.inverse_maps((w, h), df_valid)
        return self._track(
            cv2.cvtColor(ff, cv2.COLOR_BGR2GRAY),
            ff_valid,
            df,
            df_valid,
            map_x,
            map_y,
            self.spacing,
            margin=self.margin,
        )

    def _track(self, frame, frame_valid, other, other_valid, map_x, map_y, spacing, margin):
        """Flow from ``frame`` to ``other`` resampled into it by (map_x, map_y).

        Returns (points in ``frame``, the matching points in ``other``) for the points of a
        grid of ``spacing`` px (or wider, see ``max_points``) inside the overlap whose flow
        passes the forward-backward check and lands inside the overlap again.
        """
        h, w = frame.shape
        warped, shown = resample(cv2.cvtColor(other, cv2.COLOR_BGR2GRAY), other_valid, map_x, map_y)
        overlap = (shown & frame_valid).astype(np.uint8)
        overlap = cv2.erode(overlap, np.ones((3, 3), np.uint8), iterations=margin) > 0
        if overlap.sum() < 100:
            return np.zeros((0, 2)), np.zeros((0, 2))
        # Outside the overlap the flow would chase black borders; fill it with the frame.
        warped = np.where(overlap, warped, frame)
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        forward, backward = dis.calc(frame, warped, None), dis.calc(warped, frame, None)
        stride = max(spacing, int(np.ceil(np.sqrt(overlap.sum() / self.max_points))))
        ys, xs = np.mgrid[margin : h - margin : stride, margin : w - margin : stride]
        keep = overlap[ys, xs]
        xs, ys = xs[keep], ys[keep]
        f = forward[ys, xs]
        tx = (xs + f[:, 0]).astype(np.float32)
        ty = (ys + f[:, 1]).astype(np.float32)
        consistent = np.linalg.norm(f + sample(backward, tx, ty), axis=1) < self.consistency
        other_x, other_y = sample(map_x, tx, ty), sample(map_y, tx, ty)
        landed = overlap[
            np.clip(np.round(ty).astype(int), 0, h - 1),
            np.clip(np.round(tx).astype(int), 0, w - 1),
        ]
        good = consistent & landed & (other_x >= 0) & (other_y >= 0)
        frame_pts = np.stack([xs[good], ys[good]], axis=1).astype(np.float64)
        other_pts = np.stack([other_x[good], other_y[good]], axis=1).astype(np.float64)
        return frame_pts, other_pts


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
        warped, shown = resample(df, df_valid, map_x, map_y)
        inside = cv2.erode((shown & ff_valid).astype(np.uint8), np.ones((9, 9)))
        if inside.sum() < 100:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        # SIFT over the overlap's bounding box only: its pyramid is most of the cost.
        x0, y0, bw, bh = cv2.boundingRect(inside)
        box = np.s_[y0 : y0 + bh, x0 : x0 + bw]
        pts, desc = self.matcher.detect(warped[box], inside[box] > 0)
        pts = pts + (x0, y0)
        ff_pts, ff_desc = ff_features
        found = self.matcher.match_descriptors(ff_pts, ff_desc, pts, desc, radius=self.radius)
        x, y = found.df[:, 0], found.df[:, 1]
        df_x, df_y = sample(map_x, x, y), sample(map_y, x, y)
        ok = (df_x >= 0) & (df_y >= 0)
        df_pts = np.stack([df_x, df_y], axis=1).astype(np.float64)
        return Matches(found.ff[ok], df_pts[ok], found.score[ok])
