"""A parametric prior for extrapolating the warp: a generic model of two lenses and the floor.

Not a calibration (nothing is given; nothing is undistorted): a model of the DF->FF mapping
fitted to the correspondences the aligner already has, used only where it has none, so the
warp past the last correspondence follows the lenses' curvature instead of a polynomial guess.
It assumes no lens family; both lenses are radially symmetric about free principal points.

- DF (unprojection): rho = |p - c_d| / f_d, polar angle theta = rho (1 + c1 rho^2 + c2 rho^4),
  which holds the equidistant (c = 0), equisolid, stereographic, orthographic-like and
  polynomial (Kannala-Brandt) fisheyes over the angles a fisheye images.
- Between the cameras: v = M ray with M = R + t q^T, q = (q1, q2, 1): a rotation R
  (Rodrigues vector, radians) and the homography a plane induces (t = baseline over the
  plane's distance, q its normal), so the floor, which fills most of the overlap on a robot,
  has no parallax left; elsewhere the correspondences correct parallax locally.
- FF (projection), in one of two families, whichever fits better:
  - ``"radial"``: a = |v_xy| / v_z (a pinhole), r = a (1 + b1 a^2 + b2 a^4 + b3 a^6)
    (Brown-Conrady; it also approximates rational lenses over the image);
  - ``"angular"``: a = angle of v to the axis, the same polynomial (Kannala-Brandt), for
    fisheye-like wide lenses whose field nears or passes 180 degrees;
  then tangential terms (p1, p2), pixel aspect, focal length f_f and principal point c_f.

Weak Gaussian priors hold what the overlap cannot fix: principal points within ~3 % of the
width of the image centre (sigma), pixel aspect 1 +- 0.02, a small plane term and tangential
distortion; they are the spread of real lenses, not values of ours. The fit starts from a
10-parameter rotation-only model (equidistant DF, division-model FF) whose LM is robust.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .inliers import locally_inconsistent

#: Parameter layout (see the module docstring).
F_D, CX_D, CY_D, C1, C2 = 0, 1, 2, 3, 4
ROT = slice(5, 8)
PLANE_T = slice(8, 11)
PLANE_Q = slice(11, 13)
F_F, ASPECT, CX_F, CY_F = 13, 14, 15, 16
RADIAL = slice(17, 20)
TANGENTIAL = slice(20, 22)
N_PARAMS = 22
FAMILIES = ("radial", "angular", "division")

#: Huber threshold of the robust fit (FF px).
HUBER_PX = 3.0
#: Which stage of :func:`_project` each parameter enters first.
_STAGE = np.array(["df"] * 5 + ["between"] * 8 + ["ff"] * 9)
#: LM stops once a step lowers the cost by less than this share of it.
CONVERGED = 1e-6
#: Finite-difference steps of the numerical Jacobian: pixels for focal lengths and centres.
_STEPS = np.full(N_PARAMS, 1e-4)
_STEPS[[F_D, CX_D, CY_D, F_F, CX_F, CY_F]] = 0.05


@dataclass(frozen=True)
class LensPairPrior:
    params: np.ndarray  # (N_PARAMS,), the layout above
    rms: float  # px, over the correspondences it was fitted to
    family: str = "radial"  # FF's projection, one of FAMILIES

    def map(self, df_points: np.ndarray) -> np.ndarray:
        """(N, 2) DF pixels -> (N, 2) FF pixels; NaN where the model has no image (behind
        FF, or past where a lens polynomial stops growing)."""
        return _project(self.params[None], df_points, self.family)[0]

    def outliers(self, df_pts: np.ndarray, ff_pts: np.ndarray) -> np.ndarray:
        """(N,) bool: correspondences this prior shows to be wrong matches.

        r = map(df) - ff is the prior's residual. Gross: |r| > max(8 px, 4 sigma), sigma =
        1.4826 median|r| (the MAD scale; parallax and lens-model error stay below it).
        Local: r differs from its neighbours' median by more than max(3 px, 2 sigma)
        (:func:`inliers.locally_inconsistent`), which catches a consistent cluster of wrong
        matches that the multi-homography selection accepted as one surface.
        """
        r = self.map(df_pts) - ff_pts
        size = np.nan_to_num(np.linalg.norm(r, axis=1), nan=np.inf)
        sigma = 1.4826 * float(np.median(size))
        bad = size > max(8.0, 4.0 * sigma)
        ok = np.flatnonzero(~bad)
        bad[ok] = locally_inconsistent(df_pts[ok], r[ok], tol=max(3.0, 2.0 * sigma))
        return bad


def _rodrigues(rvecs: np.ndarray) -> np.ndarray:
    """(K, 3) rotation vectors (radians) -> (K, 3, 3) rotation matrices."""
    angle = np.linalg.norm(rvecs, axis=1)
    axis = rvecs / np.maximum(angle, 1e-12)[:, None]
    x, y, z = axis.T
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(-1, 3, 3)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def _growth_limit(coef: np.ndarray, top: float) -> np.ndarray:
    """(K,) the smallest x in [0, top] where d/dx [x (1 + c1 x^2 + c2 x^4 + c3 x^6)] falls to
    0.05 (``top`` where it never does): past it the polynomial folds back, so the model maps
    nothing there. ``coef``: (K, 3)."""
    x = np.linspace(0.0, top, 256)
    # The slope at each x is one product with the (3, 256) powers [3 x^2, 5 x^4, 7 x^6].
    slope = 1 + coef @ (np.array([[3.0], [5.0], [7.0]]) * x ** np.array([[2], [4], [6]]))
    flat = slope <= 0.05
    return np.where(flat.any(axis=1), x[np.argmax(flat, axis=1)], top)


def df_rays(P: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, N, 3) unit rays of (N, 2) DF pixels under K parameter sets, and (K, N) rho."""
    d = (points[None] - P[:, None, CX_D : CY_D + 1]) / P[:, None, F_D, None]
    rho = np.hypot(d[..., 0], d[..., 1])
    theta = rho * (1 + P[:, C1, None] * rho**2 + P[:, C2, None] * rho**4)
    s = np.sin(theta) / np.maximum(rho, 1e-12)
    return np.concatenate([d * s[..., None], np.cos(theta)[..., None]], axis=2), rho


