"""The lens-pair prior (stitching/lens_prior.py): fitted where the correspondences are, it must
follow the real lenses where they are not, for lens families it does not assume."""

import numpy as np
import pytest

from stitching.lens_prior import FAMILIES, fit_lens_prior


def _band_and_beyond(rig_name: str, seed: int = 0):
    """Truth correspondences of a panorama rig (no parallax): 600 of the lower 60 % of FF's
    overlap (with 0.3 px noise) to fit, and all of the upper 40 % to extrapolate to."""
    from stitching.scenes import RIGS, render_pair

    pair = render_pair(RIGS[rig_name])
    rng = np.random.default_rng(seed)
    band = pair.truth_ff[:, 1] > np.percentile(pair.truth_ff[:, 1], 40)
    pick = rng.choice(np.flatnonzero(band), 600, replace=False)
    fit = (pair.truth_df[pick], pair.truth_ff[pick] + rng.normal(0, 0.3, (600, 2)))
    return fit, (pair.truth_df[~band], pair.truth_ff[~band])


@pytest.mark.slow
@pytest.mark.parametrize(
    ("rig_name", "family"),
    [
        ("pano_brown_equisolid", "radial"),  # Brown-Conrady FF, equisolid DF
        ("pano_kbwide_equisolid_rot120", "angular"),  # fisheye-like 160-degree FF
        ("pano_level", "division"),  # the families of the rotation-only start
    ],
)
def test_prior_extrapolates_along_lenses_it_does_not_assume(rig_name, family):
    """Fitted to the lower part of the overlap, the prior predicts the upper part to under
    1 px RMS, choosing by held-out error the family that fits the FF lens (the rotation-only
    model of earlier versions, an equidistant DF and a division-model FF, was 18 px off on
    the first rig and 5.6 px on the second)."""
    (df_fit, ff_fit), (df_beyond, ff_beyond) = _band_and_beyond(rig_name)
    prior = fit_lens_prior(df_fit, ff_fit, (640, 480), (640, 480))
    assert prior is not None and prior.family == family
    error = np.linalg.norm(prior.map(df_beyond) - ff_beyond, axis=1)
    assert np.isfinite(error).mean() > 0.99
    assert np.sqrt(np.nanmean(error**2)) < 1.0


def _tilted_fisheye(rng, n: int, noise: float):
    """Correspondences of an equidistant fisheye looking down, 40 degrees of tilt between
    the two cameras (the prior's "division" family): (df, ff with Gaussian ``noise`` px, the
    parameters, and their noise-free DF -> FF map), for n DF points where FF sees them."""
    from stitching.lens_prior import F_D, ROT, _project

    df = rng.uniform([120, 60], [520, 200], (n, 2))
    truth = np.zeros(22)
    truth[[F_D, 1, 2, 13, 14, 15, 16]] = 140.0, 320.0, 240.0, 300.0, 1.0, 320.0, 240.0
    truth[ROT] = np.radians([-40.0, 0.0, 0.0])

    def project(points):
        return _project(truth[None], points, "division")[0]

    ff = project(df)
    keep = np.isfinite(ff).all(axis=1)
    return df[keep], ff[keep] + rng.normal(0, noise, (keep.sum(), 2)), truth, project


def test_prior_warm_start_keeps_the_family_and_outliers_are_flagged():
    """A refit from a previous prior stays in its family and does not move on the same data;
    a cluster of wrong matches is flagged by :meth:`LensPairPrior.outliers`."""
    from stitching.lens_prior import ROT, _rotation_only

    df, ff, truth, _ = _tilted_fisheye(np.random.default_rng(3), 400, 0.2)
    assert np.abs(_rotation_only(df, ff, (640, 480), (640, 480))[ROT] - truth[ROT]).max() < 0.01
    prior = fit_lens_prior(df, ff, (640, 480), (640, 480))
    assert prior is not None and prior.family in FAMILIES and prior.rms < 0.5
    again = fit_lens_prior(df, ff, (640, 480), (640, 480), start=prior)
    assert again.family == prior.family
    assert np.abs(again.map(df) - prior.map(df)).max() < 0.2
    wrong = ff.copy()
    cluster = np.linalg.norm(df - df[0], axis=1) < 25
    wrong[cluster] += [15.0, -10.0]
    flagged = prior.outliers(df, wrong)
    assert flagged[cluster].mean() > 0.8 and flagged[~cluster].mean() < 0.05


def test_a_few_wrong_matches_do_not_sink_the_prior():
    """Matches from several frame pairs of a static scene repeat their wrong ones: 6 % of
    them 60-200 px off put the RMS over all at 15 px, over the 8 px a prior must explain.
    Judged on the matches it does not show to be wrong, the prior is found, as without them
    (before, the rotation-only start was refused and the warp went on without a prior)."""
    rng = np.random.default_rng(5)
    df, ff, _, project = _tilted_fisheye(rng, 600, 0.5)
    wrong = rng.random(len(df)) < 0.06
    angle = rng.uniform(0, 2 * np.pi, wrong.sum())
    ff[wrong] += rng.uniform(60, 200, wrong.sum())[:, None] * np.stack(
        [np.cos(angle), np.sin(angle)], axis=1
    )
    everything = np.linalg.norm(ff - project(df), axis=1)
    assert np.sqrt(np.mean(np.minimum(everything, 50.0) ** 2)) > 8.0
    prior = fit_lens_prior(df, ff, (640, 480), (640, 480), family="division")
    assert prior is not None and prior.rms < 1.5
    error = np.linalg.norm(prior.map(df[~wrong]) - project(df[~wrong]), axis=1)
    assert np.sqrt(np.mean(error**2)) < 0.5
