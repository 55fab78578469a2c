"""Homography estimation by the normalised Direct Linear Transformation and by Moving DLT.

Conventions: points are (N, 2) float arrays of (x, y) pixels; a homography ``H`` maps ``src`` to
``dst`` as ``dst ~ H @ [x, y, 1]`` (paper eqs. 2-3). Returned matrices are scaled so that
``H[2, 2] == 1`` whenever that entry is not ~0.
"""

from __future__ import annotations

import numpy as np


def normalising_transform(points: np.ndarray) -> np.ndarray:
    """Hartley conditioning: the similarity to centroid 0 and mean distance sqrt 2."""
    centre = points.mean(axis=0)
    spread = np.sqrt(((points - centre) ** 2).sum(axis=1)).mean()
    scale = np.sqrt(2.0) / max(spread, 1e-12)
    return np.array(
        [[scale, 0.0, -scale * centre[0]], [0.0, scale, -scale * centre[1]], [0.0, 0.0, 1.0]]
    )


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (N, 2) points by ``H``; rows whose projective depth is <= 0 come back NaN.

    ``H`` may also be an (N, 3, 3) stack, one matrix per point.
    """
    homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    if H.ndim == 2:
        mapped = homogeneous @ H.T
    else:
        mapped = np.einsum("nij,nj->ni", H, homogeneous)
    depth = mapped[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = mapped[:, :2] / depth
    out[depth[:, 0] <= 1e-12] = np.nan
    return out


def dlt_rows(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The two independent rows of eq. 4 per correspondence: an (N, 2, 9) array ``A_i``.

    Row 1: [0, -p^T, y' p^T]; row 2: [p^T, 0, -x' p^T] with p = (x, y, 1), so A_i h = 0.
    """
    n = len(src)
    p = np.concatenate([src, np.ones((n, 1))], axis=1)
    zeros = np.zeros((n, 3))
    row1 = np.concatenate([zeros, -p, dst[:, 1:2] * p], axis=1)
    row2 = np.concatenate([p, zeros, -dst[:, 0:1] * p], axis=1)
    return np.stack([row1, row2], axis=1)


