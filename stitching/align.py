"""The alignment pipeline (docs/design.md steps 1-7): FF + DF images -> :class:`AlignmentModel`."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from . import quality
from .consensus import LensConsensus
from .densify import FlowDensifier, PrewarpMatcher
from .dlt import apply_homography, fit_homography, moving_dlt
from .errors import AlignmentError
from .features import Matches, SiftMatcher
from .holdout import holdout_summary, unsupported_gaps
from .images import check_image, valid_mask
from .inliers import InlierSelection, MultiHomographyInliers
from .integration import IntegratedWarp, fit_similarity, unfolded
from .lens_prior import LensPairPrior, fit_lens_prior
from .mesh import MeshWarp
from .model import AlignmentModel
from .occlusion import occluded_in_df

MIN_MATCHES = 12
MIN_INLIERS = 12
#: Largest RMS residual (px) of the correspondences under the final warp that we still trust.
MAX_RESIDUAL = 4.0
#: Largest RMS (DF px) of the held-out error estimate (:meth:`Aligner.holdout`) we still trust.
MAX_HOLDOUT = 3.0
#: Least share of the correspondences a lens prior must map (into FF) to be used.
MIN_PRIOR_REACH = 0.95
#: The canvas may not exceed this many times the two input images' area together.
MAX_CANVAS_FACTOR = 3.0


@dataclass
class Aligner:
    """The stages of the alignment, each swappable: features and matching, inlier selection
    (with a lens-model consensus for pairs whose true matches are too few for it), the warp
    (global DLT + Moving DLT + integration), densification. ``refinements`` is the number of
    densify-and-refit rounds after the first warp: one, since the guided re-match and the lens
    prior bring the first warp within the flow's reach; a second round costs 0.3-0.4 s a pair
    and kept no more of ``bench align``'s 75 runs within its accuracy bounds (40 against 40
    under OpenCV 4.12, 39 against 42 under 5.1)."""

    matcher: SiftMatcher = field(default_factory=SiftMatcher)
    inliers: MultiHomographyInliers = field(default_factory=MultiHomographyInliers)
    #: The fallback of ``inliers`` when it finds too few (None: refuse such pairs).
    consensus: LensConsensus | None = field(default_factory=LensConsensus)
    warp: IntegratedWarp = field(default_factory=IntegratedWarp)
    densifier: FlowDensifier | None = field(default_factory=FlowDensifier)
    #: Default: a PrewarpMatcher on ``matcher``.
    rematcher: PrewarpMatcher | None = None
    rematch_rounds: int = 1
    refinements: int = 1
    #: Folds of the spatially blocked cross-validation behind stats["holdout_px"].
    holdout_folds: int = 5
    #: Side (DF px) of the square blocks that the folds hold out whole.
    holdout_block: float = 48.0
    dense_sigma: float = 12.0
    outlier_px: float = 3.0
    lens_prior: bool = True
    #: Images wider than this are aligned at this width (aspect kept) and the model is scaled
    #: up to them (:meth:`AlignmentModel.for_images`): the stages' parameters are in pixels
    #: of a ~640 px wide image (the paper's), and a 1280 px pair costs ~4x the time. None: as
    #: given.
    max_width: int | None = 640

    def __post_init__(self):
        if self.rematcher is None:
            self.rematcher = PrewarpMatcher(self.matcher)

    def _prior(
        self, df_pts, ff_pts, df_size, ff_size, start=None, family=None
    ) -> LensPairPrior | None:
        if not self.lens_prior:
            return None
        fitted = fit_lens_prior(df_pts, ff_pts, df_size, ff_size, start=start, family=family)
        if (
            fitted is None
            or (start is not None and fitted.rms > max(2.0, 1.5 * start.rms))
            # A prior that has no image for many correspondences cannot guide the warp.
            or np.isfinite(fitted.map(df_pts)).all(axis=1).mean() < MIN_PRIOR_REACH
        ):
            # Dense flow on the robot's own body or on moving things can spoil a refit.
            return start
        return fitted

    def match(self, ff, df, ff_valid, df_valid) -> tuple[Matches, InlierSelection]:
        """Stages 1-2 on one pair: putative matches and the multi-homography inliers among
        them (the reference methods of ``bench align`` start from these)."""
        view = (ff, df, ff_valid, df_valid)
        return self._select(self._putative([self.matcher.detect(ff, ff_valid)], [view]))

    def _putative(self, ff_features, views) -> Matches:
        """The putative matches of every pair, FF's features given (they are reused)."""
        return _enough(
            _concat(
                self.matcher.match_descriptors(*feat, *self.matcher.detect(d, dv))
                for feat, (_, d, _, dv) in zip(ff_features, views, strict=True)
            )
        )

    def _select(self, matches: Matches) -> tuple[Matches, InlierSelection]:
        selection = self.inliers.select(matches.df, matches.ff)
        if selection.mask.sum() < MIN_INLIERS:
            raise AlignmentError(
                f"only {selection.mask.sum()} of {len(matches)} matches are geometrically "
                f"consistent (need {MIN_INLIERS}): the images do not seem to overlap; check "
                "that both cameras see the floor just ahead of the robot"
            )
        return matches, selection

    def _consistent(self, matches: Matches, df_size, ff_size):
        """(inliers, their selection, None, None) by the multi-homography selection or, when
        it finds too few, (inliers, their selection, the rotation-only prior they agree on,
        the selection's refusal) by :class:`LensConsensus`."""
        try:
            matches, selection = self._select(matches)
            return matches.subset(selection.mask), selection, None, None
        except AlignmentError as refusal:
            found = self.consensus and self.consensus.select(
                matches.df, matches.ff, df_size, ff_size
            )
            if not found:
                raise
            prior, agree = found
            selection = InlierSelection(agree, self.consensus.hypotheses, models=1)
            return matches.subset(agree), selection, prior, refusal

    def align(
        self,
        ff: np.ndarray,
        df: np.ndarray,
        more_pairs: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    ) -> AlignmentModel:
        """The model of the pair (ff, df). ``more_pairs``: further (FF, DF) frames of the same
        rigid rig (e.g. along a short drive), each of the sizes of the first: their
        correspondences join the first pair's in one fit, so texture that one frame lacks
        another supplies. The canvas and the valid masks are the first pair's."""
        started = time.perf_counter()
        pairs = [(check_image(ff, "FF"), check_image(df, "DF"))]
        for i, (f, d) in enumerate(more_pairs, 2):
            f, d = check_image(f, f"FF of pair {i}"), check_image(d, f"DF of pair {i}")
            if f.shape != pairs[0][0].shape or d.shape != pairs[0][1].shape:
                raise AlignmentError(
                    f"pair {i} has other image sizes than the first ({f.shape[1::-1]} and "
                    f"{d.shape[1::-1]}): all pairs must come from the same two cameras"
                )
            pairs.append((f, d))
        ff, df = pairs[0]
        small = [tuple(_narrowed(im, self.max_width) for im in pair) for pair in pairs]
        if small[0][0] is ff and small[0][1] is df:
            return self._align(pairs, started)
        model = self._align(small, started).for_images(ff.shape[1::-1], df.shape[1::-1])
        model.stats["seconds"] = time.perf_counter() - started
        return model

    def _align(self, pairs: list[tuple[np.ndarray, np.ndarray]], started: float) -> AlignmentModel:
        try:
            return self._fitted(pairs, started)
        except np.linalg.LinAlgError as exc:
            raise AlignmentError(
                f"the alignment is numerically degenerate ({exc}): the matches do not pin "
                "down a warp; retry with a static, well-textured scene in the shared view"
            ) from exc

    def _fitted(self, pairs: list[tuple[np.ndarray, np.ndarray]], started: float) -> AlignmentModel:
        views = [(ff, df, valid_mask(ff), valid_mask(df)) for ff, df in pairs]
        ff, df, ff_valid, df_valid = views[0]
        ff_size = (ff.shape[1], ff.shape[0])
        df_size = (df.shape[1], df.shape[0])

        features = [self.matcher.detect(f, fv) for f, _, fv, _ in views]
        matches = self._putative(features, views)
        inl, selection, seed_prior, refusal = self._consistent(matches, df_size, ff_size)
        try:
            return self._fitted_from(views, features, matches, inl, selection, seed_prior, started)
        except AlignmentError as exc:
            if refusal is None:
                raise
            # The selection's reason is the first one; the consensus only tried to rescue it.
            raise AlignmentError(
                f"{refusal} (a lens-model consensus of {len(inl)} matches was tried: {exc})"
            ) from exc

    def _fitted_from(self, views, features, matches, inl, selection, seed_prior, started):
        """Stages 3-7 from the first inliers (and the prior they agree on, if any)."""
        ff, df, ff_valid, df_valid = views[0]
        ff_size = (ff.shape[1], ff.shape[0])
        df_size = (df.shape[1], df.shape[0])
        Hg = fit_homography(inl.df, inl.ff)
        ff_mesh, df_mesh = self.warp.build(
            inl.df, inl.ff, Hg, df_size, ff_size, df_valid, seed_prior
        )
        prior = None
        for _ in range(self.rematch_rounds):
            extra = _concat(
                self.rematcher.matches(f, d, df_mesh, fv, dv, feat)
                for feat, (f, d, fv, dv) in zip(features, views, strict=True)
            )
            matches = matches.concat(extra)
            inl, selection, _, _ = self._consistent(matches, df_size, ff_size)
            # The rotation-only model finds the wrong matches; the family is chosen without them.
            prior = self._prior(inl.df, inl.ff, df_size, ff_size, family="division")
            if prior is not None:
                inl = inl.subset(~prior.outliers(inl.df, inl.ff))
                prior = self._prior(inl.df, inl.ff, df_size, ff_size)
            ff_mesh, df_mesh = self.warp.build(
                inl.df, inl.ff, Hg, df_size, ff_size, df_valid, prior
            )
        ff_pts, df_pts = inl.ff, inl.df
        dense = 0
        warp = replace(self.warp, sigma=self.dense_sigma)
        for _ in range(self.refinements if self.densifier else 0):
            found = [self.densifier.correspondences(f, d, df_mesh, *v) for f, d, *v in views]
            add_ff = np.concatenate([a for a, _ in found])
            add_df = np.concatenate([b for _, b in found])
            if len(add_ff) == 0:
                break
            ff_pts = np.concatenate([inl.ff, add_ff])
            df_pts = np.concatenate([inl.df, add_df])
            ff_mesh, df_mesh = warp.build(df_pts, ff_pts, Hg, df_size, ff_size, df_valid, prior)
            # Robust refit: flow vectors the fitted warp cannot explain are outliers.
            gap = np.linalg.norm(df_mesh.map_points(df_pts) - ff_pts, axis=1)
            fits = np.nan_to_num(gap, nan=np.inf) < self.outlier_px
            if fits.sum() < MIN_INLIERS:
                raise AlignmentError(
                    f"the warp fitted to {len(fits)} feature matches and flow vectors explains "
                    f"only {fits.sum()} of them within {self.outlier_px:g} px (need "
                    f"{MIN_INLIERS}): the shared view gives no consistent alignment; retry "
                    "with a static, well-textured scene in the shared view"
                )
            ff_pts, df_pts = ff_pts[fits], df_pts[fits]
            dense = int(fits[len(inl) :].sum())
            prior = self._prior(df_pts, ff_pts, df_size, ff_size, start=prior)
            ff_mesh, df_mesh = warp.build(df_pts, ff_pts, Hg, df_size, ff_size, df_valid, prior)

        held_out = self.holdout(warp, df_pts, ff_pts, Hg, df_size, ff_size, df_valid, prior)
        held_out /= np.sqrt(np.abs(np.linalg.det(df_mesh.jacobians(df_pts))))
        df_mesh = unfolded(df_mesh, ff_size, df_valid)
        # The estimate covers the overlap the model will show: not the DF pixels that show
        # something else than FF's scene (the robot's body at the fisheye's rim), which the
        # model drops. No correspondence can be there, and no error of the warp means anything.
        occluded = occluded_in_df(ff, df, df_mesh, df_valid)
        # The first correspondences are the feature matches, the rest dense flow.
        matched = len(ff_pts) - dense
        unsupported = unsupported_gaps(
            df_mesh,
            warp,
            prior,
            df_pts[:matched],
            ff_pts[:matched],
            df_valid & ~occluded,
            ff_valid,
            reach=self.holdout_block / 2,
        )
        holdout = holdout_summary(held_out, ff_pts, ff_size, unsupported)
        if not holdout["rms"] <= MAX_HOLDOUT:
            share = holdout.get("unsupported_share", 0.0)
            raise AlignmentError(
                f"the alignment's held-out error is {holdout['rms']:.1f} px RMS (limit "
                f"{MAX_HOLDOUT:g}): correspondences it was not fitted to disagree with the "
                f"warp ({holdout['cv_rms']:.1f} px), and on the {100 * share:.0f} % of the "
                "overlap that no feature match reaches the warp is "
                f"{holdout.get('unsupported_gap', 0.0):.1f} px from what the matches predict; "
                "retry with a static, well-textured scene in the shared view"
            )
        ff_mesh, df_mesh = upright_layout(ff_mesh, df_mesh)
        model = canvas_model(ff_mesh, df_mesh, ff_valid, df_valid & ~occluded)
        residual = check_residual(model, inl.ff, inl.df)
        dense_gap = canvas_gap(model, ff_pts, df_pts)
        model.inlier_matches = (inl.ff.copy(), inl.df.copy())
        model.stats.update(
            matches=len(matches),
            inliers=len(inl),
            inlier_hypotheses=selection.hypotheses,
            inlier_models=selection.models,
            dense_correspondences=dense,
            correspondences=len(ff_pts),
            residual_px=float(np.sqrt(np.mean(residual**2))),
            residual_p90_px=float(np.percentile(residual, 90)),
            occluded_df_share=float(occluded.mean()),
            # Untangling opens folds outside the overlap, not a turned-over band next to it.
            folded_df_share=quality.folded_share(model, "df", model.valid["df"], stride=4),
            dense_residual_px=float(np.sqrt(np.nanmean(dense_gap**2))),
            lens_prior_rms_px=prior.rms if prior is not None else None,
            holdout_px=holdout,
            seconds=time.perf_counter() - started,
            far_model=self.warp.far,
            weight=self.warp.weight,
        )
        return model

    def holdout(self, warp, df_pts, ff_pts, Hg, df_size, ff_size, df_valid, prior) -> np.ndarray:
        """Per-correspondence error (FF px) of the warp fitted without it: the DF image is cut
        into ``holdout_block`` px squares, each square is assigned to one of
        ``holdout_folds`` folds, and each fold's correspondences are predicted by the warp
        (the same prior, Moving DLT of eqs. 6-7 and extension) built from the other folds.
        Whole squares are held out so the estimate also covers the gaps between
        correspondences, where the warp interpolates and extrapolates. NaN where a
        prediction misses (or a fold leaves too few points to fit)."""
        cell = np.floor(df_pts / self.holdout_block).astype(int)
        # A diagonal pattern: neighbouring squares fall in different folds.
        fold = (cell[:, 0] + 2 * cell[:, 1]) % self.holdout_folds
        errors = np.full(len(df_pts), np.nan)
        # With a prior, inside FF the warp is Moving DLT on the prior's output (ramp 1): it is
        # evaluated at the held-out points themselves, not at every mesh vertex (the mesh
        # interpolates it to far under 0.1 px), which is ~6x cheaper.
        direct = prior is not None and warp.weight == "extend"
        rectified = prior.map(df_pts) if direct else None
        for k in range(self.holdout_folds):
            out = fold == k
            if not out.any() or (~out).sum() < MIN_INLIERS:
                continue
            if direct:
                fit = ~out & np.isfinite(rectified).all(axis=1)
                at = rectified[out]
                H = moving_dlt(rectified[fit], ff_pts[fit], at, warp.sigma, warp.gamma)
                predicted = apply_homography(H, at)
            else:
                _, mesh = warp.build(
                    df_pts[~out], ff_pts[~out], Hg, df_size, ff_size, df_valid, prior
                )
                predicted = mesh.map_points(df_pts[out])
            errors[out] = np.linalg.norm(predicted - ff_pts[out], axis=1)
        return errors