def _between(P: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """(K, N, 3) the DF rays in FF's frame: v = M ray, M = R + t q^T."""
    q = np.concatenate([P[:, PLANE_Q], np.ones((len(P), 1))], axis=1)
    M = _rodrigues(P[:, ROT]) + P[:, PLANE_T, None] * q[:, None, :]
    return ray @ M.transpose(0, 2, 1)


def _project(
    params: np.ndarray,
    points: np.ndarray,
    family: str,
    rays: tuple[np.ndarray, np.ndarray] | None = None,
    v: np.ndarray | None = None,
) -> np.ndarray:
    """(K, N_PARAMS) parameter sets, (N, 2) DF pixels -> (K, N, 2) FF pixels (NaN: no image).

    ``rays`` (:func:`df_rays`) and ``v`` (:func:`_between`), each of one parameter set, may
    be given when every set shares the parameters they depend on: the Jacobian's probes of
    the rotation, plane and FF parameters reuse them."""
    P = params
    ray, rho = df_rays(P, points) if rays is None else rays
    v = _between(P, ray) if v is None else v
    rxy = np.hypot(v[..., 0], v[..., 1])
    b = P[:, RADIAL]
    with np.errstate(invalid="ignore", divide="ignore"):
        if family == "angular":
            a = np.arctan2(rxy, v[..., 2])
        else:
            a = np.where(v[..., 2] > 1e-6, rxy / v[..., 2], np.inf)
        if family == "division":
            r, disc = _division_distorted(b[:, 0, None], a)
            limit = np.full(len(P), np.inf)
            a = np.where(disc >= 0, a, np.inf)
        else:
            limit = _growth_limit(b, np.radians(120.0) if family == "angular" else 6.0)
            a2 = a * a
            r = a * (1 + a2 * (b[:, 0, None] + a2 * (b[:, 1, None] + a2 * b[:, 2, None])))
        u = v[..., :2] * (r / np.maximum(rxy, 1e-12))[..., None]
        x, y = u[..., 0], u[..., 1]
        r2 = x * x + y * y
        p1, p2 = P[:, TANGENTIAL.start, None], P[:, TANGENTIAL.start + 1, None]
        xt = x + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yt = y + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        f = P[:, F_F, None]
        out = np.stack(
            [P[:, CX_F, None] + f * xt, P[:, CY_F, None] + f * P[:, ASPECT, None] * yt], 2
        )
    df_limit = _growth_limit(np.stack([P[:, C1], P[:, C2], np.zeros(len(P))], 1), 10.0)
    lost = (a >= limit[:, None]) | (rho >= df_limit[:, None]) | ~np.isfinite(out).all(axis=2)
    out[lost] = np.nan
    return out


#: The parameters the rotation-only start fits (the others stay at their neutral values).
ROTATION_ONLY = np.zeros(N_PARAMS, bool)
ROTATION_ONLY[[F_D, CX_D, CY_D, F_F, CX_F, CY_F, RADIAL.start]] = True
ROTATION_ONLY[ROT] = True


@dataclass(frozen=True)
class _Objective:
    """Huber-robust reprojection error (FF px) plus the Gaussian priors, for LM over the
    parameters marked ``free``."""

    df_pts: np.ndarray
    ff_pts: np.ndarray
    family: str
    reference: np.ndarray  # prior means
    weight: np.ndarray  # prior precisions (1 / sigma^2, in px^2 of reprojection error)
    free: np.ndarray  # (N_PARAMS,) bool

    def residuals(self, params: np.ndarray) -> np.ndarray:
        """(K, 2N) reprojection residuals of K parameter sets (1000 px where unmapped)."""
        return _residuals(params, self.df_pts, self.ff_pts, self.family)

    def jacobian(self, p: np.ndarray, r: np.ndarray, free: np.ndarray, steps) -> np.ndarray:
        """(2N, len(free)) forward differences of the residuals at ``p`` (residuals ``r``):
        probes of the parameters after DF's reuse DF's rays, and those of FF's lens the
        rays in FF's frame too (the stages of :func:`_project` they leave unchanged)."""
        rays = df_rays(p[None], self.df_pts)
        cached = {
            "df": {},
            "between": {"rays": rays},
            "ff": {"rays": rays, "v": _between(p[None], rays[0])},
        }
        J = np.empty((len(r), len(free)))
        for stage, reuse in cached.items():
            cols = np.flatnonzero(_STAGE[free] == stage)
            if len(cols) == 0:
                continue
            probes = np.repeat(p[None], len(cols), axis=0)
            probes[np.arange(len(cols)), free[cols]] += steps[cols]
            moved = _project(probes, self.df_pts, self.family, **reuse) - self.ff_pts
            moved = np.nan_to_num(moved.reshape(len(cols), -1), nan=1e3)
            J[:, cols] = ((moved - r) / steps[cols, None]).T
        return J

    def cost(self, r: np.ndarray, params: np.ndarray) -> float:
        a = np.abs(r)
        huber = np.where(a <= HUBER_PX, a * a, 2 * HUBER_PX * a - HUBER_PX**2).sum()
        return float(huber + (self.weight * (params - self.reference) ** 2).sum())

    def refine(self, p: np.ndarray, iterations: int) -> tuple[np.ndarray, float]:
        """Levenberg-Marquardt (IRLS weights for Huber) from ``p``, at most ``iterations``
        steps, fewer once a step lowers the cost by under CONVERGED of it: (params, RMS px
        of the residuals, each capped at 50 px)."""
        lam = 1e-3
        free = np.flatnonzero(self.free)
        steps = _STEPS[free]
        weight = self.weight[free]
        r = self.residuals(p[None])[0]
        c = self.cost(r, p)
        for _ in range(iterations):
            w = np.minimum(1.0, HUBER_PX / np.maximum(np.abs(r), 1e-9))
            J = self.jacobian(p, r, free, steps)
            JW = J * w[:, None]
            A = JW.T @ J + np.diag(weight)
            g = JW.T @ r + weight * (p - self.reference)[free]
            for _ in range(10):
                candidate_p = p.copy()
                candidate_p[free] += np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-9), -g)
                candidate = self.residuals(candidate_p[None])[0]
                cost = self.cost(candidate, candidate_p)
                if cost < c:
                    converged = c - cost < CONVERGED * c
                    p, r, c, lam = candidate_p, candidate, cost, lam * 0.3
                    break
                lam *= 10
            else:
                break
            if converged:
                break
        return p, _capped_rms(r)