def _finish(h_normalised: np.ndarray, t_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Undo the conditioning (H = T_dst^-1 Hn T_src) and scale to H[2, 2] = 1 when possible."""
    Hn = h_normalised.reshape(-1, 3, 3)
    H = np.linalg.inv(t_dst) @ Hn @ t_src
    corner = H[:, 2, 2]
    safe = np.abs(corner) > 1e-12
    H[safe] /= corner[safe, None, None]
    return H


def fit_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Global homography ``Hg`` by normalised DLT (eq. 5): the unit h minimising ||A h||^2.

    Solved by SVD of the stacked, conditioned 2N x 9 matrix; needs N >= 4 points in general
    position. Returns a (3, 3) array.
    """
    if len(src) < 4:
        raise ValueError(f"a homography needs at least 4 correspondences, got {len(src)}")
    t_src, t_dst = normalising_transform(src), normalising_transform(dst)
    a = dlt_rows(_transform(t_src, src), _transform(t_dst, dst)).reshape(-1, 9)
    if len(a) < 9:
        # Four points give 8 rows: the reduced SVD would then not return the null vector.
        a = np.vstack([a, np.zeros((9 - len(a), 9))])
    _, _, vt = np.linalg.svd(a, full_matrices=False)
    return _finish(vt[-1], t_src, t_dst)[0]


def fit_homographies_minimal(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Many homographies at once from minimal 4-point samples.

    ``src``/``dst`` are (M, 4, 2); returns (M, 3, 3). Each sample is conditioned on its own and
    solved by SVD of its 8 x 9 system (batched), so degenerate samples give garbage, not errors.
    """
    m = len(src)
    centre_s, centre_d = src.mean(axis=1, keepdims=True), dst.mean(axis=1, keepdims=True)
    scale_s = np.sqrt(2) / np.maximum(np.linalg.norm(src - centre_s, axis=2).mean(axis=1), 1e-12)
    scale_d = np.sqrt(2) / np.maximum(np.linalg.norm(dst - centre_d, axis=2).mean(axis=1), 1e-12)
    ns = (src - centre_s) * scale_s[:, None, None]
    nd = (dst - centre_d) * scale_d[:, None, None]
    a = dlt_rows(ns.reshape(-1, 2), nd.reshape(-1, 2)).reshape(m, 8, 9)
    _, _, vt = np.linalg.svd(a)
    Hn = vt[:, -1].reshape(m, 3, 3)
    t_src = _similarity_stack(scale_s, centre_s[:, 0])
    t_dst_inv = _similarity_stack(1 / scale_d, np.zeros((m, 2)), post_shift=centre_d[:, 0])
    H = t_dst_inv @ Hn @ t_src
    corner = H[:, 2, 2]
    safe = np.abs(corner) > 1e-12
    H[safe] /= corner[safe, None, None]
    return H


#: The upper triangle of a symmetric 9x9 matrix, and where each of its 81 entries is in it.
_UPPER = np.triu_indices(9)
_MIRRORED = np.empty((9, 9), int)
_MIRRORED[_UPPER] = _MIRRORED.T[_UPPER] = np.arange(len(_UPPER[0]))


def _similarity_stack(scale, centre, post_shift=None):
    """(M, 3, 3) matrices x -> scale * (x - centre) (+ post_shift)."""
    m = len(scale)
    T = np.zeros((m, 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = scale
    T[:, :2, 2] = -scale[:, None] * centre
    if post_shift is not None:
        T[:, :2, 2] += post_shift
    T[:, 2, 2] = 1.0
    return T


def _transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:2, :2].T + T[:2, 2]


def moving_dlt(
    src: np.ndarray,
    dst: np.ndarray,
    centres: np.ndarray,
    sigma: float,
    gamma: float,
    centres_in: str = "src",
    chunk: int = 48,
) -> np.ndarray:
    """Local homographies by Moving DLT (eqs. 6-7), one per row of ``centres``.

    For each centre p*, h* minimises ||W A h||^2 with ||h|| = 1, where
    w_i = max(exp(-||p* - p_i||^2 / sigma^2), gamma) and p_i are the ``src`` points (or the
    ``dst`` points with ``centres_in="dst"``); ``sigma`` in pixels, ``gamma`` in [0, 1].
    The right singular vector of W A is the eigenvector of A^T W^2 A with the smallest
    eigenvalue; A^T W^2 A = sum_i w_i^2 A_i^T A_i is one matrix product over precomputed
    per-correspondence 9x9 blocks, so all centres cost one GEMM and a batched 9x9 eigh.
    Returns (C, 3, 3).
    """
    if len(centres) == 0:
        return np.empty((0, 3, 3))
    t_src, t_dst = normalising_transform(src), normalising_transform(dst)
    a = dlt_rows(_transform(t_src, src), _transform(t_dst, dst))
    # A_i^T A_i is symmetric: its 45 upper-triangle entries are summed, then mirrored.
    blocks = (a[:, :, _UPPER[0]] * a[:, :, _UPPER[1]]).sum(axis=1)
    anchors = src if centres_in == "src" else dst
    # sum_i max(e_i, gamma)^2 K_i = gamma^2 sum_i K_i + sum_i (e_i^2 - gamma^2)_+ K_i, and the
    # second sum only has terms within `reach` of the centre: centres are processed in
    # spatially sorted chunks against the anchors near each chunk only. Exact, not truncated
    # (beyond `reach` the weight is gamma; with gamma = 0 the cut-off is where e^2 < 1e-30).
    floor = gamma**2
    base = floor * blocks.sum(axis=0)
    reach = sigma * np.sqrt(-np.log(max(gamma, 1e-15)))
    # Square tiles of about `chunk` centres keep each chunk's neighbourhood small.
    span = np.ptp(centres, axis=0).max() if len(centres) else 1.0
    side = max(span * np.sqrt(chunk / max(len(centres), 1)), 1.0)
    tiles = np.floor((centres - centres.min(axis=0)) / side)
    order = np.lexsort((centres[:, 0], tiles[:, 0], tiles[:, 1]))
    # Anchors sorted by y: a chunk's neighbourhood is one slice of them, then an x test.
    by_y = np.argsort(anchors[:, 1], kind="stable")
    anchors, blocks = anchors[by_y].astype(np.float32), blocks[by_y]
    # A centre beyond `reach` of every anchor has the global normal matrix: its homography
    # is computed once.
    global_h = None
    out = np.empty((len(centres), 3, 3))
    for start in range(0, len(centres), chunk):
        idx = order[start : start + chunk]
        c = centres[idx].astype(np.float32)
        lo, hi = c.min(axis=0) - reach, c.max(axis=0) + reach
        first, last = np.searchsorted(anchors[:, 1], [lo[1], hi[1]], side="left")
        near = first + np.flatnonzero(
            (anchors[first:last, 0] >= lo[0]) & (anchors[first:last, 0] <= hi[0])
        )
        local = np.zeros(len(c), bool)
        if len(near):
            p = anchors[near]
            # float32 suffices for the weights (px^2 to ~1e6, sigma^2 ~ 1e2).
            d2 = (c[:, 0:1] - p[None, :, 0]) ** 2 + (c[:, 1:2] - p[None, :, 1]) ** 2
            extra = np.maximum(np.exp(d2 * np.float32(-2.0 / sigma**2)) - floor, 0.0)
            local = extra.any(axis=1)
        if local.any():
            normal = extra[local].astype(np.float64) @ blocks[near]
            normal += base
            _, vecs = np.linalg.eigh(normal[:, _MIRRORED])
            out[idx[local]] = _finish(vecs[:, :, 0], t_src, t_dst)
        if not local.all():
            if global_h is None:
                global_h = _finish(np.linalg.eigh(base[_MIRRORED])[1][:, 0], t_src, t_dst)
            out[idx[~local]] = global_h
    return out
