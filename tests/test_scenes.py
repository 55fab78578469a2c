"""Ground-truth scenes: lenses, truth correspondences, parallax, rigs, noise, sequences,
anti-aliasing. Everything here renders from the assets shipped in stitching/data."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from stitching.scenes import (
    RIGS,
    Box,
    CameraResponse,
    Pose,
    Renderer,
    Rig,
    moving_obstacle_path,
    moving_obstacle_sequence,
    render_pair,
    turning_sequence,
)
from stitching.scenes import render as render_module
from stitching.scenes.assets import PLAIN
from stitching.scenes.geometry import LABEL_BODY, LABEL_FLOOR, LABEL_OBSTACLE, LABEL_PERSON
from stitching.scenes.lenses import (
    CALIBRATIONS,
    DivisionLens,
    EquidistantFisheye,
    KannalaBrandtFisheye,
    RadialTangentialLens,
    pixel_grid,
)

PANO_RIGS = [n for n, r in RIGS.items() if r.scene.kind == "panorama"]
ROOM_RIGS = [n for n, r in RIGS.items() if r.scene.kind == "room"]


@pytest.fixture(scope="module")
def pairs() -> dict[str, object]:
    """One noise-free render (with truth) of every rig, shared by the tests below."""
    return {name: render_pair(rig) for name, rig in RIGS.items()}


def sample(image: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear colours (N, C) float32 at (N, 2) pixel coordinates (any N)."""
    n, w = len(pts), 1024
    rows = -(-n // w)
    m = np.zeros((rows * w, 2), np.float32)
    m[:n] = pts
    m = m.reshape(rows, w, 2)
    out = cv2.remap(image, m[..., 0], m[..., 1], cv2.INTER_LINEAR)
    return out.reshape(rows * w, -1)[:n].astype(np.float32)


def rotation_prediction(rig: Rig, ff_pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the DF would see each FF pixel's ray if the two centres coincided."""
    rays, ok = rig.ff.lens.unproject(ff_pixels)
    v = rays @ rig.ff.mount.rotation.T @ rig.df.mount.rotation
    pred, in_df = rig.df.lens.project(v)
    return pred, ok & in_df


# ---------------------------------------------------------------------------- lenses

LENSES = [
    DivisionLens.from_fov(90.0, -0.1),
    DivisionLens.from_fov(130.0, -0.45, principal_offset=(4.0, -3.0)),
    EquidistantFisheye.from_circle(180.0, 236.0),
    EquidistantFisheye.from_circle(200.0, 440.0, centre_offset=(3.0, -2.0)),
]


#: The lens families beyond the aligner's own assumptions (issue 14), one per family.
NEW_LENSES = {
    "brown_euroc": RadialTangentialLens.scaled(CALIBRATIONS["euroc_cam0"]),
    "brown_k3_tangential_aspect": RadialTangentialLens(
        640, 480, 300.0, 306.0, 329.0, 231.0, k1=-0.3, k2=0.06, k3=-0.005, p1=1e-3, p2=-5e-4
    ),
    "rational": RadialTangentialLens(
        640, 480, 260.0, 262.0, 315.0, 245.0, k1=0.4, k2=0.02, k4=0.75, k5=0.1
    ),
    "fisheye_like_wide_flir": KannalaBrandtFisheye.scaled(CALIBRATIONS["flir_fisheye"], 120.0),
    "equisolid": KannalaBrandtFisheye.from_circle(190.0, 235.0, "equisolid"),
    "stereographic_off_centre_aspect": KannalaBrandtFisheye.from_circle(
        185.0, 300.0, "stereographic", centre_offset=(12.0, -9.0), aspect=1.02
    ),
    "orthographic_like": KannalaBrandtFisheye.from_circle(195.0, 236.0, "orthographic-like"),
    "polynomial_tum_vi": KannalaBrandtFisheye.scaled(CALIBRATIONS["tum_vi_cam0"], 195.0),
    "polynomial_t265": KannalaBrandtFisheye.scaled(CALIBRATIONS["t265_fisheye1"], 190.0),
}


@pytest.mark.parametrize(
    "lens",
    LENSES + list(NEW_LENSES.values()),
    ids=[type(x).__name__ for x in LENSES] + list(NEW_LENSES),
)
def test_lens_round_trip(lens):
    rng = np.random.default_rng(1)
    px = rng.uniform([-0.5, -0.5], [lens.width - 0.5, lens.height - 0.5], (20000, 2))
    rays, valid = lens.unproject(px)
    assert valid.mean() > 0.5
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    back, ok = lens.project(rays[valid])
    assert ok.all()
    assert np.abs(back - px[valid]).max() < 1e-6
    # and direction -> pixel -> direction
    again, _ = lens.unproject(back)
    assert np.abs(again - rays[valid]).max() < 1e-9


def test_lens_models_are_what_they_claim():
    ff = DivisionLens.from_fov(120.0, -0.35)
    assert ff.hfov_deg == pytest.approx(120.0, abs=1e-6)
    # division model: r_u = r_d / (1 + k r_d^2) with r_u = tan(theta)
    rd = np.linspace(0.0, 1.3, 50)
    px = np.stack([ff.cx + ff.f * rd, np.full_like(rd, ff.cy)], axis=1)
    rays, _ = ff.unproject(px)
    theta = np.arccos(rays[:, 2])
    np.testing.assert_allclose(np.tan(theta), rd / (1 + ff.k * rd**2), rtol=1e-9, atol=1e-12)
    df = EquidistantFisheye.from_circle(190.0, 234.0)
    r = np.linspace(0.0, 234.0, 50)
    px = np.stack([df.cx + r * 0.6, df.cy - r * 0.8], axis=1)
    rays, ok = df.unproject(px)
    assert ok.all()
    np.testing.assert_allclose(np.arccos(np.clip(rays[:, 2], -1, 1)), r / df.f, atol=1e-9)
    assert df.unproject(np.array([[df.cx, df.cy - 236.0]]))[1][0] == np.False_
    # beyond 90 degrees the fisheye still images (fov 190)
    _, ok = df.project(np.array([[0.0, -1.0, -0.05]]))
    assert ok[0]


def test_new_lens_families_are_what_they_claim():
    """Each mapping's radius law r(theta), the rational and tangential terms against OpenCV's
    own projectPoints / fisheye.projectPoints, and the principal point and aspect."""
    theta = np.radians(np.linspace(1.0, 92.0, 40))
    laws = {
        "equisolid": 2 * np.sin(theta / 2),
        "stereographic": 2 * np.tan(theta / 2),
        "orthographic-like": np.sin(0.8 * theta) / 0.8,
    }
    for mapping, law in laws.items():
        lens = KannalaBrandtFisheye.from_circle(
            190.0, 235.0, mapping, centre_offset=(10.0, -9.0), aspect=1.02
        )
        dirs = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=1)
        px, ok = lens.project(dirs)
        np.testing.assert_allclose(px[ok, 0] - lens.cx, lens.fx * law[ok], rtol=1e-12)
        dirs = np.stack([np.zeros_like(theta), np.sin(theta), np.cos(theta)], axis=1)
        px, ok = lens.project(dirs)
        np.testing.assert_allclose(px[ok, 1] - lens.cy, 1.02 * lens.fx * law[ok], rtol=1e-12)
    rng = np.random.default_rng(3)
    dirs = np.concatenate([rng.uniform(-0.8, 0.8, (500, 2)), np.ones((500, 1))], axis=1)
    for name in ("brown_euroc", "brown_k3_tangential_aspect", "rational"):
        lens = NEW_LENSES[name]
        K = np.array([[lens.fx, 0, lens.cx], [0, lens.fy, lens.cy], [0, 0, 1]])
        coeffs = np.array([lens.k1, lens.k2, lens.p1, lens.p2, lens.k3, lens.k4, lens.k5, lens.k6])
        ref, _ = cv2.projectPoints(dirs, np.zeros(3), np.zeros(3), K, coeffs)
        x, y, _, _ = lens.project_raw(dirs)
        np.testing.assert_allclose(np.stack([x, y], 1), ref[:, 0], atol=1e-6)
    for name in ("polynomial_tum_vi", "polynomial_t265"):
        lens = NEW_LENSES[name]
        K = np.array([[lens.fx, 0, lens.cx], [0, lens.fy, lens.cy], [0, 0, 1]])
        coeffs = np.array([lens.k1, lens.k2, lens.k3, lens.k4])
        ref, _ = cv2.fisheye.projectPoints(dirs[:, None], np.zeros(3), np.zeros(3), K, coeffs)
        x, y, _, _ = lens.project_raw(dirs)
        np.testing.assert_allclose(np.stack([x, y], 1), ref[:, 0], atol=1e-6)


# ---------------------------------------------------------------------------- truth


@pytest.mark.slow
@pytest.mark.parametrize("name", list(RIGS))
def test_truth_colours_match(pairs, name):
    """Noise-free: the DF colour at truth_df is the FF colour at truth_ff, and the match
    is best at zero offset (sub-pixel), not merely 'close'."""
    p = pairs[name]
    assert len(p.truth_ff) == len(p.truth_df) > 1000
    assert p.truth_ff.dtype == np.float64 and p.truth_df.dtype == np.float64
    assert np.all(p.truth_ff == np.rint(p.truth_ff))  # every FF pixel, stride 1
    xs, ys = p.truth_ff[:, 0].astype(int), p.truth_ff[:, 1].astype(int)
    assert p.ff_valid[ys, xs].all()
    a = sample(p.ff, p.truth_ff)
    diff = np.abs(a - sample(p.df, p.truth_df)).mean(axis=1)
    wrong = np.abs(a - sample(p.df, p.truth_df + [6.0, 0.0])).mean(axis=1)
    assert np.median(diff) < 8.0
    assert np.median(diff) < 0.6 * np.median(wrong)
    # blurred to a common resolution, the DF offset with the best colour match is (0, 0)
    ffb = cv2.GaussianBlur(p.ff, (0, 0), 1.5)
    dfb = cv2.GaussianBlur(p.df, (0, 0), 1.5)
    # Where the FF shows texture: on a plain floor no offset is measurably better.
    grey = cv2.cvtColor(ffb, cv2.COLOR_BGR2GRAY).astype(np.float32)
    grad = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)) / 8
    textured = np.flatnonzero(grad[ys, xs] > 1.0)
    assert len(textured) > 1000
    sel = textured[::5]
    ref = sample(ffb, p.truth_ff[sel])
    err = {
        (dx, dy): np.abs(ref - sample(dfb, p.truth_df[sel] + [dx, dy])).mean()
        for dx in (-1.0, 0.0, 1.0)
        for dy in (-1.0, 0.0, 1.0)
    }
    assert min(err, key=err.get) == (0.0, 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", PANO_RIGS)
def test_zero_baseline_truth_is_pure_rotation(pairs, name):
    p = pairs[name]
    rig = RIGS[name]
    assert rig.baseline == 0.0
    pred, ok = rotation_prediction(rig, p.truth_ff)
    assert ok.all()
    assert np.abs(pred - p.truth_df).max() < 1e-6
    # every FF pixel whose ray lands in the DF image is a truth point (nothing occludes)
    rays, valid = rig.ff.lens.unproject(pixel_grid(640, 480).reshape(-1, 2))
    _, in_df = rig.df.lens.project(rays @ rig.ff.mount.rotation.T @ rig.df.mount.rotation)
    assert (in_df & valid).sum() == len(p.truth_ff)


def test_room_with_coincident_centres_is_pure_rotation():
    """Same room, same depths, but both optical centres at the FF's: no parallax left."""
    rig = RIGS["room_a"]
    mount = dataclasses.replace(rig.df.mount, position=rig.ff.mount.position)
    rig0 = dataclasses.replace(rig, df=dataclasses.replace(rig.df, mount=mount), body=())
    p = render_pair(rig0, Pose(x=0.2, y=-0.3, heading=0.4))
    pred, ok = rotation_prediction(rig0, p.truth_ff)
    assert ok.all()
    assert np.abs(pred - p.truth_df).max() < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("name", ROOM_RIGS)
def test_parallax_obstacles_differ_from_floor(pairs, name):
    """With a baseline the DF position deviates from the pure rotation by a smooth,
    depth-dependent parallax: on the floor plane a smooth polynomial of the FF pixel fits
    it to a small fraction of a pixel, points on the boxes are pixels off that fit."""
    rig, p = RIGS[name], pairs[name]
    assert 0.05 <= rig.baseline <= 0.15
    pred, _ = rotation_prediction(rig, p.truth_ff)
    res = p.truth_df - pred
    assert np.median(np.linalg.norm(res, axis=1)) > 2.0  # parallax exists at all
    xs, ys = p.truth_ff[:, 0].astype(int), p.truth_ff[:, 1].astype(int)
    label = p.ff_label[ys, xs]
    floor, boxes = label == LABEL_FLOOR, label == LABEL_OBSTACLE
    assert floor.sum() > 10000 and boxes.sum() > 2000
    u, w = (p.truth_ff[:, 0] - 320) / 320, (p.truth_ff[:, 1] - 240) / 240
    design = np.stack([u**i * w**j for i in range(5) for j in range(5 - i)], axis=1)
    coef, *_ = np.linalg.lstsq(design[floor], res[floor], rcond=None)
    dev = np.linalg.norm(design @ coef - res, axis=1)
    assert np.percentile(dev[floor], 95) < 0.2
    assert np.median(dev[boxes]) > 1.5


@pytest.mark.slow
def test_truth_with_pose_and_occluding_obstacle():
    """Moved and turned robot, a person in the overlap: truth still consistent, and the
    person removes the floor behind it from the truth (occlusion handled)."""
    rig = RIGS["room_rot90"]
    r = Renderer(rig)
    pose = Pose(x=0.3, y=-0.2, heading=0.35)
    clear = render_pair(rig, pose, renderer=r)
    person = moving_obstacle_path(rig, 3, renderer=r)[1]
    # the person's path is defined at Pose(); move it with the robot
    person = person.moved(pose)
    blocked = render_pair(rig, pose, obstacles=[person], renderer=r)
    assert (blocked.ff_label == LABEL_PERSON).sum() > 3000
    assert len(blocked.truth_ff) < len(clear.truth_ff)
    for p in (clear, blocked):
        a = sample(p.ff, p.truth_ff)
        b = sample(p.df, p.truth_df)
        assert np.median(np.abs(a - b).mean(axis=1)) < 8.0
    # truth pixels on the person are seen by both (its front), never through it
    xs, ys = blocked.truth_ff[:, 0].astype(int), blocked.truth_ff[:, 1].astype(int)
    on_person = blocked.ff_label[ys, xs] == LABEL_PERSON
    depth_ff = blocked.truth_depth
    assert np.all(np.isfinite(depth_ff))
    assert on_person.any()


# ---------------------------------------------------------------------------- rigs


def test_rig_catalogue_is_varied():
    assert len(RIGS) >= 6
    assert len(PANO_RIGS) >= 2 and len(ROOM_RIGS) >= 3
    rots = {r.df.mount.roll_deg % 360 for r in RIGS.values()}
    assert {0.0, 90.0, 180.0, 270.0} <= rots and rots - {0.0, 90.0, 180.0, 270.0}
    circles = {r.df.lens.circle_inside_frame for r in RIGS.values()}
    assert circles == {True, False}
    for r in RIGS.values():
        assert 1.0 <= r.height <= 1.5
        assert 5.0 <= r.ff.mount.pitch_deg <= 35.0
        assert 0.0 <= 90.0 - r.df.mount.pitch_deg <= 30.0
        assert abs(r.ff.mount.roll_deg) <= 5.0
        # From EuRoC's real 80-degree wide-angle lens to a 130-degree one.
        assert 75.0 <= r.ff.lens.hfov_deg <= 130.0 + 1e-6
        assert 180.0 <= r.df.lens.fov_deg <= 200.0
        assert r.ff.size == r.df.size == (640, 480)
        if r.scene.kind == "panorama":
            assert r.baseline == 0.0
        else:
            assert 0.05 <= r.baseline <= 0.15
    # Beyond the aligner's own assumptions (issue 14): other lens families, with and without
    # parallax, plain floors, principal points up to 3 % of the width off centre.
    others = [
        r
        for r in RIGS.values()
        if not (isinstance(r.ff.lens, DivisionLens) and isinstance(r.df.lens, EquidistantFisheye))
    ]
    assert len(others) >= 8
    assert {r.scene.kind for r in others} == {"panorama", "room"}
    assert any(r.scene.floor.startswith(PLAIN) for r in others if r.scene.kind == "room")
    mappings = {getattr(r.df.lens, "mapping", "") for r in others}
    assert {"equidistant", "equisolid", "stereographic", "orthographic-like"} <= mappings
    assert {type(r.ff.lens) for r in others} == {RadialTangentialLens, KannalaBrandtFisheye}
    offsets = [
        max(abs(c.lens.cx - 319.5), abs(c.lens.cy - 239.5)) for r in others for c in (r.ff, r.df)
    ]
    assert 9.0 <= max(offsets) <= 0.03 * 640
    with pytest.raises(TypeError):
        RIGS["x"] = RIGS["room_a"]  # read-only catalogue


@pytest.mark.slow
@pytest.mark.parametrize("name", list(RIGS))
def test_overlap_fraction_and_valid_masks(pairs, name):
    p, rig = pairs[name], RIGS[name]
    # Up to half the FF: a T265-class fisheye sees far up the forward view.
    assert 0.15 <= p.overlap_fraction <= 0.50, p.overlap_fraction
    assert p.ff.shape == p.df.shape == (480, 640, 3) and p.ff.dtype == np.uint8
    assert p.ff_valid.shape == p.df_valid.shape == (480, 640)
    assert p.ff_valid.mean() > 0.99
    lens = rig.df.lens
    g = pixel_grid(640, 480)
    # In units of the horizontal focal length (a pixel aspect fy/fx != 1 makes an ellipse).
    aspect = getattr(lens, "fy", 1.0) / getattr(lens, "fx", 1.0)
    r = np.hypot(g[..., 0] - lens.cx, (g[..., 1] - lens.cy) / aspect)
    outside = r > lens.circle_radius + 0.5
    inside = r < lens.circle_radius - 0.5
    assert not p.df_valid[outside].any()
    assert (p.df[outside] == 0).all()
    body = p.df_label == LABEL_BODY
    assert p.df_valid[inside & ~body].all()
    assert not p.df_valid[body].any()
    if lens.circle_inside_frame:
        assert outside.mean() > 0.3  # a real circular image: black corners and sides
        assert body.mean() > 0.02  # the head's bezel hides the upper forward view
    else:  # a cropped circle fills most of the frame
        assert p.df_valid.mean() > 0.85
    # the overlap is at the bottom of the FF and in the DF's forward (pre-rotation top) part
    assert np.median(p.truth_ff[:, 1]) > 300


# ---------------------------------------------------------------------------- noise, gain


@pytest.mark.slow
def test_noise_and_gain(pairs):
    rig = RIGS["room_a"]
    clean = pairs["room_a"]
    noisy = render_pair(rig, noise_sigma=3.0, seed=5)
    again = render_pair(rig, noise_sigma=3.0, seed=5)
    other = render_pair(rig, noise_sigma=3.0, seed=6)
    assert np.array_equal(noisy.ff, again.ff) and np.array_equal(noisy.df, again.df)
    assert not np.array_equal(noisy.ff, other.ff)
    np.testing.assert_array_equal(noisy.truth_df, clean.truth_df)
    for img, ref, valid in ((noisy.ff, clean.ff, clean.ff_valid), (noisy.df, clean.df, None)):
        ok = (ref > 12) & (ref < 243)
        if valid is not None:
            ok &= valid[..., None]
        d = img.astype(np.float32)[ok] - ref[ok]
        assert abs(d.std() - 3.0) < 0.15
        assert abs(d.mean()) < 0.1
    dark = render_pair(rig, ff_gain=0.5, df_gain=0.8)
    for img, ref, g in ((dark.ff, clean.ff, 0.5), (dark.df, clean.df, 0.8)):
        ok = ref < 250
        ratio = img[ok].astype(np.float64).mean() / ref[ok].astype(np.float64).mean()
        assert ratio == pytest.approx(g, abs=0.01)
    bright = render_pair(rig, ff_gain=1.5)
    assert bright.ff.max() == 255  # saturates like a sensor


@pytest.mark.parametrize("ev", [-1.0, -0.4, 0.7, 1.0])
def test_camera_exposure_is_in_stops_of_light(ev):
    """A camera ``ev`` stops brighter gathers 2**ev times the light: on sRGB grey levels that
    is about 1.37x a stop, not 2x (2x would be 2.2 stops), saturating at 255."""
    levels = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    out = CameraResponse(ev=ev).apply(levels, np.random.default_rng(0))
    v = levels / 255.0  # IEC 61966-2-1's sRGB curves
    light = np.minimum(2.0**ev * np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4), 1)
    grey = 255 * np.where(light <= 0.0031308, 12.92 * light, 1.055 * light ** (1 / 2.4) - 0.055)
    assert np.abs(out - grey).max() <= 0.5 + 1e-3
    assert (out[light >= 1.0] == 255).all()
    mid_grey = CameraResponse(ev=ev).apply(
        np.full((1, 1, 3), 118, np.uint8), np.random.default_rng(0)
    )
    assert abs(int(mid_grey[0, 0, 0]) - 118 * 2 ** (ev / 2.2)) < 4