def _capped_rms(r: np.ndarray, cap: float = 50.0) -> float:
    """RMS (px) of (2N,) x/y residuals as point distances, each capped at ``cap``."""
    err = np.linalg.norm(r.reshape(-1, 2), axis=1)
    return float(np.sqrt(np.mean(np.minimum(err, cap) ** 2)))


def _objective(df_pts, ff_pts, family, start, df_size, ff_size, free=None) -> _Objective:
    """The objective of ``family`` with the Gaussian priors: principal points at the image
    centres (sigma 3 % of the width), aspect 1 (sigma 0.02), plane term 0 (sigma 0.1 for t,
    0.5 for q), tangential terms 0 (sigma 0.002); the other parameters free of priors."""
    (dw, dh), (fw, fh) = df_size, ff_size
    mean = start.copy()
    mean[[CX_D, CY_D, CX_F, CY_F]] = dw / 2, dh / 2, fw / 2, fh / 2
    mean[ASPECT] = 1.0
    mean[PLANE_T] = mean[PLANE_Q] = mean[TANGENTIAL] = 0.0
    weight = np.zeros(N_PARAMS)
    weight[[CX_D, CY_D]] = 1 / (0.03 * dw) ** 2
    weight[[CX_F, CY_F]] = 1 / (0.03 * fw) ** 2
    weight[ASPECT] = 1 / 0.02**2
    weight[PLANE_T] = 1 / 0.1**2
    weight[PLANE_Q] = 1 / 0.5**2
    weight[TANGENTIAL] = 1 / 0.002**2
    free = np.ones(N_PARAMS, bool) if free is None else free
    return _Objective(df_pts, ff_pts, family, mean, weight, free)


