"""The alignment's estimate of its own error, from correspondences it was not fitted to
(:meth:`stitching.align.Aligner.holdout` predicts each from the warp built without it) and,
where the overlap is out of the reach of that cross-validation, from what the independent
feature matches alone predict there (:func:`unsupported_gaps`): the summary that goes into
``stats["holdout_px"]`` and the map of where the warp is unsure."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .dlt import apply_homography, moving_dlt

#: A held-out correspondence predicted this far off (DF px) is a wrong match, not a measure
#: of the warp's error, as long as such are at most GROSS_SHARE of them.
GROSS_PX = 30.0
GROSS_SHARE = 0.01

#: Cell (FF px) of the held-out error map in stats["holdout_px"]["map"].
HOLDOUT_CELL = 32

#: Spacing (DF px) of the samples of the overlap in :func:`unsupported_gaps`.
OVERLAP_STEP = 8
#: Fewest feature correspondences a feature-only prediction is made from.
MIN_FEATURES = 8


@dataclass(frozen=True)
class Unsupported:
    """The overlap, sampled every OVERLAP_STEP DF px, and its part the blocked cross-validation
    cannot vouch for. ``weights``: |det J| of the warp at each sample (FF px^2 per DF px^2), so
    that sums over samples are sums over FF's pixels, as the true error is (one per FF pixel
    that DF sees); ``far``: the samples farther than the cross-validation's reach from every
    feature correspondence; ``gaps``: at those, |warp(p) - f(p)| / sqrt|det J| (DF px), f the
    warp the feature correspondences alone predict (0 elsewhere)."""

    weights: np.ndarray
    far: np.ndarray
    gaps: np.ndarray

    @property
    def area(self) -> float:
        """The overlap's area in FF px^2: each sample stands for OVERLAP_STEP^2 DF px^2."""
        return float(self.weights.sum()) * OVERLAP_STEP**2

    @property
    def share(self) -> float:
        """The FF-area share of the overlap that is far from every feature correspondence."""
        total = float(self.weights.sum())
        return float(self.weights[self.far].sum()) / total if total > 0 else 0.0

    def mean_square(self) -> float:
        """sum w g^2 / sum w over the whole overlap (DF px^2)."""
        total = float(self.weights.sum())
        return float((self.weights * self.gaps**2).sum()) / total if total > 0 else 0.0