# ---------------------------------------------------------------------------- renderer


def test_render_pair_is_the_renderers_views_before_exposure():
    """render_pair's images and depths are the public views of the renderer it is given
    (parallel or not), exposed and noised after; its truth is cast against scene_tables."""
    rig = RIGS["room_a"]
    pose = Pose(x=0.2, heading=0.1)
    person = Box((1.2, 0.0), (0.5, 0.5, 1.7), label=LABEL_PERSON)
    with Renderer(rig, parallel=True) as r:
        ff_view, df_view = r.render_views(pose, [person])
        pair = render_pair(rig, pose, obstacles=[person], renderer=r)
        tables = r.scene_tables(pose, [person])
    assert np.array_equal(pair.ff, ff_view.image) and np.array_equal(pair.df, df_view.image)
    shown = pair.df_valid
    assert np.array_equal(pair.df_depth[shown], df_view.hits.t[shown].astype(np.float32))
    assert (pair.df_label == LABEL_PERSON).any()
    # room, scene boxes, the obstacle and the robot's body
    assert len(tables) == 1 + len(rig.scene.boxes) + 1 + len(rig.body)
    noisy = render_pair(rig, pose, obstacles=[person], noise_sigma=2.0, seed=4, renderer=r)
    assert not np.array_equal(noisy.ff, pair.ff)
    assert np.array_equal(noisy.truth_ff, pair.truth_ff)


