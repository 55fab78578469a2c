"""Lens-model consensus: the true matches among putative ones when they are too few for the
multi-homography selection (:mod:`stitching.inliers`).

A wide fisheye compresses the overlap so much that SIFT may find only ~10 true matches among
~60, in a thin strip beside the robot's chin; local homographies then have too little
support each. But the two cameras share one optical centre up to a few centimetres, so once
the lenses are guessed, two correspondences fix the rotation between them, and every other
true match agrees with it to within the lenses' error and the parallax.

The guesses: an equidistant DF whose 180 or 200 degree field spans the short side, a
pinhole FF of 70, 100 or 130 degrees (:func:`lens_prior.guessed_lenses`). For each guess,
random pairs of matches give rotations by orthogonal Procrustes of their rays (2 x 2 rays,
det +1); each rotation is scored by the matches it maps within ``threshold`` px of their FF
point. The best hypothesis is refined as the rotation-only lens model (its focal lengths,
centres and FF distortion free) on its inliers, and the inliers are taken again at 0.6 of
the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .lens_prior import (
    CX_F,
    CY_F,
    F_F,
    ROT,
    LensPairPrior,
    df_rays,
    ff_rays,
    guessed_lenses,
    refined_rotation_only,
)

#: (DF field, FF field) guesses, degrees.
LENS_GUESSES = tuple((d, f) for d in (180.0, 200.0) for f in (70.0, 100.0, 130.0))


@dataclass(frozen=True)
class LensConsensus:
    """``threshold``: px (FF) within which a match agrees with a hypothesis; ``samples``:
    random pairs of matches tried per lens guess; ``min_inliers``: fewest agreeing matches
    that make a consensus."""

    threshold: float = 25.0
    samples: int = 300
    min_inliers: int = 8
    seed: int = 0

    @property
    def hypotheses(self) -> int:
        """Rotations scored in all."""
        return self.samples * len(LENS_GUESSES)

    def select(
        self,
        df_pts: np.ndarray,
        ff_pts: np.ndarray,
        df_size: tuple[int, int],
        ff_size: tuple[int, int],
    ) -> tuple[LensPairPrior, np.ndarray] | None:
        """(the refined rotation-only prior, (N,) bool inliers), or None when no hypothesis
        gathers ``min_inliers``."""
        if len(df_pts) < max(self.min_inliers, 2):
            return None
        rng = np.random.default_rng(self.seed)
        best_count, best = 0, None
        for df_fov, ff_fov in LENS_GUESSES:
            params = guessed_lenses(df_size, ff_size, df_fov, ff_fov)
            rays = df_rays(params[None], df_pts)[0][0]
            rotations = _sampled_rotations(rays, ff_rays(params, ff_pts), self.samples, rng)
            agree = _pinhole_errors(params, rotations, rays, ff_pts) < self.threshold
            k = int(np.argmax(agree.sum(axis=1)))
            if agree[k].sum() > best_count:
                params[ROT] = cv2.Rodrigues(rotations[k])[0].ravel()
                best_count, best = int(agree[k].sum()), (params, agree[k])
        if best_count < self.min_inliers:
            return None
        params, inliers = best
        for threshold in (self.threshold, 0.6 * self.threshold):
            params = refined_rotation_only(
                df_pts[inliers], ff_pts[inliers], params, df_size, ff_size
            )
            prior = LensPairPrior(params, 0.0, "division")
            error = np.linalg.norm(prior.map(df_pts) - ff_pts, axis=1)
            refit = np.nan_to_num(error, nan=np.inf) < threshold
            if refit.sum() < self.min_inliers:
                break
            inliers = refit
        rms = float(np.sqrt(np.mean(error[inliers] ** 2)))
        return LensPairPrior(params, rms, "division"), inliers


def _sampled_rotations(a: np.ndarray, b: np.ndarray, count: int, rng) -> np.ndarray:
    """(count, 3, 3) rotations R with R a_i ~ b_i for random pairs i of the (N, 3) rays."""
    pairs = np.stack([rng.choice(len(a), 2, replace=False) for _ in range(count)])
    left, _, right = np.linalg.svd(np.einsum("kni,knj->kij", b[pairs], a[pairs]))
    flip = np.ones((count, 3))
    flip[:, 2] = np.sign(np.linalg.det(left @ right))
    return (left * flip[:, None, :]) @ right


def _pinhole_errors(params, rotations, rays, ff_pts) -> np.ndarray:
    """(K, N) px from each FF point to its DF ray turned by each of K rotations and
    projected by ``params``'s pinhole FF (inf behind FF)."""
    v = np.einsum("kij,nj->kni", rotations, rays)
    ahead = v[..., 2] > 1e-6
    with np.errstate(invalid="ignore", divide="ignore"):
        u = params[F_F] * v[..., :2] / v[..., 2:3] + params[[CX_F, CY_F]]
    error = np.linalg.norm(u - ff_pts[None], axis=2)
    return np.where(ahead, error, np.inf)