def guessed_lenses(
    df_size, ff_size, df_fov_deg: float = 190.0, ff_fov_deg: float = 100.0
) -> np.ndarray:
    """Parameters of two guessed lenses and no rotation: an equidistant DF whose
    ``df_fov_deg`` field spans the short side, a distortion-free FF of ``ff_fov_deg``
    horizontal field, both centred (family "division", k = 0)."""
    (dw, dh), (fw, fh) = df_size, ff_size
    p = np.zeros(N_PARAMS)
    p[[F_D, CX_D, CY_D]] = min(dw, dh) / np.radians(df_fov_deg), dw / 2, dh / 2
    p[[F_F, ASPECT, CX_F, CY_F]] = fw / 2 / np.tan(np.radians(ff_fov_deg / 2)), 1.0, fw / 2, fh / 2
    return p


def ff_rays(params: np.ndarray, ff_pts: np.ndarray) -> np.ndarray:
    """(N, 3) unit rays of (N, 2) FF pixels under ``params``'s pinhole (its distortion
    ignored), in FF's camera frame."""
    b = np.concatenate(
        [(ff_pts - params[[CX_F, CY_F]]) / params[F_F], np.ones((len(ff_pts), 1))], axis=1
    )
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def refined_rotation_only(df_pts, ff_pts, params, df_size, ff_size, iterations=30) -> np.ndarray:
    """``params`` refined as the rotation-only model (``ROTATION_ONLY`` free, family
    "division") on the correspondences (LM, Huber)."""
    objective = _objective(df_pts, ff_pts, "division", params, df_size, ff_size, ROTATION_ONLY)
    return objective.refine(params, iterations)[0]