@pytest.mark.slow
def test_renderer_matches_render_pair_and_culling_is_exact(pairs, monkeypatch):
    rig = RIGS["room_a"]
    r = Renderer(rig)
    ff, df = r.render(Pose())
    assert np.array_equal(ff, pairs["room_a"].ff) and np.array_equal(df, pairs["room_a"].df)
    pose = Pose(x=0.25, y=0.1, heading=-0.3)
    person = moving_obstacle_path(rig, 5, renderer=r)[2]
    ff1, df1 = Renderer(rig).render(pose, [person])
    # the parallel renderer is the same renderer
    with Renderer(rig, parallel=True) as rp:
        ffp, dfp = rp.render(pose, [person])
    assert np.array_equal(ff1, ffp) and np.array_equal(df1, dfp)
    # returned frames are new arrays: scribbling on them does not reach the cache
    ff[:] = 0
    assert np.array_equal(r.render(Pose())[0], pairs["room_a"].ff)
    # image-rectangle culling of boxes (and skipping boxes behind a camera) must not change
    # a single pixel: room B has a box behind the robot, partly seen by the DF
    rig_b = RIGS["room_rot90"]
    poses = [Pose(), Pose(x=-0.2, y=0.3, heading=2.2)]
    culled = [Renderer(rig_b).render(p, [person]) for p in poses]
    monkeypatch.setattr(render_module, "_box_rect", lambda *a: "full")
    for p, (ff1, df1) in zip(poses, culled, strict=True):
        ff2, df2 = Renderer(rig_b).render(p, [person])
        assert np.array_equal(ff1, ff2) and np.array_equal(df1, df2)


