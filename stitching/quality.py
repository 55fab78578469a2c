"""Quality measures of docs/design.md "How quality is measured", shared by benchmarks and tests.

A *mapper* is anything with ``map_points(name, pts)`` and ``jacobians(name, pts)`` for the
names "ff" and "df" (an :class:`AlignmentModel`, or :class:`MeshPair` for reference warps).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .dlt import apply_homography
from .errors import AlignmentError
from .images import valid_mask
from .mesh import MeshWarp

#: Distance (px) from any true correspondence beyond which a pixel counts as far field.
FAR_FIELD_PX = 24.0


@dataclass(frozen=True)
class MeshPair:
    """Two mesh warps on an unbounded canvas (reference methods that need no canvas)."""

    ff: MeshWarp
    df: MeshWarp

    def map_points(self, name: str, points: np.ndarray) -> np.ndarray:
        out = getattr(self, name).map_points(points)
        out[~np.isfinite(out).all(axis=1) | (np.abs(out) > 1e5).any(axis=1)] = np.nan
        return out

    def jacobians(self, name: str, points: np.ndarray) -> np.ndarray:
        return getattr(self, name).jacobians(points)


def alignment_errors(mapper, truth_ff: np.ndarray, truth_df: np.ndarray) -> np.ndarray:
    """|map_ff(p) - map_df(p')| / sqrt|det J_df(p')| per true pair (p, p'), in DF pixels.

    Dividing by the local scale of the DF map means shrinking the canvas earns nothing.
    NaN where either point misses the canvas.
    """
    a = mapper.map_points("ff", truth_ff)
    b = mapper.map_points("df", truth_df)
    scale = np.sqrt(np.abs(np.linalg.det(mapper.jacobians("df", truth_df))))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.linalg.norm(a - b, axis=1) / scale


def anisotropy(jacobians: np.ndarray) -> np.ndarray:
    """sigma_max / sigma_min - 1 of each (2, 2) Jacobian (0 = only rotated and scaled)."""
    sv = np.linalg.svd(jacobians, compute_uv=False)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sv[:, 0] / sv[:, 1] - 1.0


def far_field_points(valid: np.ndarray, truth: np.ndarray, stride: int = 4) -> np.ndarray:
    """Valid pixels (on a ``stride`` grid) more than FAR_FIELD_PX from every truth point."""
    h, w = valid.shape
    seeds = np.ones((h, w), np.uint8)
    t = np.round(truth).astype(int)
    ok = (t[:, 0] >= 0) & (t[:, 0] < w) & (t[:, 1] >= 0) & (t[:, 1] < h)
    seeds[t[ok, 1], t[ok, 0]] = 0
    dist = cv2.distanceTransform(seeds, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    ys, xs = np.mgrid[0:h:stride, 0:w:stride]
    far = valid[ys, xs] & (dist[ys, xs] > FAR_FIELD_PX)
    return np.stack([xs[far], ys[far]], axis=1).astype(np.float64)


def valid_points(valid: np.ndarray, stride: int = 2) -> np.ndarray:
    h, w = valid.shape
    ys, xs = np.mgrid[0:h:stride, 0:w:stride]
    keep = valid[ys, xs]
    return np.stack([xs[keep], ys[keep]], axis=1).astype(np.float64)


def coverage(mapper, name: str, valid: np.ndarray) -> float:
    """Share of the image's valid pixels that land on the canvas."""
    pts = valid_points(valid)
    return float(np.isfinite(mapper.map_points(name, pts)).all(axis=1).mean())


def folded_share(mapper, name: str, valid: np.ndarray, stride: int = 2) -> float:
    """Share of the image's valid pixels (on a ``stride`` grid) that reach the canvas where
    the map folds over (det J <= 0: the warp turns the image over on itself there)."""
    pts = valid_points(valid, stride)
    on = np.isfinite(mapper.map_points(name, pts)).all(axis=1)
    if not on.any():
        return float("nan")
    det = np.linalg.det(mapper.jacobians(name, pts[on]))
    return float(np.mean(~(det > 0)))


@dataclass(frozen=True)
class FarField:
    anisotropy: float  # median sigma_max/sigma_min - 1
    scale: float  # median sqrt|det J|
    tilt_deg: float  # median angle of the image's vertical axis to the canvas's, degrees


def far_field(mapper, name: str, valid: np.ndarray, truth: np.ndarray) -> FarField:
    """Shape of the map far from the overlap (NaN figures when there is no far field)."""
    pts = far_field_points(valid, truth)
    if len(pts) == 0:
        return FarField(float("nan"), float("nan"), float("nan"))
    jac = mapper.jacobians(name, pts)
    jac = jac[np.isfinite(jac).all(axis=(1, 2))]
    if len(jac) == 0:
        return FarField(float("inf"), float("nan"), float("nan"))
    tilt = np.degrees(np.arctan2(jac[:, 0, 1], jac[:, 1, 1]))
    return FarField(
        float(np.median(anisotropy(jac))),
        float(np.median(np.sqrt(np.abs(np.linalg.det(jac))))),
        float(np.median(tilt)),
    )


def seam_jitter(masks: list[np.ndarray]) -> float:
    """Mean, over consecutive frame pairs, of the pixels whose seam label flips, per column."""
    flips = [np.count_nonzero(a != b) / a.shape[1] for a, b in zip(masks, masks[1:], strict=False)]
    return float(np.mean(flips)) if flips else 0.0


def global_homography(matches, ff_size, df_size) -> MeshPair | None:
    """The reference warp: FF as it is, DF by one SIFT + MAGSAC homography fitted to the
    putative ``matches`` (None if MAGSAC finds none)."""
    homography, _ = cv2.findHomography(matches.df, matches.ff, cv2.USAC_MAGSAC, 3.0)
    if homography is None:
        return None
    return MeshPair(
        MeshWarp.from_function(ff_size, 8, lambda q: q),
        MeshWarp.from_function(df_size, 8, lambda p: apply_homography(homography, p)),
    )


def overlap_ncc(model, ff: np.ndarray, df: np.ndarray) -> float:
    """Normalised cross-correlation of the two warped grey images over their overlap on
    ``model``'s canvas (NaN when they share under 100 pixels): the quality figure of a real
    pair, which has no ground truth."""
    a = cv2.cvtColor(model.warp("ff", ff), cv2.COLOR_BGR2GRAY).astype(np.float64)
    b = cv2.cvtColor(model.warp("df", df), cv2.COLOR_BGR2GRAY).astype(np.float64)
    both = model.coverage_mask("ff") & model.coverage_mask("df")
    if both.sum() < 100:
        return float("nan")
    x, y = a[both] - a[both].mean(), b[both] - b[both].mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


def overlap_ncc_against_global_homography(
    ff: np.ndarray, df: np.ndarray
) -> tuple[float, float | None]:
    """Overlap NCC of :func:`stitching.align`'s model and of :func:`global_homography` on the
    same putative matches; the second is None when MAGSAC finds no homography or its canvas
    is refused. Raises :class:`AlignmentError` when the pair cannot be aligned."""
    from .align import Aligner, canvas_model  # align imports this module

    aligner = Aligner()
    ours = overlap_ncc(aligner.align(ff, df), ff, df)
    ff_valid, df_valid = valid_mask(ff), valid_mask(df)
    matches, _ = aligner.match(ff, df, ff_valid, df_valid)
    meshes = global_homography(matches, ff.shape[1::-1], df.shape[1::-1])
    if meshes is None:
        return ours, None
    try:
        reference = canvas_model(meshes.ff, meshes.df, ff_valid, df_valid)
    except AlignmentError:
        return ours, None
    return ours, overlap_ncc(reference, ff, df)