def overlap_samples(df_mesh, prior, df_valid: np.ndarray, ff_valid: np.ndarray):
    """(points, weights): the DF pixels on an OVERLAP_STEP grid that are valid and that both
    the warp and the lens prior (when there is one) put on a valid FF pixel, and |det J| of
    the warp there. Where only the warp puts DF inside FF, it is handing over to its far-field
    similarity and squeezes DF against FF's edge: not a view the cameras share."""
    h, w = df_valid.shape
    s = OVERLAP_STEP
    ys, xs = np.mgrid[s // 2 : h : s, s // 2 : w : s]
    keep = df_valid[ys, xs]
    points = np.stack([xs[keep], ys[keep]], axis=1).astype(np.float64)
    inside = _on_valid(df_mesh.map_points(points), ff_valid)
    if prior is not None:
        inside &= _on_valid(prior.map(points), ff_valid)
    points = points[inside]
    weights = np.abs(np.linalg.det(df_mesh.jacobians(points))) if len(points) else np.zeros(0)
    return points, np.nan_to_num(weights)


def _on_valid(pts: np.ndarray, valid: np.ndarray) -> np.ndarray:
    h, w = valid.shape
    with np.errstate(invalid="ignore"):
        r = np.round(np.nan_to_num(pts, nan=-1.0)).astype(int)
        ok = (r[:, 0] >= 0) & (r[:, 0] < w) & (r[:, 1] >= 0) & (r[:, 1] < h)
    ok[ok] = valid[r[ok, 1], r[ok, 0]]
    return ok


def unsupported_gaps(
    df_mesh, warp, prior, feat_df, feat_ff, df_valid, ff_valid, reach: float
) -> Unsupported:
    """Where the overlap is farther than ``reach`` DF px from every feature correspondence
    (``feat_df`` -> ``feat_ff``, matched by descriptor), how far the warp is from what those
    alone predict.

    The blocked cross-validation holds out squares of 2 ``reach`` px, so it measures the warp
    up to ``reach`` from the data it was fitted to; beyond that it says nothing. There the
    warp rests on dense flow and on the lens prior's extrapolation, and the flow was found
    around the warp itself (its pre-warp), so where it is weak (texture-poor ground, a
    fisheye's rim, the border of the overlap) it confirms the warp instead of testing it.
    The feature matches are the independent evidence: f(p) = H(p) q(p), the Moving DLT
    (eqs. 6-7, ``warp.sigma``, ``warp.gamma``) from the prior's image q of the feature points
    to their FF points (without a prior, q is the identity), evaluated at p. The gap is
    charged to the warp in full: where f is right, the warp is off by the gap; where the
    flow only confirmed the prior's extrapolation, both are off and the gap is a floor."""
    points, weights = overlap_samples(df_mesh, prior, df_valid, ff_valid)
    far = np.zeros(len(points), bool)
    gaps = np.zeros(len(points))
    source = (lambda p: prior.map(p)) if prior is not None else (lambda p: p)
    rectified = source(feat_df) if len(feat_df) else np.zeros((0, 2))
    usable = np.isfinite(rectified).all(axis=1)
    if len(points) == 0 or usable.sum() < MIN_FEATURES:
        return Unsupported(weights, far, gaps)
    h, w = df_valid.shape
    seeds = np.ones((h, w), np.uint8)
    f = np.clip(np.round(feat_df[usable]).astype(int), 0, [w - 1, h - 1])
    seeds[f[:, 1], f[:, 0]] = 0
    distance = cv2.distanceTransform(seeds, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    far = distance[points[:, 1].astype(int), points[:, 0].astype(int)] > reach
    at = source(points[far])
    known = np.isfinite(at).all(axis=1)
    predicted = np.full((len(at), 2), np.nan)
    if known.any():
        H = moving_dlt(rectified[usable], feat_ff[usable], at[known], warp.sigma, warp.gamma)
        predicted[known] = apply_homography(H, at[known])
    scale = np.sqrt(np.maximum(weights[far], 1e-12))
    gap = np.linalg.norm(df_mesh.map_points(points[far]) - predicted, axis=1) / scale
    # No feature-only prediction (behind the prior's horizon): nothing to compare with.
    gaps[far] = np.nan_to_num(gap, nan=0.0, posinf=0.0)
    return Unsupported(weights, far, gaps)


def holdout_summary(
    errors: np.ndarray, ff_pts: np.ndarray, ff_size, unsupported: Unsupported | None = None
) -> dict:
    """``stats["holdout_px"]`` from the held-out errors (DF px, NaN: not predicted) and the
    overlap's ``unsupported`` part.

    The cross-validation's figures, ``cv_rms`` and ``cv_p90``: RMS and p90 over the
    correspondences the warp predicts within GROSS_PX, when those it misses by more are at
    most GROSS_SHARE of them (``gross`` counts them). One wrong match in a few hundred,
    predicted 100 px off, says nothing of the warp's error but would swamp the RMS; more of
    them are a region the warp gets wrong, and they all count.

    ``rms`` and ``p90`` cover the whole overlap, as the true error does: over its samples p
    (FF-area weights w_p, gaps g_p, 0 where the cross-validation reaches),
    rms^2 = cv_rms^2 + sum w_p g_p^2 / sum w_p, the held-out error where the data are and,
    beyond, that plus the gap (interpolation and extrapolation error, independent), and p90
    is the w-weighted 90th percentile of sqrt(cv_p90^2 + g_p^2). ``unsupported_share``: the
    share of w beyond the cross-validation's reach; ``unsupported_gap``: the RMS gap there;
    ``overlap_share``: the overlap's area, the one these figures cover, as a share of FF's."""
    known = np.isfinite(errors)
    e = errors[known]
    gross = e > GROSS_PX
    used = e[~gross] if len(e) and gross.mean() <= GROSS_SHARE else e
    rms = float(np.sqrt(np.mean(used**2))) if len(used) else float("inf")
    p90 = float(np.percentile(used, 90)) if len(used) else float("inf")
    out = {"rms": rms, "p90": p90, "cv_rms": rms, "cv_p90": p90}
    if unsupported is not None and unsupported.weights.sum() > 0:
        u = unsupported
        out["rms"] = float(np.sqrt(rms**2 + u.mean_square()))
        out["p90"] = _weighted_percentile(np.sqrt(p90**2 + u.gaps**2), u.weights, 90.0)
        out["unsupported_share"] = u.share
        out["overlap_share"] = u.area / float(ff_size[0] * ff_size[1])
        far = u.weights[u.far].sum()
        out["unsupported_gap"] = (
            float(np.sqrt((u.weights[u.far] * u.gaps[u.far] ** 2).sum() / far)) if far > 0 else 0.0
        )
    out.update(n=int(known.sum()), gross=int(gross.sum()))
    out["map"] = holdout_map(ff_pts[known], e, ff_size)
    return out


def _weighted_percentile(values: np.ndarray, weights: np.ndarray, q: float) -> float:
    """The smallest value under which at least q % of the total weight lies."""
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    i = int(np.searchsorted(cumulative, q / 100.0 * cumulative[-1]))
    return float(values[order][min(i, len(values) - 1)])


def holdout_map(ff_pts: np.ndarray, errors: np.ndarray, ff_size) -> dict:
    """Where the model is unsure: the median held-out error (DF px) of the correspondences
    in each HOLDOUT_CELL x HOLDOUT_CELL square of the FF image, as JSON-ready rows (None
    where the square has none)."""
    cols, rows = (int(np.ceil(n / HOLDOUT_CELL)) for n in ff_size)
    cell = np.clip((ff_pts // HOLDOUT_CELL).astype(int), 0, [cols - 1, rows - 1])
    index = cell[:, 1] * cols + cell[:, 0]
    grid: list[float | None] = [None] * (rows * cols)
    for i in np.unique(index):
        grid[i] = round(float(np.median(errors[index == i])), 3)
    return {"cell": HOLDOUT_CELL, "rows": [grid[r * cols : (r + 1) * cols] for r in range(rows)]}
