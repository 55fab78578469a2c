"""Stage 5: the integrated multi-homography warp (paper eqs. 8-9) and its far-field model.

Frames: the FDF canvas keeps the FF image upright at its own resolution, so FF is the
*reference* image and DF the image that is warped onto it. (The paper warps the wide-angle
image onto the fisheye; we swap the roles of I and I' so the talking-head view is untouched.
The equations are the same.) All homographies here map DF pixels to FF pixels.

For a DF position p the warp is H(p) = w(p) Hl(p) + (1 - w(p)) Hf (eq. 8): the Moving-DLT local
homography Hl where the images overlap, a far-field model Hf elsewhere. The reference image is
warped by R = H Hl^-1 so that the overlap stays aligned; where w = 1, R is the identity.

Two choices, both measured by ``telestitch bench align``:
- ``far="global"`` takes Hf = Hg, the paper's global homography. For a forward and a downward
  camera Hg is strongly projective (the two optical axes are ~60-90 degrees apart): its
  vanishing line cuts through the DF image, so it stretches and folds the DF far field.
- ``far="similarity"`` takes Hf = S, the least-squares similarity of the correspondences, as
  in adaptive as-natural-as-possible (AANAP) stitching: the DF far field keeps its shape.
- ``weight="u-axis"`` is eq. 9: w = (u - u_m) / (u_M - u_m) along the DF coordinates rotated
  by theta = atan2(h8, h7) of Hg (u grows towards the overlap).
- ``weight="none"`` is plain APAP: w = 1 everywhere (a reference, not a choice).
- ``weight="extend"`` (the default, what the figures chose): Moving DLT on the output of a
  fitted lens-pair prior wherever that prior reaches FF's frame, so the local homographies
  follow the lenses past the last correspondence; w = 1 wherever the warp lands inside FF,
  falling smoothly to 0 over ``transition`` DF pixels outside it in every direction (the
  fisheye overlaps FF along a curved crescent, not along one axis), towards S. FF is then
  the identity (R = I).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .dlt import apply_homography, moving_dlt
from .errors import AlignmentError
from .lens_prior import LensPairPrior
from .mesh import MeshWarp


def fit_similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity (rotation, uniform scale, translation) src -> dst (Umeyama)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sv, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.diag([1.0, d])
    rot = u @ fix @ vt
    scale = (sv * np.diag(fix)).sum() / max((a**2).sum() / len(src), 1e-12)
    S = np.eye(3)
    S[:2, :2] = scale * rot
    S[:2, 2] = mu_d - scale * rot @ mu_s
    return S


def _normalised(H: np.ndarray) -> np.ndarray:
    corner = H[..., 2:3, 2:3]
    return np.where(np.abs(corner) > 1e-12, H / np.where(corner == 0, 1, corner), H)


def smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


@dataclass(frozen=True)
class IntegratedWarp:
    """Builds the DF and FF meshes (in FF pixel coordinates) from DF->FF correspondences.

    ``sigma`` (px) and ``gamma`` are the Moving-DLT parameters of eq. 7; ``step`` the mesh
    cell in px; ``support`` (DF px) how near a correspondence a vertex must be for its own
    local homography when there is no prior; ``prior_reach`` how far beyond FF's frame (as a
    share of its size) the prior is trusted.
    """

    sigma: float = 12.0
    gamma: float = 0.01
    step: float = 8.0
    far: str = "similarity"
    weight: str = "extend"
    transition: float = 80.0
    support: float = 16.0
    prior_reach: float = 0.1

    def build(
        self,
        df_pts: np.ndarray,
        ff_pts: np.ndarray,
        Hg: np.ndarray,
        df_size: tuple[int, int],
        ff_size: tuple[int, int],
        df_valid: np.ndarray,
        prior: LensPairPrior | None = None,
    ) -> tuple[MeshWarp, MeshWarp]:
        """(ff_mesh, df_mesh), both mapping their image into FF pixel coordinates.

        ``prior`` (weight="extend" only) guides the warp where there are no correspondences.
        """
        grid = MeshWarp.grid(df_size, self.step)
        centres = grid.reshape(-1, 2)
        if self.weight == "extend":
            positions = self._extended(df_pts, ff_pts, grid, ff_size, df_valid, prior)
            ff_mesh = MeshWarp(tuple(ff_size), self.step, MeshWarp.grid(ff_size, self.step))
            return ff_mesh, MeshWarp(tuple(df_size), self.step, positions)
        Hl = _normalised(moving_dlt(df_pts, ff_pts, centres, self.sigma, self.gamma))
        far_model = Hg if self.far == "global" else fit_similarity(df_pts, ff_pts)
        w = self._weights(centres, Hg)
        H = w[:, None, None] * Hl + (1.0 - w[:, None, None]) * _normalised(far_model)
        # Beyond the vanishing line of a local homography the blend has no finite image:
        # there the far-field model alone places the vertex.
        positions = apply_homography(H, centres)
        lost = ~np.isfinite(positions).all(axis=1)
        positions[lost] = apply_homography(_normalised(far_model), centres[lost])
        df_mesh = MeshWarp(tuple(df_size), self.step, positions.reshape(grid.shape))
        ff_mesh = self._reference_mesh(df_pts, ff_pts, Hg, far_model, ff_size)
        return ff_mesh, df_mesh

    def _extended(self, df_pts, ff_pts, grid, ff_size, df_valid, prior) -> np.ndarray:
        """DF vertex positions: Moving DLT where it is trusted, a smooth extension of its
        displacement from the similarity S elsewhere, and S far from the overlap.

        With a ``prior`` the local homographies map the prior's output to FF and are trusted
        at every vertex the prior places near FF's frame; without one, at the vertices with a
        correspondence within ``support`` px. On those vertices D(p) = Hl(p) p - S p; D is
        extended to the others by first-order normalised convolution (bounded and smooth,
        unlike a local homography extrapolated past its data), and the position is
        S p + r(p) D(p), where r = 1 where the warp lands inside FF and falls smoothly to 0
        over ``transition`` DF px outside it (the eq. 8 weight w, measured as a distance from
        the overlap instead of along one axis).
        """
        shape = grid.shape[:2]
        centres = grid.reshape(-1, 2)
        h, w = df_valid.shape
        xi = np.clip(np.round(centres[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(centres[:, 1]).astype(int), 0, h - 1)
        if prior is not None:
            # Moving DLT on the prior's output: local homographies that correct the lens
            # prior near the data and tend to the identity-like global fit far from it, so
            # the warp extrapolates along the lenses' curvature.
            rectified = prior.map(df_pts)
            usable = np.isfinite(rectified).all(axis=1)
            at = prior.map(centres)
            fw, fh = ff_size
            # Near FF only: towards FF's image plane horizon the prior runs off to infinity.
            near_ff = (
                (at[:, 0] > -self.prior_reach * fw)
                & (at[:, 0] < (1 + self.prior_reach) * fw)
                & (at[:, 1] > -self.prior_reach * fh)
                & (at[:, 1] < (1 + self.prior_reach) * fh)
            )
            supported = np.flatnonzero(np.isfinite(at).all(axis=1) & near_ff)
            Hl = moving_dlt(
                rectified[usable], ff_pts[usable], at[supported], self.sigma, self.gamma
            )
            local = apply_homography(Hl, at[supported])
        else:
            seeds = np.ones((h, w), np.uint8)
            pts = np.clip(np.round(df_pts).astype(int), 0, [w - 1, h - 1])
            seeds[pts[:, 1], pts[:, 0]] = 0
            to_data = cv2.distanceTransform(seeds, cv2.DIST_L2, 3)
            supported = np.flatnonzero(to_data[yi, xi] <= self.support)
            Hl = moving_dlt(df_pts, ff_pts, centres[supported], self.sigma, self.gamma)
            local = apply_homography(Hl, centres[supported])
        finite = np.isfinite(local).all(axis=1)
        supported, local = supported[finite], local[finite]
        if len(supported) < 3:
            if prior is not None:
                # The prior places no vertex near FF: extend from the correspondences alone.
                return self._extended(df_pts, ff_pts, grid, ff_size, df_valid, None)
            raise AlignmentError(
                "the local fits have no finite image near the correspondences: the matches "
                "are degenerate; retry with a static, well-textured scene in the shared view"
            )
        S = fit_similarity(centres[supported], local)
        similar = apply_homography(S, centres)
        known = np.zeros(len(centres), bool)
        known[supported] = True
        D = np.zeros((len(centres), 2))
        D[supported] = local - similar[supported]
        D = np.where(known[:, None], D, _extend(D, known, shape))
        overlap = overlap_vertices((similar + D).reshape(grid.shape), self.step, ff_size, df_valid)
        overlap = _connected_to(overlap, known.reshape(shape))
        outside = (~overlap).astype(np.uint8)
        dist = cv2.distanceTransform(outside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * self.step
        ramp = 1.0 - smoothstep(dist.reshape(-1) / self.transition)
        return (similar + ramp[:, None] * D).reshape(grid.shape)

    def _weights(self, centres, Hg) -> np.ndarray:
        if self.weight == "none":
            return np.ones(len(centres))
        if self.weight == "u-axis":
            return _u_axis_weight(centres, Hg)
        raise ValueError(f"unknown weight {self.weight!r}: 'extend', 'u-axis' or 'none'")

    def _reference_mesh(self, df_pts, ff_pts, Hg, far_model, ff_size) -> MeshWarp:
        """The FF mesh, warped by R = H Hl^-1 (identity wherever w = 1)."""
        grid = MeshWarp.grid(ff_size, self.step)
        q = grid.reshape(-1, 2)
        if self.weight != "u-axis":
            return MeshWarp(tuple(ff_size), self.step, grid)
        Hl = _normalised(moving_dlt(df_pts, ff_pts, q, self.sigma, self.gamma, centres_in="dst"))
        # pinv: a degenerate local fit (no data near q) must not stop the whole warp.
        p = apply_homography(np.linalg.pinv(Hl), q)  # DF point seen at q
        w = _u_axis_weight(np.nan_to_num(p), Hg)
        H = w[:, None, None] * Hl + (1 - w[:, None, None]) * _normalised(far_model)
        moved = apply_homography(H, np.nan_to_num(p))
        moved[~np.isfinite(p).all(1)] = q[~np.isfinite(p).all(1)]
        return MeshWarp(tuple(ff_size), self.step, moved.reshape(grid.shape))


def overlap_vertices(positions, step, ff_size, df_valid) -> np.ndarray:
    """(rows, cols) bool: the DF mesh vertices (at ``positions``, FF px) that land inside
    FF's frame and lie within 8 px of a valid DF pixel."""
    rows, cols = positions.shape[:2]
    h, w = df_valid.shape
    centres = MeshWarp.grid((w, h), step).reshape(-1, 2)
    xi = np.clip(np.round(centres[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(centres[:, 1]).astype(int), 0, h - 1)
    p = positions.reshape(-1, 2)
    fw, fh = ff_size
    with np.errstate(invalid="ignore"):
        lands = (
            (p[:, 0] >= -0.5) & (p[:, 0] <= fw - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] <= fh - 0.5)
        )
    grown = cv2.dilate(df_valid.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=8) > 0
    return (lands & grown[yi, xi]).reshape(rows, cols)


def unfolded(df_mesh: MeshWarp, ff_size, df_valid: np.ndarray) -> MeshWarp:
    """``df_mesh`` (in FF px) with its folds opened (:func:`untangled`): first outside the
    overlap, keeping every vertex within one cell of it so that the alignment there stays;
    then, where a fold is left, anywhere (with the slivers next to it, under 2 % of the median
    cell, so that the crease is not only squeezed flat). A fold inside the overlap is no
    alignment to keep: two DF pixels cannot both show one FF pixel, so the data there
    contradict each other (parallax, a plain floor) and a turned-over crease is the worse
    error."""
    overlap = overlap_vertices(df_mesh.vertices, df_mesh.step, ff_size, df_valid)
    kept = cv2.dilate(overlap.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    v = untangled(df_mesh.vertices, kept)
    if (cell_areas(v) <= 0).any():
        v = untangled(v, np.zeros_like(kept), floor_share=0.02)
    return MeshWarp(df_mesh.image_size, df_mesh.step, v)


def _connected_to(mask: np.ndarray, seeds: np.ndarray, gap: int = 3) -> np.ndarray:
    """The parts of ``mask`` within ``gap`` vertices of a part that holds a ``seeds`` vertex
    (8-connected once each part is grown by ``gap``): where the extension far from the data
    happens to carry the DF rim across the image into FF's frame, that stray band is not
    overlap (weighting it as such folds the far field over); a strip of the rim next to
    the data, cut off by a narrow gap, is."""
    size = 2 * gap + 1
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((size, size), np.uint8))
    count, labels = cv2.connectedComponents(grown, connectivity=8)
    touched = np.zeros(count, bool)
    touched[labels[mask & seeds]] = True
    touched[0] = False
    return touched[labels] & mask


def cell_areas(vertices: np.ndarray) -> np.ndarray:
    """(rows-1, cols-1, 2) signed areas (canvas px^2) of each cell's two triangles, the mesh's
    lower (v00, v01, v10) and upper (v11, v10, v01) ones: det J times half the cell's area,
    > 0 where the map keeps the image's orientation, <= 0 where it folds over."""
    v00, v01 = vertices[:-1, :-1], vertices[:-1, 1:]
    v10, v11 = vertices[1:, :-1], vertices[1:, 1:]

    def area(a, b, c):
        e, f = b - a, c - a
        return 0.5 * (e[..., 0] * f[..., 1] - e[..., 1] * f[..., 0])

    return np.stack([area(v00, v01, v10), area(v11, v10, v01)], axis=-1)


def untangled(
    vertices: np.ndarray,
    keep: np.ndarray,
    iterations: int = 200,
    floor_share: float = 0.25,
) -> np.ndarray:
    """``vertices`` (rows, cols, 2) with every fold removed where possible.

    Where the warp hands over from following FF to the far-field similarity, the blend of
    two maps can turn the mesh over on itself (det J <= 0): a crease of doubled pixels. Each
    vertex of a triangle whose signed area is under ``floor_share`` of the median (0: only
    the folded ones) is moved to the mean of its 4 neighbours (Jacobi steps of Laplacian
    smoothing, which opens a fold), except the vertices in ``keep`` (rows, cols) bool (the
    overlap, where correspondences fix the map), until no such triangle is left or
    ``iterations`` steps are done.
    """
    v = vertices.copy()
    rows, cols = v.shape[:2]
    finite = np.isfinite(v).all(axis=-1)
    areas = cell_areas(v)
    ok = np.isfinite(areas)
    # Fixed from the start: only a few vertices move.
    floor = floor_share * np.median(areas[ok]) if ok.any() else 0.0
    for _ in range(iterations):
        areas = cell_areas(v)
        ok = np.isfinite(areas)
        thin = ((areas < floor) | (areas <= 0)) & ok
        if not thin.any():
            break
        bad = np.zeros((rows, cols), bool)
        lower, upper = thin[..., 0], thin[..., 1]
        bad[:-1, :-1] |= lower
        bad[:-1, 1:] |= lower | upper
        bad[1:, :-1] |= lower | upper
        bad[1:, 1:] |= upper
        bad &= ~keep & finite
        bad[[0, -1], :] = False
        bad[:, [0, -1]] = False
        if not bad.any():
            break
        mean = 0.25 * (v[:-2, 1:-1] + v[2:, 1:-1] + v[1:-1, :-2] + v[1:-1, 2:])
        inner = bad[1:-1, 1:-1] & np.isfinite(mean).all(axis=-1)
        v[1:-1, 1:-1][inner] = mean[inner]
    return v


def _extend(
    values: np.ndarray, known: np.ndarray, shape, scales=(1, 2, 4, 8, 16), damping: float = 1.0
) -> np.ndarray:
    """First-order normalised convolution of (N, 2) vertex ``values`` known at ``known``.

    At every vertex c a weighted affine fit v(p) ~ a + b.(p - c) over the known vertices,
    with weights g(p - c) a sum of Gaussians (sigma = ``scales`` vertices, weighted
    1/sigma^2 so that near data the finest scale dominates); the fit's value a is returned.
    All weighted moments are Gaussian blurs of the grid, so this is a handful of convolutions.
    ``damping`` (vertices^2) regularises the slope b towards 0 where the data are one-sided
    or sparse, so far from any data the extension tends to the local mean (bounded).
    """
    rows, cols = shape
    mask = known.reshape(shape).astype(np.float64)
    gy, gx = np.mgrid[0:rows, 0:cols].astype(np.float64)
    v = values.reshape(rows, cols, 2) * mask[..., None]
    fields = {
        "m": mask,
        "mx": mask * gx,
        "my": mask * gy,
        "mxx": mask * gx * gx,
        "mxy": mask * gx * gy,
        "myy": mask * gy * gy,
    }
    vector_fields = {"v": v, "vx": v * gx[..., None], "vy": v * gy[..., None]}
    blurred = {k: np.zeros_like(f) for k, f in {**fields, **vector_fields}.items()}
    for s in scales:
        k = int(4 * s) | 1
        for name, f in {**fields, **vector_fields}.items():
            blurred[name] += cv2.GaussianBlur(f, (k, k), s, borderType=cv2.BORDER_CONSTANT) / s**2
    b = blurred
    m0 = np.maximum(b["m"], 1e-300)
    # Moments about the vertex c = (gx, gy).
    sx = b["mx"] - gx * b["m"]
    sy = b["my"] - gy * b["m"]
    sxx = b["mxx"] - 2 * gx * b["mx"] + gx * gx * b["m"]
    syy = b["myy"] - 2 * gy * b["my"] + gy * gy * b["m"]
    sxy = b["mxy"] - gx * b["my"] - gy * b["mx"] + gx * gy * b["m"]
    A = np.stack(
        [np.stack([m0, sx, sy], -1), np.stack([sx, sxx, sxy], -1), np.stack([sy, sxy, syy], -1)],
        -2,
    )
    rhs = np.stack([b["v"], b["vx"] - gx[..., None] * b["v"], b["vy"] - gy[..., None] * b["v"]], -2)
    # Normalise by the mass so vertices far from all data stay well conditioned; the
    # damping then adds `damping` vertices^2 of slope prior per unit mass.
    scale = 1.0 / m0
    A = A * scale[..., None, None]
    A[..., 1, 1] += damping
    A[..., 2, 2] += damping
    solution = np.linalg.solve(A, rhs * scale[..., None, None])
    return solution[..., 0, :].reshape(-1, 2)


def _u_axis_weight(points: np.ndarray, Hg: np.ndarray) -> np.ndarray:
    """Eq. 9: w = (u - u_m) / (u_M - u_m) with u along theta = atan2(h8, h7)."""
    theta = np.arctan2(Hg[2, 1], Hg[2, 0])
    u = points[:, 0] * np.cos(theta) + points[:, 1] * np.sin(theta)
    return (u - u.min()) / max(u.max() - u.min(), 1e-9)