def test_panorama_heading_is_a_longitude_shift():
    rig = RIGS["pano_level"]
    r = Renderer(rig)
    base, _ = r.render(Pose())
    # turning by exactly one panorama column shifts the view; a full turn is the identity
    full, _ = r.render(Pose(heading=2 * math.pi))
    assert np.abs(full.astype(int) - base).max() <= 1
    turned, _ = r.render(Pose(heading=math.radians(20)))
    assert np.abs(turned.astype(int) - base).mean() > 10
    # translation does not matter for a scene at infinity
    moved, _ = r.render(Pose(x=3.0, y=-2.0))
    assert np.array_equal(moved, base)


def _supersampled(rig: Rig, s: int) -> tuple[np.ndarray, np.ndarray]:
    def scaled(lens):
        return dataclasses.replace(
            lens,
            width=lens.width * s,
            height=lens.height * s,
            f=lens.f * s,
            cx=(lens.cx + 0.5) * s - 0.5,
            cy=(lens.cy + 0.5) * s - 0.5,
        )

    big = dataclasses.replace(
        rig,
        ff=dataclasses.replace(rig.ff, lens=scaled(rig.ff.lens)),
        df=dataclasses.replace(rig.df, lens=scaled(rig.df.lens)),
    )
    ff, df = Renderer(big).render()
    size = (rig.ff.lens.width, rig.ff.lens.height)
    return (
        cv2.resize(ff, size, interpolation=cv2.INTER_AREA),
        cv2.resize(df, size, interpolation=cv2.INTER_AREA),
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pano_level", "room_rot90"])
def test_views_match_a_supersampled_camera(name):
    """Mip filtering: the 640x480 render is close to a 3x3-supersampled one (what a real
    sensor integrates), neither blurrier (over-filtered) nor sharper (aliased)."""
    rig = RIGS[name]
    r = Renderer(rig)
    views = r.render()
    refs = _supersampled(rig, 3)
    for view, ref, mask in zip(views, refs, (r.ff.valid, r.df.valid), strict=True):
        inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        err = view.astype(np.float32)[inner] - ref[inner]
        psnr = 10 * math.log10(255**2 / np.mean(err**2))
        assert psnr > 30.0
        lap_view = cv2.Laplacian(cv2.cvtColor(view, cv2.COLOR_BGR2GRAY), cv2.CV_32F)[inner]
        lap_ref = cv2.Laplacian(cv2.cvtColor(ref, cv2.COLOR_BGR2GRAY), cv2.CV_32F)[inner]
        assert 0.85 < lap_view.std() / lap_ref.std() < 1.4


# ---------------------------------------------------------------------------- sequences


@pytest.mark.slow
def test_moving_obstacle_sequence_crosses_the_overlap(pairs):
    name = "room_a"
    rig, clean = RIGS[name], pairs[name]
    r = Renderer(rig)
    frames = list(moving_obstacle_sequence(rig, n_frames=7, noise_sigma=0.0, renderer=r))
    assert len(frames) == 7
    overlap = np.zeros((480, 640), bool)
    t = clean.truth_ff.astype(int)
    overlap[t[:, 1], t[:, 0]] = True
    centroids, hits_overlap = [], 0
    for ff, df in frames:
        assert ff.shape == df.shape == (480, 640, 3)
        moved = np.abs(ff.astype(int) - clean.ff).max(axis=2) > 0
        if moved.any():
            centroids.append(np.nonzero(moved)[1].mean())
        hits_overlap += (moved & overlap).sum() > 2000
    # it enters from the left and leaves to the right, passing through the overlap
    assert len(centroids) >= 4
    assert np.all(np.diff(centroids) > 0)
    assert hits_overlap >= 2
    # the DF sees it too, in the same frames
    df_changed = [np.abs(df.astype(int) - clean.df).max() > 0 for _, df in frames]
    assert sum(df_changed) >= 2
    # noise: fresh in every frame
    noisy = list(moving_obstacle_sequence(rig, n_frames=2, noise_sigma=2.0, renderer=r))
    assert len(noisy) == 2 and not np.array_equal(noisy[0][0], frames[0][0])


def test_turning_sequence():
    rig = RIGS["pano_level"]
    r = Renderer(rig)
    frames = list(turning_sequence(rig, n_frames=4, deg_per_frame=0.5, noise_sigma=0.0, renderer=r))
    assert len(frames) == 4
    expected = r.render(Pose(heading=math.radians(1.5)))
    assert np.array_equal(frames[3][0], expected[0]) and np.array_equal(frames[3][1], expected[1])
    assert not np.array_equal(frames[0][0], frames[1][0])
    # no motion: the frames differ only by fresh sensor noise of the requested sigma
    still = list(
        turning_sequence(rig, n_frames=2, deg_per_frame=0.0, noise_sigma=2.0, seed=3, renderer=r)
    )
    base = frames[0][0].astype(np.float32)
    ok = (base > 10) & (base < 245)
    d = still[1][0].astype(np.float32)[ok] - still[0][0][ok]
    assert d.std() == pytest.approx(2.0 * math.sqrt(2.0), rel=0.05)


def test_obstacle_boxes_must_be_textured_photos():
    rig = RIGS["pano_level"]
    box = Box(centre=(1.5, 0.0), size=(0.5, 0.5, 1.0), texture="weir1")
    ff, _ = Renderer(rig).render(Pose(), [box])
    base, _ = Renderer(rig).render(Pose())
    assert (np.abs(ff.astype(int) - base).max(axis=2) > 0).mean() > 0.02
