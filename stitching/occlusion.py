"""DF pixels that the aligned model puts inside FF's view but that do not show FF's scene.

A downward fisheye on a robot head sees part of the robot itself (a bezel, a chin, the
mast) at its rim, right where it overlaps FF. Those pixels are valid image pixels, so the
fisheye mask does not remove them, but over the overlap they would paint the robot over
the floor that FF sees. After alignment, FF and the warped DF agree everywhere in the true
overlap (to exposure and a pixel or two); a large region where they disagree is an
occluder in DF's view, and FF alone should be shown there.
"""

from __future__ import annotations

import cv2
import numpy as np

from .mesh import MeshWarp, resample


def occluded_in_df(
    ff: np.ndarray,
    df: np.ndarray,
    df_mesh: MeshWarp,
    df_valid: np.ndarray,
    min_correlation: float = 0.3,
    min_share: float = 0.02,
    flat_level: float = 2.0,
) -> np.ndarray:
    """(H, W) bool mask of DF pixels to drop: inside FF's frame but not showing FF's scene.

    ``df_mesh`` maps DF pixels to FF pixels. Where FF is textured (local std over 15 px above
    3 ``flat_level`` grey levels), DF disagrees when it is flat (std <= ``flat_level``) or
    its zero-mean normalised cross-correlation with FF is under ``min_correlation``. Regions
    are kept when larger than ``min_share`` of the overlap after a morphological opening (so
    parallax edges and small moving things do not count), then closed into solid regions.
    """
    h, w = ff.shape[:2]
    map_x, map_y = df_mesh.inverse_maps((w, h), df_valid)
    ff_gray = cv2.GaussianBlur(cv2.cvtColor(ff, cv2.COLOR_BGR2GRAY), (0, 0), 2).astype(np.float32)
    warped, shown = resample(cv2.cvtColor(df, cv2.COLOR_BGR2GRAY), df_valid, map_x, map_y)
    warped = cv2.GaussianBlur(warped, (0, 0), 2).astype(np.float32)
    overlap = cv2.erode(shown.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    dh, dw = df.shape[:2]
    if overlap.sum() < 100:
        return np.zeros((dh, dw), bool)
    # Zero-mean normalised cross-correlation over 15 px windows: indifferent to the cameras'
    # exposure difference, low where DF shows something else than FF.
    zncc, ff_std, df_std = _local_zncc(ff_gray, warped)
    textured = ff_std > 3 * flat_level
    other = (df_std > flat_level) & (zncc < min_correlation)
    flat = df_std <= flat_level  # a plain surface (the robot's plastic) where FF has texture
    bad = overlap & textured & (other | flat)
    bad = cv2.morphologyEx(bad.astype(np.uint8), cv2.MORPH_OPEN, np.ones((15, 15), np.uint8))
    count, labels, stats, _ = cv2.connectedComponentsWithStats(bad, connectivity=8)
    big = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] > min_share * overlap.sum()) + 1
    bad = np.isin(labels, big)
    if not bad.any():
        return np.zeros((dh, dw), bool)
    # Back to DF pixels: where each DF pixel lands in FF's frame.
    fx, fy = df_mesh.forward_maps()
    grown = cv2.dilate(bad.astype(np.uint8), np.ones((7, 7), np.uint8))
    drop = cv2.remap(grown, fx, fy, cv2.INTER_NEAREST)
    # An occluder is one solid region: close the gaps its plain surface left undetected,
    # but only where DF lands inside FF's frame (outside it DF is all there is).
    in_ff = (fx >= 0) & (fx <= w - 1) & (fy >= 0) & (fy <= h - 1)
    drop = cv2.morphologyEx(drop, cv2.MORPH_CLOSE, np.ones((31, 31), np.uint8)) > 0
    return drop & in_ff & df_valid


def _local_zncc(a: np.ndarray, b: np.ndarray, size: int = 15):
    """Windowed ZNCC of two float images and their local standard deviations."""
    k = (size, size)
    ma, mb = cv2.boxFilter(a, -1, k), cv2.boxFilter(b, -1, k)
    va = np.maximum(cv2.boxFilter(a * a, -1, k) - ma * ma, 0.0)
    vb = np.maximum(cv2.boxFilter(b * b, -1, k) - mb * mb, 0.0)
    cov = cv2.boxFilter(a * b, -1, k) - ma * mb
    zncc = cov / np.sqrt(va * vb + 1e-6)
    return zncc, np.sqrt(va), np.sqrt(vb)
