"""Unit tests of the alignment stages, each alone (issue 2 acceptance)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stitching.dlt import apply_homography, fit_homography, moving_dlt
from stitching.inliers import MultiHomographyInliers
from stitching.integration import fit_similarity
from stitching.mesh import MeshWarp

H_TRUE = np.array([[1.08, 0.06, 31.0], [-0.03, 0.92, -12.5], [1.2e-4, -2.1e-4, 1.0]])


def test_normalised_dlt_recovers_known_homography_from_exact_points():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 640, (40, 2))
    H = fit_homography(src, apply_homography(H_TRUE, src))
    assert np.abs(H - H_TRUE).max() < 1e-6


def test_normalised_dlt_is_exact_on_four_points():
    rng = np.random.default_rng(5)
    src = rng.uniform(0, 640, (4, 2))
    H = fit_homography(src, apply_homography(H_TRUE, src))
    assert np.abs(H - H_TRUE).max() < 1e-6


def test_dlt_needs_four_points():
    with pytest.raises(ValueError, match="at least 4"):
        fit_homography(np.zeros((3, 2)), np.zeros((3, 2)))


def test_moving_dlt_with_constant_weights_equals_dlt():
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 640, (60, 2))
    # Noisy points, so the two fits only agree if the weighting is really uniform.
    dst = apply_homography(H_TRUE, src) + rng.normal(0, 2.0, (60, 2))
    Hg = fit_homography(src, dst)
    centres = rng.uniform(0, 640, (7, 2))
    local = moving_dlt(src, dst, centres, sigma=10.0, gamma=1.0)
    assert np.abs(local - Hg).max() < 1e-6


def test_moving_dlt_is_local():
    """With a small sigma each centre follows the homography of the points around it."""
    rng = np.random.default_rng(2)
    H2 = H_TRUE.copy()
    H2[0, 2] += 25.0
    left, right = (
        rng.uniform([0, 0], [200, 480], (80, 2)),
        rng.uniform([440, 0], [640, 480], (80, 2)),
    )
    src = np.vstack([left, right])
    dst = np.vstack([apply_homography(H_TRUE, left), apply_homography(H2, right)])
    local = moving_dlt(src, dst, np.array([[100.0, 240.0], [540.0, 240.0]]), sigma=40, gamma=1e-6)
    probe = np.array([[100.0, 240.0]])
    assert np.abs(apply_homography(local[0], probe) - apply_homography(H_TRUE, probe)).max() < 0.05
    probe = np.array([[540.0, 240.0]])
    assert np.abs(apply_homography(local[1], probe) - apply_homography(H2, probe)).max() < 0.05


def test_inlier_selection_keeps_true_inliers_of_two_planes_among_half_outliers():
    rng = np.random.default_rng(3)
    H1 = np.array([[1.0, 0.02, 40], [0.01, 1.0, -20], [1e-4, 0, 1]])
    H2 = np.array([[0.9, -0.1, 200], [0.05, 1.1, -60], [-2e-4, 1e-4, 1]])
    a = rng.uniform(0, 320, (150, 2))
    b = rng.uniform(320, 640, (150, 2))
    src = np.vstack([a, b])
    dst = np.vstack([apply_homography(H1, a), apply_homography(H2, b)])
    dst += rng.normal(0, 0.5, dst.shape)
    outlier_src = rng.uniform(0, 640, (300, 2))
    outlier_dst = rng.uniform(0, 640, (300, 2))
    selection = MultiHomographyInliers().select(
        np.vstack([src, outlier_src]), np.vstack([dst, outlier_dst])
    )
    assert selection.mask[:300].mean() >= 0.9
    assert selection.mask[300:].mean() <= 0.05
    assert selection.hypotheses == 500


def test_similarity_fit_recovers_rotation_scale_translation():
    angle, scale = np.radians(35.0), 1.7
    S = np.array(
        [
            [scale * np.cos(angle), -scale * np.sin(angle), 12.0],
            [scale * np.sin(angle), scale * np.cos(angle), -40.0],
            [0, 0, 1],
        ]
    )
    src = np.random.default_rng(4).uniform(0, 100, (20, 2))
    assert np.abs(fit_similarity(src, apply_homography(S, src)) - S).max() < 1e-9


def test_mesh_forward_and_inverse_maps_agree_with_the_homography():
    mesh = MeshWarp.from_function((640, 480), 8, lambda p: apply_homography(H_TRUE, p))
    pts = np.random.default_rng(5).uniform(5, 470, (500, 2))
    assert np.abs(mesh.map_points(pts) - apply_homography(H_TRUE, pts)).max() < 0.02
    map_x, map_y = mesh.inverse_maps((900, 700))
    canvas = np.round(apply_homography(H_TRUE, pts)).astype(int)
    canvas = canvas[(canvas >= 0).all(axis=1) & (canvas < [900, 700]).all(axis=1)]
    assert len(canvas) > 400
    back = np.stack([map_x[canvas[:, 1], canvas[:, 0]], map_y[canvas[:, 1], canvas[:, 0]]], 1)
    expected = apply_homography(np.linalg.inv(H_TRUE), canvas.astype(float))
    assert np.abs(back - expected).max() < 0.02


@pytest.mark.parametrize("size", [(640, 480), (641, 479), (100, 37)])
def test_mesh_forward_maps_are_map_points_at_every_pixel(size):
    """The separable fast path of forward_maps is the piecewise-linear map of map_points, for
    image sides that are and are not multiples of the step; -10 where a vertex is not
    finite; float32 maps that cv2.remap takes."""
    grid = MeshWarp.grid(size, 8.0)
    vertices = grid * 1.1 + 5 + 3 * np.sin(grid / 50)
    vertices[2, 3] = np.nan
    mesh = MeshWarp(size, 8.0, vertices)
    map_x, map_y = mesh.forward_maps()
    ys, xs = np.mgrid[0 : size[1], 0 : size[0]]
    expected = mesh.map_points(np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float))
    expected = np.nan_to_num(expected, nan=-10.0).reshape(size[1], size[0], 2)
    assert map_x.dtype == map_y.dtype == np.float32 and (map_x == -10).any()
    assert np.abs(map_x - expected[..., 0]).max() < 1e-3
    assert np.abs(map_y - expected[..., 1]).max() < 1e-3
    cv2.remap(np.zeros((size[1], size[0]), np.uint8), map_x, map_y, cv2.INTER_LINEAR)


def test_mesh_jacobian_matches_finite_differences():
    mesh = MeshWarp.from_function((640, 480), 8, lambda p: apply_homography(H_TRUE, p))
    p = np.array([[203.0, 117.0]])
    jac = mesh.jacobians(p)[0]
    eps = 1e-3
    dx = (mesh.map_points(p + [eps, 0]) - mesh.map_points(p - [eps, 0]))[0] / (2 * eps)
    dy = (mesh.map_points(p + [0, eps]) - mesh.map_points(p - [0, eps]))[0] / (2 * eps)
    assert np.allclose(jac, np.stack([dx, dy], axis=1), atol=1e-6)


def test_locally_inconsistent_flags_a_consistent_cluster_of_wrong_matches():
    """A smooth residual field (lens error, parallax) passes; a cluster of matches that agree
    with each other but are 20 px off their surroundings (a repeated texture) is flagged."""
    from stitching.inliers import locally_inconsistent

    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 640, (400, 2))
    residual = np.stack([0.01 * pts[:, 0], -0.008 * pts[:, 1]], axis=1)  # up to 6 px, smooth
    residual += rng.normal(0, 0.3, residual.shape)
    cluster = np.linalg.norm(pts - [400, 300], axis=1) < 30
    residual[cluster] += [20.0, 5.0]
    flagged = locally_inconsistent(pts, residual)
    assert flagged[cluster].mean() > 0.8
    assert flagged[~cluster].mean() < 0.05


def test_holdout_predicts_each_block_from_the_others():
    """Correspondences of one smooth DF -> FF map: each held-out block is predicted to well
    under a pixel. Shift one block's correspondences by 6 px (a warp that is wrong there)
    and the held-out error of exactly that block says so."""
    from stitching.align import Aligner
    from stitching.integration import IntegratedWarp

    rng = np.random.default_rng(5)
    df = rng.uniform([100, 60], [540, 420], (1500, 2))
    ff = apply_homography(H_TRUE, df) + rng.normal(0, 0.2, df.shape)
    valid = np.ones((480, 640), bool)
    aligner = Aligner()
    warp = IntegratedWarp()
    args = (fit_homography(df, ff), (640, 480), (640, 480), valid, None)
    errors = aligner.holdout(warp, df, ff, *args)
    assert np.sqrt(np.nanmean(errors**2)) < 0.5
    block = (np.floor(df / aligner.holdout_block) == [5, 4]).all(axis=1)
    ff[block] += [6.0, 0.0]
    errors = aligner.holdout(warp, df, ff, *args)
    assert np.nanmedian(errors[block]) > 3.0
    assert np.nanmedian(errors[~block]) < 0.5


def test_untangled_opens_a_fold_and_keeps_the_kept_vertices():
    """A crease (a band of vertices pushed back over their neighbours, det J < 0) is opened
    by the Laplacian steps; the vertices marked to keep do not move."""
    from stitching.integration import cell_areas, untangled

    grid = MeshWarp.grid((640, 480), 8.0)
    folded = grid.copy()
    folded[20:23, 10:50, 1] -= 14.0  # rows pushed up over the two rows above them
    assert (cell_areas(folded) <= 0).any()
    keep = np.zeros(grid.shape[:2], bool)
    keep[40:, :] = True
    out = untangled(folded, keep)
    assert (cell_areas(out) > 0).all()
    np.testing.assert_array_equal(out[keep], folded[keep])


def test_unfolded_opens_a_fold_inside_the_overlap_and_moves_little_else():
    """A crease where the DF lands inside FF (contradicting data: two DF pixels cannot show
    one FF pixel) is opened too; vertices away from it stay where they were."""
    from stitching.integration import cell_areas, unfolded

    df_size, ff_size = (320, 240), (640, 480)
    grid = MeshWarp.grid(df_size, 8.0)
    positions = grid * 1.5 + 40.0  # every vertex lands inside FF
    positions[12:14, 10:30, 1] -= 20.0  # a band pushed back over the rows above it
    assert (cell_areas(positions) <= 0).any()
    out = unfolded(MeshWarp(df_size, 8.0, positions), ff_size, np.ones(df_size[::-1], bool))
    assert (cell_areas(out.vertices) > 0).all()
    far = np.ones(grid.shape[:2], bool)
    far[8:18, 6:34] = False
    np.testing.assert_array_equal(out.vertices[far], positions[far])


def test_a_stray_band_away_from_the_data_is_not_overlap():
    """Only the parts of the overlap that hold a vertex with data weigh the warp towards the
    local fit: a band the extension happens to carry into FF elsewhere does not."""
    from stitching.integration import _connected_to

    overlap = np.zeros((30, 40), bool)
    overlap[5:15, 25:38] = True  # where the data are
    overlap[20:28, 2:6] = True  # a stray band across the image
    known = np.zeros_like(overlap)
    known[8:12, 28:34] = True
    out = _connected_to(overlap, known)
    assert out[5:15, 25:38].all()
    assert not out[20:28, 2:6].any()


@pytest.mark.parametrize("rig_name", ["room_flir_ortho_rot270", "room_brown_stereo_rot90"])
def test_lens_consensus_finds_ten_true_matches_among_sixty(rig_name):
    """Where SIFT finds ~10 true matches in a thin strip among ~60 (a wide fisheye's rim), the
    multi-homography selection finds too few; the lens-model consensus keeps the true ones.
    Truth correspondences of rigs whose lenses it does not assume (orthographic-like and
    stereographic Kannala-Brandt DFs, Brown-Conrady FF), with parallax."""
    from stitching.consensus import LensConsensus
    from stitching.scenes import RIGS, render_pair

    pair = render_pair(RIGS[rig_name])
    rng = np.random.default_rng(7)
    # A strip along FF's lower edge, a third of the width: as little spread as real matches.
    ff_truth, df_truth = pair.truth_ff, pair.truth_df
    x0 = rng.uniform(ff_truth[:, 0].min(), ff_truth[:, 0].max() - 200)
    strip = (ff_truth[:, 1] > ff_truth[:, 1].max() - 60) & (np.abs(ff_truth[:, 0] - x0 - 100) < 100)
    true = rng.choice(np.flatnonzero(strip), 10, replace=False)
    ff = np.concatenate(
        [ff_truth[true] + rng.normal(0, 0.7, (10, 2)), rng.uniform(0, [640, 480], (50, 2))]
    )
    df = np.concatenate([df_truth[true], rng.uniform(0, [640, 480], (50, 2))])
    found = LensConsensus().select(df, ff, (640, 480), (640, 480))
    assert found is not None
    prior, inliers = found
    assert inliers[:10].sum() >= 9 and inliers[10:].sum() <= 1
    # The rotation-only prior is a pre-alignment: within the guided re-matching's radius
    # (40 px) of the truth in the strip.
    error = np.linalg.norm(prior.map(df_truth[strip]) - ff_truth[strip], axis=1)
    assert np.nanpercentile(error, 90) < 40


def test_a_few_gross_misses_do_not_swamp_the_held_out_estimate_but_many_count():
    """Among hundreds of held-out correspondences predicted within a pixel, a few wrong
    matches 100 px off (under 1 %) are counted apart, not in the RMS; 3 % of them are a
    region the warp gets wrong, and they are in it."""
    from stitching.holdout import holdout_summary

    rng = np.random.default_rng(3)
    ff_pts = rng.uniform(0, 640, (1000, 2)) * [1, 0.75]
    errors = np.abs(rng.normal(0, 0.5, 1000))
    errors[:5] = 100.0
    few = holdout_summary(errors, ff_pts, (640, 480))
    assert few["gross"] == 5 and few["rms"] < 1.0 and few["n"] == 1000
    errors[:30] = 100.0
    many = holdout_summary(errors, ff_pts, (640, 480))
    assert many["gross"] == 30 and many["rms"] > 15.0


class _HomographyPrior:
    """A stand-in lens prior: DF -> FF by H_TRUE (the prior's one method the warp uses)."""

    def map(self, df_points):
        return apply_homography(H_TRUE, df_points)


def _flow_beyond_the_matches(flow_bias: float):
    """A DF -> FF pair (H_TRUE, which the lens prior also is) whose feature matches cover
    only the left half of the overlap, and dense flow all over it that, on the right half,
    is off the truth by a bias growing linearly to ``flow_bias`` px at the right edge (flow
    that locked onto a wrong pre-warp, say). Returns the correspondences, their held-out
    errors (DF px) under the warp fitted to all of them, the unsupported part of the overlap
    and the true RMS error of that warp over the overlap (DF px)."""
    from stitching.align import Aligner
    from stitching.holdout import unsupported_gaps
    from stitching.integration import IntegratedWarp

    rng = np.random.default_rng(11)
    size = (640, 480)
    valid = np.ones((480, 640), bool)
    prior = _HomographyPrior()
    features = rng.uniform([20, 20], [300, 460], (150, 2))
    ys, xs = np.mgrid[4:480:8, 4:640:8]
    dense = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    df = np.concatenate([features, dense])
    ff = apply_homography(H_TRUE, df) + rng.normal(0, 0.2, df.shape)
    ff[len(features) :, 1] += flow_bias * np.clip((dense[:, 0] - 320) / 320, 0, 1)
    warp = IntegratedWarp()
    Hg = fit_homography(df, ff)
    _, df_mesh = warp.build(df, ff, Hg, size, size, valid, prior)
    aligner = Aligner()
    held_out = aligner.holdout(warp, df, ff, Hg, size, size, valid, prior)
    held_out /= np.sqrt(np.abs(np.linalg.det(df_mesh.jacobians(df))))
    n = len(features)
    reach = aligner.holdout_block / 2
    unsupported = unsupported_gaps(df_mesh, warp, prior, df[:n], ff[:n], valid, valid, reach)
    # The truth over the overlap: every DF pixel (on a 4 px grid) that lands inside FF.
    ys, xs = np.mgrid[0:480:4, 0:640:4]
    p = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    truth = apply_homography(H_TRUE, p)
    inside = (truth >= 0).all(axis=1) & (truth < size).all(axis=1)
    scale = np.sqrt(np.abs(np.linalg.det(df_mesh.jacobians(p[inside]))))
    error = np.linalg.norm(df_mesh.map_points(p[inside]) - truth[inside], axis=1) / scale
    return df, held_out, unsupported, float(np.sqrt(np.nanmean(error**2)))


def test_the_estimate_sees_a_warp_that_only_unchecked_flow_supports():
    """Flow that no feature match backs pulls the right half of the warp up to 12 px off: the
    blocked cross-validation alone is fooled (the flow agrees with itself), the estimate
    over the whole overlap is within a factor of 2 of the true error."""
    from stitching.holdout import holdout_summary

    df, held_out, unsupported, true = _flow_beyond_the_matches(flow_bias=12.0)
    assert true > 2.0
    summary = holdout_summary(held_out, df, (640, 480), unsupported)
    assert summary["cv_rms"] < true / 2  # what the estimate was before
    assert 0.4 < summary["unsupported_share"] < 0.6
    assert true / 2 <= summary["rms"] <= 2 * true


def test_the_estimate_stays_low_where_the_flow_agrees_with_the_matches():
    """The same coverage with flow that is right: the estimate stays near the true error
    (well under the limit), as far from the matches they predict the same warp."""
    from stitching.align import MAX_HOLDOUT
    from stitching.holdout import holdout_summary

    df, held_out, unsupported, true = _flow_beyond_the_matches(flow_bias=0.0)
    assert true < 0.5
    summary = holdout_summary(held_out, df, (640, 480), unsupported)
    assert summary["unsupported_share"] > 0.4
    assert summary["rms"] < 1.0 < MAX_HOLDOUT