def _rotation_only(df_pts, ff_pts, df_size, ff_size, iterations: int = 30) -> np.ndarray:
    """The rotation-only start: the :func:`guessed_lenses`, the rotation by orthogonal
    Procrustes of the two ray sets, then :func:`refined_rotation_only`. Returns the
    parameters (family "division")."""
    p = guessed_lenses(df_size, ff_size)
    a = df_rays(p[None], df_pts)[0][0]
    b = ff_rays(p, ff_pts)
    left, _, right = np.linalg.svd(b.T @ a)
    R = left @ np.diag([1, 1, np.sign(np.linalg.det(left @ right))]) @ right
    p[ROT] = cv2.Rodrigues(R)[0].ravel()
    return refined_rotation_only(df_pts, ff_pts, p, df_size, ff_size, iterations)


def _generic_start(rotation_only: np.ndarray, family: str) -> np.ndarray:
    """Parameters of ``family`` close to a rotation-only fit: the same DF, rotation and
    centres, FF's division model r_u = r_d / (1 + k r_d^2) refitted as the family's
    polynomial over 0-70 degrees off axis."""
    p = rotation_only.copy()
    k = p[RADIAL.start]
    theta = np.linspace(0.01, np.radians(70.0), 60)
    ru = np.tan(theta)
    rd, disc = _division_distorted(k, ru)
    ok = disc > 0
    a = theta if family == "angular" else ru
    basis = np.stack([a, a**3, a**5, a**7], axis=1)[ok]
    coef = np.linalg.lstsq(basis, rd[ok], rcond=None)[0]
    p[F_F] *= coef[0]
    p[RADIAL] = coef[1:] / coef[0]
    return p


#: Side (DF px) of the squares the family choice holds out whole, and one in how many.
VALIDATION_BLOCK = 48.0
VALIDATION_SHARE = 4
#: A flexible family is chosen only if its held-out error is under this share of the
#: rotation-only model's.
SIMPLER_UNLESS = 0.5


