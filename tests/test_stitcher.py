"""The per-frame compositor: API, errors, layouts, exactness outside the band, temporal seam.

Most tests use a small synthetic model (no feature matching): FF is a pure translation on the
canvas, DF a smooth barrel warp below it, overlapping FF's bottom band; both images are
sampled from one texture on the canvas, so they agree in the overlap like a perfect alignment.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

import stitching
from stitching.mesh import MeshWarp
from stitching.model import AlignmentModel
from stitching.plan import RemapTile, region
from stitching.quality import seam_jitter
from stitching.seam import SeamPath
from stitching.tiling import REMAP_MAX_ROWS, cover

SIZE = (320, 240)


def synthetic_model(size=SIZE, overlap: int = 64, transpose: bool = False, flip: bool = False):
    """FF above (translation), DF below (barrel warp, circular valid area), ``overlap`` rows
    shared; ``transpose``/``flip`` give the same rig side by side / upside down."""
    w, h = size
    c = np.array([w / 2, h / 2])

    def df_map(p):
        q = (p - c) / w
        q = q * (1 + 0.12 * (q**2).sum(axis=1, keepdims=True))
        return q * w * 1.1 + [c[0] + 12, h - overlap + c[1] * 1.1]

    meshes = {
        "ff": MeshWarp.from_function(size, 8.0, lambda p: p + [12.0, 0.0]),
        "df": MeshWarp.from_function(size, 8.0, df_map),
    }
    yy, xx = np.mgrid[0:h, 0:w]
    valid = {
        "ff": np.ones((h, w), bool),
        "df": (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < (0.6 * w) ** 2,
    }
    pts = np.concatenate([m.vertices.reshape(-1, 2) for m in meshes.values()])
    lo = np.floor(pts.min(axis=0))
    hi = np.ceil(pts.max(axis=0))
    warps = {}
    for n, m in meshes.items():
        v = m.vertices - lo
        if transpose:
            v = v[..., ::-1]
        warps[n] = MeshWarp(m.image_size, m.step, v)
    cw, ch = (hi - lo + 1).astype(int)
    if transpose:
        cw, ch = ch, cw
    if flip:
        for n, m in warps.items():
            v = m.vertices.copy()
            axis = 0 if transpose else 1
            v[..., axis] = (cw if transpose else ch) - 1 - v[..., axis]
            warps[n] = MeshWarp(m.image_size, m.step, v)
    return AlignmentModel((int(cw), int(ch)), warps, valid)


def texture(shape, seed: int = 0, smooth: float = 2.0) -> np.ndarray:
    """A colourful, multi-scale random texture (H, W, 3) uint8."""
    rng = np.random.default_rng(seed)
    h, w = shape
    out = np.zeros((h, w, 3), np.float32)
    for sigma, amp in ((24, 60), (8, 30), (smooth, 18)):
        n = rng.normal(0, 1, (h, w, 3)).astype(np.float32)
        n = cv2.GaussianBlur(n, (0, 0), sigma)
        out += n / (n.std() + 1e-6) * amp
    return np.clip(out + 128, 0, 255).astype(np.uint8)


def render(model: AlignmentModel, scene: np.ndarray, name: str) -> np.ndarray:
    """The camera image ``name`` of a scene given on the model's canvas."""
    mesh = model.warps[name]
    w, h = mesh.image_size
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    canvas = mesh.map_points(pts).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(
        scene, canvas[..., 0], canvas[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )


def noisy(image: np.ndarray, rng: np.random.Generator, sigma: float = 2.0, gain: float = 1.0):
    out = image.astype(np.float32) * gain + rng.normal(0, sigma, image.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def model():
    return synthetic_model()


@pytest.fixture(scope="module")
def scene(model):
    w, h = model.canvas_size
    return texture((h, w))


@pytest.fixture(scope="module")
def pair(model, scene):
    return render(model, scene, "ff"), render(model, scene, "df")


def hard_composite(st: stitching.Stitcher, ff, df) -> np.ndarray:
    """What the frame must be outside the band: FF where the seam mask says, else DF."""
    wf = st.warped("ff", ff)
    wd = st.warped("df", df)
    return np.where(st.seam_mask[..., None], wf, wd)


def outside(band, shape) -> np.ndarray:
    x0, y0, x1, y1 = band
    keep = np.ones(shape, bool)
    keep[y0:y1, x0:x1] = False
    return keep


def test_stitch_returns_a_canvas_frame_and_a_seam_mask(model, pair):
    st = stitching.Stitcher(model)
    frame = st.stitch(*pair)
    w, h = model.canvas_size
    assert frame.shape == (h, w, 3) and frame.dtype == np.uint8
    mask = st.seam_mask
    assert mask.shape == (h, w) and mask.dtype == bool
    ffm = model.warp("ff", np.full(pair[0].shape, 255, np.uint8))[..., 0] > 0
    dfm = model.warp("df", np.full(pair[1].shape, 255, np.uint8))[..., 0] > 0
    # FF where only FF shows, DF where only DF shows, a seam somewhere in the overlap.
    assert mask[ffm & ~dfm].mean() > 0.99
    assert not mask[dfm & ~ffm].any()
    both = ffm & dfm
    assert 0.05 < mask[both].mean() < 0.95
    # FF above the seam, DF below: in every column of the overlap the mask is one run.
    cols = np.nonzero(both.any(axis=0))[0]
    for x in cols[:: max(1, len(cols) // 20)]:
        col = mask[both[:, x], x]
        assert (np.diff(col.astype(int)) <= 0).all()


def test_outside_the_band_the_frame_is_the_warped_images(model, pair):
    st = stitching.Stitcher(model, exposure=False)
    frame = st.stitch(*pair)
    keep = outside(st.band, frame.shape[:2])
    assert keep.mean() > 0.6  # the band is a small part of the frame
    expected = np.where(
        st.seam_mask[..., None], model.warp("ff", pair[0]), model.warp("df", pair[1])
    )
    np.testing.assert_array_equal(frame[keep], expected[keep])
    # Inside the band the blend stays close to both images (they agree in the overlap).
    x0, y0, x1, y1 = st.band
    assert np.abs(frame[y0:y1, x0:x1].astype(int) - expected[y0:y1, x0:x1]).mean() < 4


@pytest.mark.parametrize("transpose,flip", [(True, False), (False, True), (True, True)])
def test_other_layouts_match_the_upright_one(transpose, flip, scene):
    upright = synthetic_model()
    other = synthetic_model(transpose=transpose, flip=flip)
    ff, df = render(upright, scene, "ff"), render(upright, scene, "df")
    a = stitching.Stitcher(upright, exposure=False).stitch(ff, df)
    st = stitching.Stitcher(other, exposure=False)
    b = st.stitch(ff, df)
    if flip:
        b = b[:, ::-1] if transpose else b[::-1]
    if transpose:
        b = np.swapaxes(b, 0, 1)
    assert b.shape == a.shape
    # Same result up to the rasterisation of the (transposed) mesh triangles' edges.
    assert np.mean(np.abs(a.astype(int) - b) > 8) < 0.01
    keep = outside(st.band, st.seam_mask.shape)
    expected = hard_composite(st, ff, df)
    np.testing.assert_array_equal(st.stitch(ff, df)[keep], expected[keep])


def test_a_frame_of_the_wrong_size_is_refused(model, pair):
    st = stitching.Stitcher(model)
    ff, df = pair
    small = cv2.resize(ff, (ff.shape[1] // 2, ff.shape[0] // 2))
    with pytest.raises(stitching.FrameSizeError, match=r"FF frame is 160x120 .* made for 320x240"):
        st.stitch(small, df)
    with pytest.raises(stitching.FrameSizeError, match="DF frame is 240x320"):
        st.stitch(ff, np.ascontiguousarray(np.swapaxes(df, 0, 1)))
    with pytest.raises(stitching.FrameSizeError, match="BGR"):
        st.stitch(ff, df[..., 0])
    with pytest.raises(stitching.FrameSizeError, match="dtype"):
        st.stitch(ff.astype(np.float32), df)
    assert issubclass(stitching.FrameSizeError, ValueError)


def test_out_parameter_and_fresh_arrays(model, pair):
    st = stitching.Stitcher(model)
    a = st.stitch(*pair)
    b = st.stitch(*pair)
    assert a is not b and not np.shares_memory(a, b)
    out = np.zeros_like(a)
    assert st.stitch(*pair, out=out) is out
    np.testing.assert_array_equal(out, b)
    # Without a copy: the stitcher's own frame, read-only, the same memory every call.
    own = st.stitch(*pair, copy=False)
    np.testing.assert_array_equal(own, b)
    assert not own.flags.writeable and np.shares_memory(own, st.stitch(*pair, copy=False))
    with pytest.raises(ValueError):
        own[0, 0] = 0
    assert not np.shares_memory(st.stitch(*pair), own)


class MiddleSeam:
    """A seam finder that puts the seam through the middle row of the working grid."""

    def __init__(self, allowed: np.ndarray):
        self.rows, self.cols = allowed.shape

    def find(self, ff: np.ndarray, df: np.ndarray) -> SeamPath:
        middle = np.full(self.cols, self.rows // 2)
        return SeamPath(middle, middle, 0.0)

    def reset(self) -> None:
        pass


class HardCut:
    """A blender that leaves the hard composite as it is."""

    radius = 1
    grid = 1

    def correction(self, d: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return np.zeros_like(d)


class HalfDF:
    """An exposure compensator that halves DF and records what it was fed."""

    def __init__(self):
        self.fed = []

    def update(self, ff_samples: np.ndarray, df_samples: np.ndarray) -> None:
        self.fed.append((ff_samples, df_samples))

    def apply(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        return cv2.convertScaleAbs(image, dst=out, alpha=0.5)

    def reset(self) -> None:
        self.fed.clear()


def test_every_stage_is_replaceable(model, pair):
    """Seam finder (a factory of the working grid), blender and exposure compensator are
    passed in through their interfaces, and the frame is what they say."""
    ff, df = pair
    dark = (df // 3).astype(np.uint8)
    compensator = HalfDF()
    st = stitching.Stitcher(
        model, seam_finder=MiddleSeam, blender=HardCut(), compensator=compensator
    )
    frame = st.stitch(ff, dark)
    grid = st.plan.seam
    cell_h = grid.cell[1]
    row = grid.box[1] + (grid.shape[0] // 2) * cell_h + -(-cell_h // 2)
    assert set(np.unique(st.seam)) == {row}
    # No blend: the hard composite everywhere, DF halved by the compensator.
    np.testing.assert_array_equal(frame, hard_composite(st, ff, dark))
    half = cv2.convertScaleAbs(dark, alpha=0.5)
    np.testing.assert_array_equal(st.warped("df", dark), model.warp("df", half))
    # It was fed FF's samples, then DF's (three times darker), at the same overlap points.
    ((ff_samples, df_samples),) = compensator.fed
    assert ff_samples.shape == df_samples.shape and ff_samples.shape[1] == 3
    assert ff_samples.mean() > 2.5 * df_samples.mean()
    st.reset()
    assert compensator.fed == []


def test_the_plan_is_frozen(model):
    plan = stitching.Stitcher(model).plan
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.overlap = None
    for array in (plan.ff_mask, plan.df_tiles[0].map1, plan.seam.allowed, plan.ff.map1):
        with pytest.raises(ValueError, match="read-only"):
            array[0, 0] = 0


def test_ff_translation_is_copied_not_remapped(model):
    st = stitching.Stitcher(model)
    assert st.plan.ff.offset == (0, 0)
    assert stitching.Stitcher(synthetic_model(transpose=True)).plan.ff.offset is None


def test_temporal_term_keeps_the_seam_on_a_static_noisy_scene(model, scene):
    ff0, df0 = render(model, scene, "ff"), render(model, scene, "df")

    def jitter(temporal: bool) -> float:
        rng = np.random.default_rng(7)
        st = stitching.Stitcher(model, temporal=temporal)
        masks = []
        for _ in range(12):
            st.stitch(noisy(ff0, rng), noisy(df0, rng))
            masks.append(st.seam_mask)
        return seam_jitter(masks[1:])

    still, free = jitter(True), jitter(False)
    assert still <= 0.25
    assert free > 4 * still + 0.5


def test_seam_avoids_a_strong_difference(model, scene):
    """An object seen by FF only (a ghost) inside the overlap: the seam goes around it."""
    ff, df = render(model, scene, "ff"), render(model, scene, "df")
    st = stitching.Stitcher(model, temporal=False, exposure=False)
    st.stitch(ff, df)
    (ox0, oy0, ox1, oy1) = st.plan.overlap
    cx = (ox0 + ox1) // 2
    y_seam = int(st.seam[cx])
    ghost = ff.copy()
    sx, sy = st.plan.ff.offset
    fx0, fy0 = st.plan.ff.rect[:2]
    # A 40x12 block of high-contrast stripes on FF, centred on the seam's current place.
    x0, y0 = cx - 20 - fx0 + sx, y_seam - 6 - fy0 + sy
    stripes = np.where((np.arange(40) // 3) % 2, 255, 0).astype(np.uint8)
    ghost[y0 : y0 + 12, x0 : x0 + 40] = stripes[None, :, None]
    st.stitch(ghost, df)
    mask = st.seam_mask
    # The block's pixels all come from one side (DF: the seam passed above it, or FF).
    block = mask[y_seam - 6 : y_seam + 6, cx - 16 : cx + 16]
    assert block.mean() < 0.1 or block.mean() > 0.9


@pytest.mark.slow
def test_a_model_scaled_to_the_video_size_stitches_what_a_resize_would_show(carpark_model, carpark):
    """``scaled_to`` moves every canvas point p to (p + 0.5) * ratio - 0.5; stitching on the
    scaled canvas matches the full-size stitch resized (INTER_AREA), away from the seam band
    where the two seams may differ."""
    ff, df = carpark
    w, h = carpark_model.canvas_size
    size = (int(w * 0.55) & ~1, int(h * 0.55) & ~1)
    small = carpark_model.scaled_to(size)
    assert small.canvas_size == size
    ratio = np.array(size) / np.array([w, h])
    pts = np.array([[10.0, 20.0], [300.0, 200.0], [600.0, 400.0]])
    for name in ("ff", "df"):
        big_pts = carpark_model.map_points(name, pts)
        ok = np.isfinite(big_pts).all(axis=1)
        got = small.map_points(name, pts)[ok]
        assert got == pytest.approx((big_pts[ok] + 0.5) * ratio - 0.5, abs=1e-6)
    full = stitching.Stitcher(carpark_model, exposure=False)
    scaled = stitching.Stitcher(small, exposure=False)
    a = cv2.resize(full.stitch(ff, df), size, interpolation=cv2.INTER_AREA)
    b = scaled.stitch(ff, df)
    shown = small.coverage_mask("ff") | small.coverage_mask("df")
    keep = shown & outside(scaled.band, b.shape[:2])
    keep = cv2.erode(keep.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # edges resample
    diff = np.abs(a.astype(int) - b.astype(int))[keep]
    assert keep.sum() > 0.3 * keep.size
    assert np.median(diff) <= 2 and np.percentile(diff, 99) <= 25
    with pytest.raises(ValueError, match="positive"):
        carpark_model.scaled_to((0, 10))


def test_an_affine_ff_is_warped_by_warp_affine_and_matches_its_table(carpark_model, carpark):
    """FF scaled to the video (or in a transposed layout) is an affine map: warpAffine
    samples it as the remap tables do up to their 1/32 px steps (a grey level or two, more
    only beside a sharp step of the image), and the frame outside the band is still exactly
    the stitcher's warped images. A bent FF mesh is not affine."""
    ff, df = carpark
    w, h = carpark_model.canvas_size
    small = carpark_model.scaled_to((int(w * 0.7) & ~1, int(h * 0.7) & ~1))
    st = stitching.Stitcher(small)
    assert st.plan.ff.offset is None and st.plan.ff.affine is not None
    frame = st.stitch(ff, df)
    keep = outside(st.band, frame.shape[:2])
    np.testing.assert_array_equal(frame[keep], hard_composite(st, ff, df)[keep])
    reference = small.warp("ff", ff).astype(int)
    diff = np.abs(st.warped("ff", ff).astype(int) - reference)
    # Each sampler rounds positions to 1/32 px, so the two may sample 1/16 px apart: at most
    # 1/16 of the largest step to a neighbour (rounded up to a grey level), plus one grey
    # level of rounding.
    step = np.zeros_like(reference)
    for axis in (0, 1):
        jump = np.abs(np.diff(reference, axis=axis))
        pad = [(0, 0)] * 3
        for side in ((1, 0), (0, 1)):
            pad[axis] = side
            step = np.maximum(step, np.pad(jump, pad))
    assert np.mean(diff <= 1) > 0.995 and (diff <= 1 + np.ceil(step / 16)).all()

    bent = small.warps["ff"].vertices.copy()
    bent[..., 1] += 3.0 * np.sin(bent[..., 0] / 40.0)
    model = stitching.AlignmentModel(
        small.canvas_size,
        {
            "ff": MeshWarp(small.warps["ff"].image_size, small.warps["ff"].step, bent),
            "df": small.warps["df"],
        },
        small.valid,
    )
    assert stitching.Stitcher(model).plan.ff.affine is None


def test_cover_takes_every_true_pixel_in_few_rectangles():
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:300, 0:400]
    ring = ((yy - 150) ** 2 + (xx - 200) ** 2 < 140**2) & ~((yy < 120) & (abs(xx - 200) < 90))
    for mask in (ring, rng.random((97, 61)) < 0.02, np.zeros((10, 10), bool)):
        rects = cover(mask, overhead_px=3000)
        covered = np.zeros_like(mask)
        for x0, y0, x1, y1 in rects:
            assert 0 <= y0 < y1 <= mask.shape[0] and 0 <= x0 < x1 <= mask.shape[1]
            assert y1 - y0 <= REMAP_MAX_ROWS
            covered[y0:y1, x0:x1] = True
        assert not (mask & ~covered).any()
    rects = cover(ring, overhead_px=3000)
    area = sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in rects)
    assert len(rects) < 40 and area < 0.9 * ring.shape[0] * ring.shape[1]


@pytest.fixture(scope="module")
def rig_pair():
    """A demo rig's views and their model: the DF shows only part of its canvas ROI."""
    from stitching.scenes import RIGS, render_pair

    pair = render_pair(RIGS["room_a"], noise_sigma=2, seed=1)
    return pair.ff, pair.df, stitching.align(pair.ff, pair.df)


@pytest.mark.slow
def test_frames_do_not_depend_on_what_the_output_array_held():
    """A frame composed into a new array or a caller's ``out`` (here full of noise) equals the
    stitcher's own frame (``copy=False``), frame after frame (room_odd35: much of its canvas
    is empty): every pixel is written before it is read or returned."""
    from stitching.scenes import RIGS, moving_obstacle_sequence, render_pair

    rig = RIGS["room_odd35"]
    pair = render_pair(rig, noise_sigma=2, seed=1)
    model = stitching.align(pair.ff, pair.df)
    own, fresh, into = (stitching.Stitcher(model) for _ in range(3))
    rng = np.random.default_rng(0)
    w, h = model.canvas_size
    for k, (ff, df) in enumerate(
        moving_obstacle_sequence(rig, n_frames=20, noise_sigma=2.0, seed=0)
    ):
        noise = rng.integers(0, 256, (h, w, 3), np.uint8)
        expected = own.stitch(ff, df, copy=False)
        np.testing.assert_array_equal(fresh.stitch(ff, df), expected, err_msg=f"frame {k}")
        np.testing.assert_array_equal(into.stitch(ff, df, out=noise), expected)
    with pytest.raises(ValueError, match="C-contiguous"):
        into.stitch(ff, df, out=noise[:, ::2])


@pytest.mark.slow
@pytest.mark.parametrize("scale", [1.0, 0.6])
def test_tiled_df_remap_gives_the_same_frames_as_one_remap(rig_pair, scale):
    ff, df, model = rig_pair
    w, h = model.canvas_size
    if scale != 1:
        model = model.scaled_to((int(w * scale) & ~1, int(h * scale) & ~1))
    tiled = stitching.Stitcher(model)
    whole = stitching.Stitcher(model)
    rect, m1, m2 = whole.plan.df_table
    whole.plan = dataclasses.replace(whole.plan, df_tiles=(RemapTile(m1, m2, region(rect)),))
    x0, y0, x1, y1 = rect
    remapped = sum(t.map1.shape[0] * t.map1.shape[1] for t in tiled.plan.df_tiles)
    assert len(tiled.plan.df_tiles) > 1 and remapped < 0.95 * (x1 - x0) * (y1 - y0)
    for k in range(3):
        a, b = tiled.stitch(ff, df), whole.stitch(ff, df)
        np.testing.assert_array_equal(a, b, err_msg=f"frame {k}")