def _concat(parts) -> Matches:
    """One :class:`Matches` of several (at least one)."""
    parts = list(parts)
    out = parts[0]
    for more in parts[1:]:
        out = out.concat(more)
    return out


def _enough(matches: Matches) -> Matches:
    """``matches``, or :class:`AlignmentError` when there are fewer than MIN_MATCHES."""
    if len(matches) < MIN_MATCHES:
        raise AlignmentError(
            f"only {len(matches)} feature matches between FF and DF (need {MIN_MATCHES}): "
            "the images share too little texture or do not overlap; point the cameras so "
            "that the floor ahead is seen by both, and light the scene"
        )
    return matches


def _narrowed(image: np.ndarray, max_width: int | None) -> np.ndarray:
    """``image`` scaled down to ``max_width`` (aspect kept), or itself when not wider."""
    h, w = image.shape[:2]
    if max_width is None or w <= max_width:
        return image
    size = (int(max_width), max(1, round(h * max_width / w)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def canvas_gap(model: AlignmentModel, ff_pts: np.ndarray, df_pts: np.ndarray) -> np.ndarray:
    """|map_ff(p) - map_df(p')| on the canvas (px) per correspondence (NaN off the canvas)."""
    return np.linalg.norm(model.map_points("df", df_pts) - model.map_points("ff", ff_pts), axis=1)


def check_residual(model: AlignmentModel, ff_pts: np.ndarray, df_pts: np.ndarray) -> np.ndarray:
    """Per-correspondence canvas distance |map_ff - map_df| (px); :class:`AlignmentError` when
    its RMS exceeds MAX_RESIDUAL or a correspondence misses the canvas."""
    gap = canvas_gap(model, ff_pts, df_pts)
    rms = float(np.sqrt(np.mean(gap**2)))
    if not np.isfinite(rms) or rms > MAX_RESIDUAL:
        raise AlignmentError(
            f"the alignment residual is {rms:.1f} px RMS (limit {MAX_RESIDUAL:g}): the matches "
            "do not fit one smooth warp; retry with a static, well-textured scene"
        )
    return gap


def upright_layout(ff_mesh: MeshWarp, df_mesh: MeshWarp) -> tuple[MeshWarp, MeshWarp]:
    """Undo any similarity the warp applied to FF, so FF is upright at its own resolution.

    With the default ``weight="extend"`` FF is already the identity and this changes nothing;
    with the paper's u-axis weights FF is warped by R = H Hl^-1 and we map its best
    similarity back.
    """
    grid = MeshWarp.grid(ff_mesh.image_size, ff_mesh.step).reshape(-1, 2)
    placed = ff_mesh.vertices.reshape(-1, 2)
    ok = np.isfinite(placed).all(1)
    S = fit_similarity(placed[ok], grid[ok])

    def moved(mesh: MeshWarp) -> MeshWarp:
        v = mesh.vertices.reshape(-1, 2)
        return MeshWarp(
            mesh.image_size, mesh.step, (v @ S[:2, :2].T + S[:2, 2]).reshape(mesh.vertices.shape)
        )

    return moved(ff_mesh), moved(df_mesh)


def canvas_model(
    ff_mesh: MeshWarp, df_mesh: MeshWarp, ff_valid: np.ndarray, df_valid: np.ndarray
) -> AlignmentModel:
    """Translate both meshes so the canvas starts at (0, 0) and holds every valid pixel."""
    corners = []
    for mesh, valid in ((ff_mesh, ff_valid), (df_mesh, df_valid)):
        g = MeshWarp.grid(mesh.image_size, mesh.step).reshape(-1, 2)
        h, w = valid.shape
        xi = np.clip(np.round(g[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(g[:, 1]).astype(int), 0, h - 1)
        near = _near_valid(valid, mesh.step)[yi, xi]
        v = mesh.vertices.reshape(-1, 2)[near]
        if not np.isfinite(v).all():
            raise AlignmentError(
                "the warp sends part of an image to infinity (the overlap is too small or the "
                "matches are degenerate); aim the cameras for a larger shared view"
            )
        corners.append(v)
    pts = np.concatenate(corners)
    lo = np.floor(pts.min(axis=0))
    hi = np.ceil(pts.max(axis=0))
    size = (hi - lo + 1).astype(int)
    area_in = ff_valid.size + df_valid.size
    if size[0] * size[1] > MAX_CANVAS_FACTOR * area_in:
        raise AlignmentError(
            f"the stitched canvas would be {size[0]}x{size[1]} pixels, over "
            f"{MAX_CANVAS_FACTOR:g}x the two inputs together: the alignment is degenerate "
            "(too little or too distorted overlap)"
        )
    offset = -lo
    warps = {"ff": ff_mesh.translated(offset), "df": df_mesh.translated(offset)}
    return AlignmentModel((int(size[0]), int(size[1])), warps, {"ff": ff_valid, "df": df_valid})


def _near_valid(valid: np.ndarray, step: float) -> np.ndarray:
    return (
        cv2.dilate(valid.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=int(step // 2)) > 0
    )


def align(
    ff: np.ndarray,
    df: np.ndarray,
    more_pairs: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    **options,
) -> AlignmentModel:
    """Align a forward wide-angle (FF) and a downward fisheye (DF) BGR uint8 image.

    ``more_pairs``: further (FF, DF) frame pairs of the same rig, fitted together with the
    first (see :meth:`Aligner.align`). Keyword options override :class:`Aligner` fields.
    Raises :class:`AlignmentError` with a message saying what is wrong and what to try.
    """
    return Aligner(**options).align(ff, df, more_pairs)