def fit_lens_prior(
    df_pts: np.ndarray,
    ff_pts: np.ndarray,
    df_size: tuple[int, int],
    ff_size: tuple[int, int],
    iterations: int = 30,
    start: LensPairPrior | None = None,
    max_points: int = 400,
    family: str | None = None,
) -> LensPairPrior | None:
    """Robust fit of the prior to DF->FF correspondences (Levenberg-Marquardt, Huber).

    ``start`` (a previous fit) warm-starts a shorter refinement of its family. Otherwise the
    model is chosen by held-out error: the correspondences in one of VALIDATION_SHARE
    diagonal classes of VALIDATION_BLOCK px DF squares are held out, each candidate (the
    rotation-only start, and the "radial" and "angular" FF families refined from it) is
    fitted to the rest, and the one that predicts the held-out squares best (capped RMS; a
    flexible family only if it halves the rotation-only model's error) is fitted to all;
    its wrong matches (:meth:`LensPairPrior.outliers`) are then dropped and it is refined
    again. A flexible model that the overlap does not pin down extrapolates
    badly into the held-out squares, so the simpler model wins there. ``family`` (one of
    FAMILIES) skips that choice. Returns None when the fit does not explain the data: RMS
    over 8 px on the correspondences it does not show to be wrong matches, or on all of them
    when those are not most.
    """
    if len(df_pts) < 20:
        return None
    if len(df_pts) > max_points:
        # ~20 parameters: a well-spread subset determines them as well as all points.
        pick = np.random.default_rng(0).choice(len(df_pts), max_points, replace=False)
        df_pts, ff_pts = df_pts[pick], ff_pts[pick]
    if start is not None:
        free = ROTATION_ONLY if start.family == "division" else None
        objective = _objective(df_pts, ff_pts, start.family, start.params, df_size, ff_size, free)
        return _accepted(*objective.refine(start.params.copy(), iterations // 3), start.family)
    family = family or _chosen_family(df_pts, ff_pts, df_size, ff_size, iterations)
    p = _rotation_only(df_pts, ff_pts, df_size, ff_size)
    free = ROTATION_ONLY if family == "division" else None
    if family != "division":
        p = _generic_start(p, family)
        p = _objective(df_pts, ff_pts, family, p, df_size, ff_size).refine(p, iterations)[0]
    rough = LensPairPrior(p, _capped_rms(_residuals(p[None], df_pts, ff_pts, family)[0]), family)
    keep = ~rough.outliers(df_pts, ff_pts)
    # Whether the prior explains the data is judged without the matches it shows to be
    # wrong: a few percent of them, 50 px off, would put the RMS of all over the limit.
    # Unless it explains most of them (the breakdown point of its median scale), it is
    # judged on them all.
    if keep.all() or keep.sum() < max(20, len(keep) / 2):
        return _accepted(p, rough.rms, family)
    df_kept, ff_kept = df_pts[keep], ff_pts[keep]
    trimmed = _objective(df_kept, ff_kept, family, p, df_size, ff_size, free)
    return _accepted(*trimmed.refine(p, iterations // 2), family) or _accepted(
        p, _capped_rms(_residuals(p[None], df_kept, ff_kept, family)[0]), family
    )


def _residuals(params, df_pts, ff_pts, family) -> np.ndarray:
    """(K, 2N) reprojection residuals (FF px) of K parameter sets, 1000 px where unmapped."""
    r = _project(params, df_pts, family) - ff_pts
    return np.nan_to_num(r.reshape(len(params), -1), nan=1e3)


def _division_distorted(k, r_u) -> tuple[np.ndarray, np.ndarray]:
    """(r_d, discriminant): r_u = r_d / (1 + k r_d^2) inverted, the root of
    k r_u r_d^2 - r_d + r_u = 0 near r_u (radii in units of the focal length). There is no
    root where the discriminant 1 - 4 k r_u^2 is negative."""
    disc = 1.0 - 4.0 * k * r_u * r_u
    with np.errstate(invalid="ignore", divide="ignore"):
        r_d = np.where(
            np.abs(k * r_u) > 1e-12, (1 - np.sqrt(np.maximum(disc, 0))) / (2 * k * r_u), r_u
        )
    return r_d, disc


def _chosen_family(df_pts, ff_pts, df_size, ff_size, iterations) -> str:
    """The family that predicts the held-out squares best (capped RMS), the rotation-only
    "division" unless a flexible one halves its error."""
    cell = np.floor(df_pts / VALIDATION_BLOCK).astype(int)
    held = (cell[:, 0] + 2 * cell[:, 1]) % VALIDATION_SHARE == 0
    if held.sum() < 10 or (~held).sum() < 20:
        return "division"
    fit_df, fit_ff = df_pts[~held], ff_pts[~held]
    rotation_only = _rotation_only(fit_df, fit_ff, df_size, ff_size)
    scores = {"division": rotation_only}
    for family in ("radial", "angular"):
        p = _generic_start(rotation_only, family)
        objective = _objective(fit_df, fit_ff, family, p, df_size, ff_size)
        scores[family] = objective.refine(p, iterations // 2)[0]
    errors = {
        family: _capped_rms(_residuals(p[None], df_pts[held], ff_pts[held], family)[0], cap=20.0)
        for family, p in scores.items()
    }
    best = min(("radial", "angular"), key=errors.get)
    # Parallax also shows as held-out error, and the flexible families can fit some of it
    # and then extrapolate it: they must halve the simple model's error to be chosen.
    return best if errors[best] < SIMPLER_UNLESS * errors["division"] else "division"


def _accepted(params: np.ndarray, rms: float, family: str) -> LensPairPrior | None:
    return LensPairPrior(params, rms, family) if rms < 8.0 else None
