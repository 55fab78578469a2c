"""Multi-band blending and gain compensation: no visible step across the seam, exact outside."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import stitching
from stitching.blend import FIXED_STEPS, MultiBandBlender
from stitching.exposure import GainCompensator

from .test_stitcher import noisy, outside, render, synthetic_model, texture


def grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)


@pytest.mark.parametrize("bands", [1, 3, 4])
def test_blend_is_exact_beyond_its_radius_and_smooth_across_the_seam(bands):
    blender = MultiBandBlender(bands)
    h, w = 8 * blender.radius, 64
    a = np.full((h, w, 3), 200, np.uint8)
    b = np.full((h, w, 3), 100, np.uint8)
    seam = h // 2 + (np.arange(w) // 8) % 3  # a slightly wavy seam
    mask = np.arange(h)[:, None] < seam[None, :]
    out = blender.blend(a, b, mask)
    r = blender.radius
    np.testing.assert_array_equal(out[: h // 2 - r], a[: h // 2 - r])
    np.testing.assert_array_equal(out[h // 2 + 3 + r :], b[h // 2 + 3 + r :])
    col = out[:, w // 2, 0].astype(int)
    assert (np.diff(col) <= 0).all()  # monotone from a down to b
    # The 100-level step is spread: at most a fifth of it between neighbouring rows.
    assert np.abs(np.diff(col)).max() <= 100 / (5 if bands > 1 else 1.5)


@pytest.mark.parametrize("bands", [1, 3])
def test_fixed_point_correction_matches_float(bands):
    rng = np.random.default_rng(1)
    a = cv2.GaussianBlur(rng.integers(0, 256, (96, 160, 3), dtype=np.uint8), (0, 0), 2)
    b = cv2.GaussianBlur(rng.integers(0, 256, (96, 160, 3), dtype=np.uint8), (0, 0), 2)
    mask = np.arange(96)[:, None] < (40 + np.arange(160) // 10)[None, :]
    blender = MultiBandBlender(bands)
    exact = blender.correction(cv2.subtract(a, b, dtype=cv2.CV_32F), mask)
    fixed = cv2.subtract(a, b, dtype=cv2.CV_16S) * np.int16(FIXED_STEPS)
    got = blender.correction(fixed, mask)
    assert got.dtype == np.int16
    assert np.abs(got / FIXED_STEPS - exact).max() < 0.1  # grey levels


def test_blend_reproduces_the_images_where_they_agree():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (96, 80, 3), dtype=np.uint8)
    mask = np.zeros((96, 80), bool)
    mask[:40] = True
    out = MultiBandBlender(4).blend(a, a.copy(), mask)
    np.testing.assert_array_equal(out, a)


def test_gain_is_estimated_robustly_and_smoothed():
    rng = np.random.default_rng(1)
    ff = rng.integers(40, 200, (2000, 3)).astype(np.uint8)
    df = np.clip(ff * 0.7, 0, 255).astype(np.uint8)
    df[:200] = 250  # a person seen by DF only: left out as outliers
    comp = GainCompensator(smoothing=0.1, max_step=0.02)
    g = comp.update(ff, df)
    assert g == pytest.approx(np.full(3, 1 / 0.7), rel=0.02)
    # The light changes at once: the gain follows in bounded steps, no jump.
    history = [comp.update(ff, ff.copy())[0] for _ in range(60)]
    steps = np.abs(np.diff(np.log([g[0], *history])))
    assert steps.max() <= 0.02 + 1e-9
    assert history[-1] == pytest.approx(1.0, abs=0.02)


def seam_steps(frame: np.ndarray, st: stitching.Stitcher, scene_grey: np.ndarray):
    """Per overlap column, the output's vertical grey step at the seam, and the scene's own
    largest vertical step near there (what any correct rendering must show)."""
    g = grey(frame)
    seam = st.seam  # first DF row per canvas column (upright layout)
    ox0, oy0, ox1, oy1 = st.plan.overlap
    steps, natural = [], []
    for x in range(ox0 + 8, ox1 - 8, 3):
        y = int(seam[x])
        if not oy0 + 4 < y < oy1 - 4:
            continue
        steps.append(np.abs(np.diff(g[y - 3 : y + 3, x])).max())
        natural.append(np.abs(np.diff(scene_grey[y - 3 : y + 3, x])).max())
    return np.array(steps), np.array(natural)


def test_exposure_difference_leaves_no_visible_step_across_the_seam():
    model = synthetic_model()
    w, h = model.canvas_size
    scene = texture((h, w), seed=3, smooth=12)  # smooth: any step would stand out
    ff = render(model, scene, "ff")
    df_true = render(model, scene, "df")
    rng = np.random.default_rng(2)
    df = noisy(df_true, rng, sigma=0.5, gain=0.7)  # 30 % darker DF camera
    ff = noisy(ff, rng, sigma=0.5)

    st = stitching.Stitcher(model)
    frame = st.stitch(ff, df)
    assert st.compensator.gains[0] == pytest.approx(1 / 0.7, rel=0.03)
    steps, natural = seam_steps(frame, st, grey(scene))
    assert len(steps) > 40
    # A 30 % step on this scene would be ~35 grey levels; what is left is the scene's own.
    assert np.percentile(steps - natural, 95) <= 4
    # Outside the band: exactly FF above the seam and the gain-compensated DF below.
    keep = outside(st.band, frame.shape[:2])
    expected = np.where(st.seam_mask[..., None], st.warped("ff", ff), st.warped("df", df))
    np.testing.assert_array_equal(frame[keep], expected[keep])

    # The same without blending and gain: the step is there (the measurement can fail).
    hard = np.where(st.seam_mask[..., None], model.warp("ff", ff), model.warp("df", df))
    raw_steps, _ = seam_steps(hard, st, grey(scene))
    assert np.median(raw_steps) > 15

    # Blending alone (gain off) spreads the step over the band: bounded, but larger.
    st2 = stitching.Stitcher(model, exposure=False)
    blended = st2.stitch(ff, df)
    b_steps, b_nat = seam_steps(blended, st2, grey(scene))
    assert np.percentile(b_steps - b_nat, 95) <= 8
