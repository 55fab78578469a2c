"""Stage 2: multi-homography inlier selection (paper sec. 3.1.1, eq. 1).

A single global homography cannot explain matches between a wide-angle and a fisheye image:
the lens distortions make the mapping only *locally* projective. So instead of one RANSAC
model we generate M homography hypotheses from minimal samples (s = 4) by conditional
(guided) sampling, and keep every match that a well-supported hypothesis explains.

Guided sampling: each match i ranks the hypotheses by residual; h^i_{1:m} are its m best.
The conditional inlier probability of eq. 1, f(F_i, F_j) = |h^i_{1:m} ∩ h^j_{1:m}| / m, is high
for matches explained by the same hypotheses (same local surface patch), so after drawing a
first match at random the rest of the sample is drawn with probability proportional to the
product of f with the matches already drawn. After M0 purely random hypotheses the sampler
only proposes hypotheses made of mutually consistent matches.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .dlt import apply_homography, fit_homographies_minimal, fit_homography


@dataclass(frozen=True)
class InlierSelection:
    """Which matches are inliers, and the hypotheses that explain them."""

    mask: np.ndarray  # (N,) bool
    hypotheses: int  # number generated (M)
    models: int  # hypotheses kept in the greedy cover


def transfer_residuals(H: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """|H src - dst| in pixels for a stack of K homographies: (N, K); inf where undefined."""
    homogeneous = np.concatenate([src, np.ones((len(src), 1))], axis=1)
    mapped = np.einsum("kij,nj->nki", H, homogeneous)
    depth = mapped[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = mapped[..., :2] / depth[..., None]
        r = np.linalg.norm(xy - dst[:, None, :], axis=2)
    r[~(depth > 1e-12) | ~np.isfinite(r)] = np.inf
    return r


class MultiHomographyInliers:
    """Multi-homography inlier selection with the paper's parameters s=4, M0=10, M=500.

    ``threshold`` is the transfer error in destination pixels under which a match supports a
    hypothesis; ``min_support`` the number of new matches a hypothesis must explain to be kept;
    ``top_fraction`` sets m = ceil(top_fraction * hypotheses so far) in eq. 1; the preference
    lists are refreshed every ``refresh`` hypotheses.
    """

    def __init__(
        self,
        sample_size: int = 4,
        initial: int = 10,
        hypotheses: int = 500,
        threshold: float = 3.0,
        min_support: int = 8,
        top_fraction: float = 0.1,
        refresh: int = 20,
        max_matches: int = 1500,
        seed: int = 0,
    ):
        self.sample_size = sample_size
        self.initial = initial
        self.hypotheses = hypotheses
        self.threshold = threshold
        self.min_support = min_support
        self.top_fraction = top_fraction
        self.refresh = refresh
        self.max_matches = max_matches
        self.seed = seed

    def select(self, src: np.ndarray, dst: np.ndarray) -> InlierSelection:
        n = len(src)
        if n < self.sample_size + 4:
            return InlierSelection(np.zeros(n, bool), 0, 0)
        rng = np.random.default_rng(self.seed)
        # Matches beyond max_matches are only scored, not sampled: sampling cost is O(N^2).
        pool = np.arange(n) if n <= self.max_matches else rng.choice(n, self.max_matches, False)
        residuals = self._generate(src[pool], dst[pool], rng)
        models = self._cover(src, dst, pool, residuals)
        mask = np.zeros(n, bool)
        for H in models:
            mask |= transfer_residuals(H[None], src, dst)[:, 0] < self.threshold
        return InlierSelection(mask, residuals.shape[1], len(models))

    def _generate(self, src, dst, rng) -> np.ndarray:
        """Residuals (N, M) of the N pool matches to M guided hypotheses."""
        n, s = len(src), self.sample_size
        samples = [rng.choice(n, s, replace=False) for _ in range(self.initial)]
        residuals = transfer_residuals(self._fit(src, dst, samples), src, dst)
        while residuals.shape[1] < self.hypotheses:
            k = residuals.shape[1]
            m = max(1, int(np.ceil(self.top_fraction * k)))
            top = np.argpartition(residuals, m - 1, axis=1)[:, :m]
            preference = np.zeros((n, k), np.float32)
            np.put_along_axis(preference, top, 1.0, axis=1)
            batch = min(self.refresh, self.hypotheses - k)
            samples = self._guided_samples(preference, m, batch, rng)
            new = transfer_residuals(self._fit(src, dst, samples), src, dst)
            residuals = np.concatenate([residuals, new], axis=1)
        return residuals

    def _guided_samples(self, preference: np.ndarray, m: int, count: int, rng) -> np.ndarray:
        """(count, s) samples drawn together: each starts at a random match, and each next
        match j is drawn with probability proportional to the product over the matches i
        drawn so far of f(F_i, F_j) = |h^i_{1:m} ∩ h^j_{1:m}| / m (eq. 1), which is
        ``preference @ preference[i] / m`` for the 0/1 rows of top-m hypotheses (a sample
        whose weights all vanish goes on uniformly)."""
        n, s = len(preference), self.sample_size
        # The random numbers in the order one sample after another would draw them, so the
        # hypotheses do not depend on how many are drawn together.
        draws = np.array(
            [[rng.integers(n)] + [rng.random() for _ in range(s - 1)] for _ in range(count)]
        )
        rows = np.arange(count)
        chosen = np.empty((count, s), int)
        chosen[:, 0] = draws[:, 0]
        weight = np.ones((count, n))
        for j in range(1, s):
            weight *= (preference @ preference[chosen[:, j - 1]].T).T / m
            weight[rows[:, None], chosen[:, :j]] = 0.0
            dead = weight.sum(axis=1) <= 0
            weight[dead] = 1.0
            weight[rows[dead, None], chosen[dead, :j]] = 0.0
            cumulative = np.cumsum(weight, axis=1)
            # Inverse-CDF draws, one per sample.
            drawn = draws[:, j] * cumulative[:, -1]
            chosen[:, j] = np.minimum((cumulative <= drawn[:, None]).sum(axis=1), n - 1)
        return chosen

    @staticmethod
    def _fit(src, dst, samples) -> np.ndarray:
        idx = np.asarray(samples)
        return fit_homographies_minimal(src[idx], dst[idx])

    def _cover(self, src, dst, pool, residuals) -> list[np.ndarray]:
        """Greedy cover: repeatedly keep the hypothesis explaining most unexplained matches,
        re-fitted by DLT to its support (which grows the set a minimal sample found)."""
        support = residuals < self.threshold
        explained = np.zeros(len(pool), bool)
        models: list[np.ndarray] = []
        while True:
            gain = (support & ~explained[:, None]).sum(axis=0)
            best = int(np.argmax(gain))
            if gain[best] < self.min_support:
                return models
            members = support[:, best]
            H = fit_homography(src[pool[members]], dst[pool[members]])
            refit = np.linalg.norm(apply_homography(H, src[pool]) - dst[pool], axis=1)
            grown = np.nan_to_num(refit, nan=np.inf) < self.threshold
            if grown.sum() < members.sum():
                # The refit drifted (a few members far apart): keep the minimal-sample model.
                grown = members
                H = fit_homography(src[pool[members]], dst[pool[members]])
            models.append(H)
            explained |= grown
            support[:, best] = False


def locally_inconsistent(points: np.ndarray, residual: np.ndarray, k: int = 8, tol: float = 3.0):
    """(N,) bool: True where a correspondence's residual vector disagrees with its neighbours'.

    ``residual[i]`` (px) is what a smooth model leaves of correspondence i, e.g. the lens
    prior's prediction minus the match. Lens-model error and parallax make that residual a
    smooth field over the image, while a wrong match (a repeated texture, a cluster that one
    wrong hypothesis explains) is off by far more than its ``k`` nearest neighbours in
    ``points``: flagged when |r_i - median_j r_j| > ``tol`` px, j over the neighbours.
    """
    n = len(points)
    if n <= k:
        return np.zeros(n, bool)
    p = np.ascontiguousarray(points, np.float32)
    # A brute-force matcher on 2-D "descriptors" is OpenCV's k-nearest-neighbour search.
    rows = cv2.BFMatcher(cv2.NORM_L2).knnMatch(p, p, k=k + 1)
    neighbours = np.array(
        [[m.trainIdx for m in row if m.trainIdx != i][:k] for i, row in enumerate(rows)]
    )
    centre = np.median(residual[neighbours], axis=1)
    return np.linalg.norm(residual - centre, axis=1) > tol
