"""The public alignment API on a real pair, and every bad-input case (issue 2)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

import stitching
from stitching import quality
from stitching.align import canvas_model, check_residual
from stitching.images import read_image
from stitching.mesh import MeshWarp

from .shared_data import real_image


def test_model_maps_inliers_together_and_reports_stats(carpark_model):
    model = carpark_model
    ff_pts, df_pts = model.inlier_matches
    gap = np.linalg.norm(model.map_points("ff", ff_pts) - model.map_points("df", df_pts), axis=1)
    assert np.median(gap) < 1.0
    for key in ("matches", "inliers", "residual_px", "seconds", "dense_correspondences"):
        assert key in model.stats
    assert model.stats["inliers"] <= model.stats["matches"]


def test_save_load_round_trips_exactly(carpark_model, tmp_path):
    path = tmp_path / "model.npz"
    carpark_model.save(path)
    loaded = stitching.AlignmentModel.load(path)
    assert loaded.canvas_size == carpark_model.canvas_size
    assert loaded.stats == carpark_model.stats
    for name in ("ff", "df"):
        assert np.array_equal(loaded.warps[name].vertices, carpark_model.warps[name].vertices)
        assert np.array_equal(loaded.valid[name], carpark_model.valid[name])
        a, b = loaded.tables(name), carpark_model.tables(name)
        assert a.roi == b.roi
        assert np.array_equal(a.map1, b.map1) and np.array_equal(a.map2, b.map2)


def test_load_rejects_a_file_that_is_not_a_model(tmp_path):
    path = tmp_path / "junk.npz"
    path.write_bytes(b"not a model")
    with pytest.raises(stitching.AlignmentError, match="not a telestitch alignment model"):
        stitching.AlignmentModel.load(path)


def test_map_points_gives_nan_off_the_canvas(carpark_model):
    w, h = carpark_model.image_size("ff")
    pts = np.array([[w / 2, h / 2], [-50.0, 10.0], [w + 100.0, 10.0], [10.0, h + 5.0]])
    out = carpark_model.map_points("ff", pts)
    assert np.isfinite(out[0]).all()
    assert np.isnan(out[1:]).all()


def test_warp_tables_cover_each_image(carpark_model):
    for name in ("ff", "df"):
        t = carpark_model.tables(name)
        x0, y0, x1, y1 = t.roi
        assert t.mask.shape == (y1 - y0, x1 - x0) and t.mask.mean() > 0.5


def test_unreadable_file(tmp_path):
    with pytest.raises(stitching.AlignmentError, match="no such file"):
        read_image(tmp_path / "missing.jpg")
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(stitching.AlignmentError, match="not an image"):
        read_image(bad)


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((480, 640, 3), np.float32), "dtype float32"),
        (np.zeros((480, 640, 4), np.uint8), r"shape \(480, 640, 4\)"),
        (np.zeros((20, 20, 3), np.uint8), "at least"),
        (np.full((480, 640, 3), 128, np.uint8), "blank"),
        ([[1, 2], [3, 4]], "numpy array"),
    ],
)
def test_bad_arrays(image, message, carpark):
    with pytest.raises(stitching.AlignmentError, match=message):
        stitching.align(image, carpark[1])
    with pytest.raises(stitching.AlignmentError, match=message):
        stitching.align(carpark[0], image)


def test_too_few_matches(carpark):
    smooth = np.zeros((480, 640, 3), np.uint8)
    smooth[:] = np.linspace(40, 200, 640, dtype=np.uint8)[None, :, None]
    with pytest.raises(stitching.AlignmentError, match="feature matches"):
        stitching.align(smooth, carpark[1])


def test_images_that_do_not_overlap():
    a = real_image("textures/boat1.jpg")
    b = real_image("textures/newspaper1.jpg")
    with pytest.raises(stitching.AlignmentError, match="overlap|matches"):
        stitching.align(a, b)


class _FlowOnNothing:
    """A densifier stage whose "flow" points every DF sample at a random FF pixel, as flow
    that locked onto nothing would (a stand-in stage, not a mock: it replaces DIS flow,
    which does not fail this way on a real pair)."""

    def correspondences(self, ff, df, df_mesh, ff_valid, df_valid):
        rng = np.random.default_rng(5)
        ys, xs = np.mgrid[8:480:12, 8:640:12]
        df_pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
        return rng.uniform([0, 0], [640, 480], df_pts.shape), df_pts


def test_flow_that_no_warp_explains_is_refused(carpark):
    """When the warp fitted to the matches and the flow explains almost none of them, the
    refusal says so (it used to go on with no correspondences at all)."""
    from stitching.align import Aligner

    with pytest.raises(stitching.AlignmentError, match="explains only"):
        Aligner(densifier=_FlowOnNothing()).align(*carpark)


def test_absurd_residual_is_refused(carpark_model):
    ff_pts, df_pts = carpark_model.inlier_matches
    with pytest.raises(stitching.AlignmentError, match="residual"):
        check_residual(carpark_model, ff_pts, df_pts + 25.0)


def test_absurd_canvas_is_refused():
    valid = np.ones((480, 640), bool)
    ff = MeshWarp.from_function((640, 480), 8, lambda q: q)
    huge = MeshWarp.from_function((640, 480), 8, lambda p: p * 6.0)
    with pytest.raises(stitching.AlignmentError, match="canvas would be"):
        canvas_model(ff, huge, valid, valid)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["football", "railtracks", "carpark"])
def test_real_pairs_align_better_than_one_global_homography(name):
    """Real photos have no ground truth: the figure is the NCC over the overlap (as in
    ``telestitch bench align``), 640 px wide."""
    ff, df = (real_image(f"pairs/{name}_{side}.jpg") for side in "ab")
    ours, reference = quality.overlap_ncc_against_global_homography(ff, df)
    assert reference is not None and ours > reference


def test_fisheye_rim_pair_fails_clearly():
    """The GoPro Fusion's two back-to-back ~190-degree fisheyes share only their rims, where
    both compress the scene the most: no FF + DF geometry, and too little shared texture to
    be aligned within the bounds. The product must say so, not return a warp."""
    front = real_image("pairs/fusion_front.jpg")
    back = real_image("pairs/fusion_back.jpg")
    with pytest.raises(stitching.AlignmentError, match="overlap"):
        stitching.align(front, back)


def test_a_model_for_scaled_images_maps_their_points_as_the_original_does(carpark_model):
    (fw, fh), (dw, dh) = carpark_model.image_size("ff"), carpark_model.image_size("df")
    big = carpark_model.for_images((2 * fw, 2 * fh), (3 * dw, 3 * dh))
    assert big.image_size("ff") == (2 * fw, 2 * fh) and big.image_size("df") == (3 * dw, 3 * dh)
    assert big.valid["df"].shape == (3 * dh, 3 * dw)
    rng = np.random.default_rng(0)
    for name, k in (("ff", 2), ("df", 3)):
        w, h = carpark_model.image_size(name)
        pts = rng.uniform([0, 0], [w - 1, h - 1], (500, 2))
        small = carpark_model.map_points(name, pts)
        # Pixel centres stay centres: p -> (p + 0.5) k - 0.5 in the image, the canvas with FF.
        scaled = big.map_points(name, (pts + 0.5) * k - 0.5)
        on = np.isfinite(small).all(axis=1)
        np.testing.assert_allclose(scaled[on], (small[on] + 0.5) * 2 - 0.5, atol=1e-6)
    with pytest.raises(ValueError, match="aspect ratio"):
        carpark_model.for_images((2 * fw, fh), (dw, dh))


@pytest.mark.slow
def test_wide_images_are_aligned_at_the_working_width_and_the_model_scaled_up():
    """room_a at twice its rendered size: aligned as given, the warp does not hold (the
    stages' pixel parameters suit ~640 px wide images): its held-out error, about 7 px RMS,
    is over the 3 px limit (or, without that check, the residual over the 4 px one) and it
    fails.
    At the working width it aligns, and the scaled model is exactly the working-width model:
    twice its ground-truth error (0.5 px) in the big images' pixels. (room_rot90, which this
    test used before, is refused at the working width too since the held-out estimate covers
    the whole overlap: 5.5 px estimated where the truth is 1.7 px, from the robot's body
    beside its overlap, which its DF sees and where no match tests the warp.)"""
    import cv2

    from stitching import quality
    from stitching.scenes import RIGS, render_pair

    pair = render_pair(RIGS["room_a"], noise_sigma=2, seed=1)
    up = [cv2.resize(im, (1280, 960), interpolation=cv2.INTER_LINEAR) for im in (pair.ff, pair.df)]
    model = stitching.align(*up)
    assert model.image_size("ff") == model.image_size("df") == (1280, 960)
    with pytest.raises(stitching.AlignmentError, match="held-out error|residual"):
        stitching.align(*up, max_width=None)
    narrowed = [cv2.resize(im, (640, 480), interpolation=cv2.INTER_AREA) for im in up]
    working = stitching.align(*narrowed)
    np.testing.assert_allclose(model.canvas_size, 2 * np.array(working.canvas_size), atol=1)

    def rmse(errors):
        return float(np.sqrt(np.nanmean(errors**2)))

    working_err = rmse(quality.alignment_errors(working, pair.truth_ff, pair.truth_df))
    truth = [(p + 0.5) * 2 - 0.5 for p in (pair.truth_ff, pair.truth_df)]
    big_err = rmse(quality.alignment_errors(model, *truth))
    assert big_err / 2 == pytest.approx(working_err, rel=1e-6) and working_err < 2.0
    frame = stitching.Stitcher(model).stitch(*up)
    assert frame.shape == (model.canvas_size[1], model.canvas_size[0], 3)


def test_the_demo_rig_letterboxed_in_16_9_cameras_aligns():
    """The demo's views as 1280x720 cameras would hand them on (a 4:3 picture between black
    bars), at the 640x360 working size: aligned, within 1.5 px of the truth. (A few wrong
    matches among its thousands of correspondences had put the held-out RMS over its limit.)"""
    import cv2

    from stitching.scenes import RIGS, render_pair

    pair = render_pair(RIGS["pano_level"])

    def boxed(image):
        camera = np.zeros((720, 1280, 3), np.uint8)
        camera[:, 160:1120] = cv2.resize(image, (960, 720), interpolation=cv2.INTER_LINEAR)
        return cv2.resize(camera, (640, 360), interpolation=cv2.INTER_AREA)

    model = stitching.align(boxed(pair.ff), boxed(pair.df))
    truth = [(p + 0.5) * 0.75 - 0.5 + [80.0, 0.0] for p in (pair.truth_ff, pair.truth_df)]
    errors = quality.alignment_errors(model, *truth)
    assert np.sqrt(np.nanmean(errors**2)) <= 1.5
    assert model.stats["holdout_px"]["rms"] <= 3.0


def test_more_pairs_must_come_from_the_same_cameras(carpark):
    ff, df = carpark
    with pytest.raises(stitching.AlignmentError, match="pair 2 has other image sizes"):
        stitching.align(ff, df, more_pairs=[(ff[:-8], df)])


@pytest.mark.slow
def test_more_pairs_join_one_fit_of_the_rigid_rig():
    """Two frames of room_a along a drive: their correspondences join one fit (more of
    them than either frame gives), and the model aligns the first frame within the bound."""
    from stitching import quality
    from stitching.scenes import RIGS, Pose, Renderer, render_pair

    rig = RIGS["room_a"]
    renderer = Renderer(rig)
    first = render_pair(rig, Pose(), noise_sigma=1.0, renderer=renderer)
    second = render_pair(rig, Pose(x=0.4, heading=0.2), noise_sigma=1.0, seed=1, renderer=renderer)
    alone = stitching.align(first.ff, first.df)
    both = stitching.align(first.ff, first.df, more_pairs=[(second.ff, second.df)])
    assert both.stats["correspondences"] > 1.5 * alone.stats["correspondences"]
    errors = quality.alignment_errors(both, first.truth_ff, first.truth_df)
    assert np.sqrt(np.nanmean(errors**2)) < 1.5


def test_the_model_says_where_it_is_unsure(carpark_model, carpark):
    """stats["holdout_px"]: RMS and p90 of the held-out error, and its map over FF (one
    median per 32 px cell that holds correspondences), which the --report PNG tints on FF."""
    from stitching.commands import alignment_report

    holdout = carpark_model.stats["holdout_px"]
    assert 0 < holdout["rms"] <= 3.0 and holdout["p90"] > 0 and holdout["n"] > 100
    rows = holdout["map"]["rows"]
    w, h = carpark_model.image_size("ff")
    assert len(rows) == -(-h // 32) and {len(r) for r in rows} == {-(-w // 32)}
    cells = {(r, c) for r, row in enumerate(rows) for c, e in enumerate(row) if e is not None}
    assert 10 < len(cells) < len(rows) * len(rows[0])
    ff = carpark[0]
    report = alignment_report(carpark_model, *carpark)
    panel = report[3 * 24 + 8 :][: ff.shape[0], : ff.shape[1]]  # under three text lines
    for r in range(len(rows)):
        for c in range(len(rows[0])):
            block = (slice(32 * r + 8, 32 * r + 24), slice(32 * c + 8, 32 * c + 24))
            # The median pixel: a match line drawn over a block changes only a few.
            tinted = np.median(np.abs(panel[block].astype(int) - ff[block]).max(axis=-1)) > 0
            assert tinted == ((r, c) in cells)


@pytest.mark.parametrize(
    ("rig", "seed"), [("room_a", 1), ("room_wide_rot270", 1), ("room_wide_rot270", 3)]
)
def test_the_estimate_covers_the_overlap_the_model_shows(rig, seed, monkeypatch):
    """The robot's body at the fisheye's rim is valid image but not FF's scene: the model
    drops it from DF, and the error estimate must not count it either (no correspondence can
    be there). Measured on the renderer's truth: the estimate's overlap is at most 2x the
    part of FF that DF truly sees (it was 2.4-2.6x with the body counted), and no smaller.
    The views go through bench align's camera responses (its seeds 1 and 3 align under both
    OpenCV lines); the held-out limit is lifted: the overlap is measured, whatever the error."""
    from bench.align import through_cameras
    from stitching.scenes import RIGS, render_pair

    # stitching.align is also the name of the function the package exports: the module.
    monkeypatch.setattr(sys.modules["stitching.align"], "MAX_HOLDOUT", float("inf"))
    pair = through_cameras(render_pair(RIGS[rig]), seed)
    model = stitching.Aligner().align(pair.ff, pair.df)
    truth = len(pair.truth_ff) / (pair.ff.shape[0] * pair.ff.shape[1])
    assert 0.95 * truth < model.stats["holdout_px"]["overlap_share"] < 2.0 * truth
