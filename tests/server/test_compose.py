"""Composition in the worker (output size, one camera alone, preview, banner) and pairing."""

from __future__ import annotations

import time

import numpy as np

from server.camera_uri import CameraSpec
from server.compose import banner, preview, to_size
from server.pairing import Pairer
from server.sources import CameraFeed, CameraState
from stitching.images import fit_size


def test_fit_size_shrinks_only_and_keeps_even_sides():
    assert fit_size((762, 902), (1280, 1280)) == (762, 902)
    assert fit_size((967, 511), (1280, 1280)) == (966, 510)  # crops the odd pixel
    assert fit_size((2000, 1000), (1000, 1000)) == (1000, 500)
    w, h = fit_size((969, 513), (640, 640))
    assert w <= 640 and h <= 640 and w % 2 == 0 and h % 2 == 0


def test_one_camera_alone_in_its_place(carpark_model, carpark):
    ff, df = carpark
    w, h = carpark_model.canvas_size
    for name, image in (("ff", ff), ("df", df)):
        alone = carpark_model.warp(name, image)  # what the worker shows in one-camera mode
        assert alone.shape == (h, w, 3)
        t = carpark_model.tables(name)
        x0, y0, x1, y1 = t.roi
        inside = np.zeros((h, w), bool)
        inside[y0:y1, x0:x1] = t.mask
        assert not alone[~inside].any()  # nothing outside that camera's place
        assert alone[inside].mean() > 20  # and its picture inside


def test_one_camera_alone_lands_where_the_model_maps_its_pixels(carpark_model):
    """The one-camera frame is the model's warp: an image that writes its own coordinates
    (x and y, 4 px a grey level) reads them back at the canvas points map_points gives."""
    for name in ("ff", "df"):
        w, h = carpark_model.image_size(name)
        y, x = np.mgrid[0:h, 0:w]
        image = np.dstack([x // 4, y // 4, np.zeros_like(x)]).astype(np.uint8)
        alone = carpark_model.warp(name, image)
        rng = np.random.default_rng(1)
        pts = rng.uniform([8, 8], [w - 9, h - 9], (400, 2))
        on = np.rint(carpark_model.map_points(name, pts))
        keep = np.isfinite(on).all(axis=1)
        cw, ch = carpark_model.canvas_size
        keep &= (on[:, 0] >= 0) & (on[:, 0] < cw) & (on[:, 1] >= 0) & (on[:, 1] < ch)
        assert keep.sum() > 300, name
        cx, cy = on[keep].astype(int).T
        read = alone[cy, cx, :2].astype(float) * 4 + 1.5
        err = np.abs(read - pts[keep])
        # The coding's own step is 4 px (up to 2 px off) and the canvas pixel is rounded: a
        # 6-canvas-pixel shift of the warp gives a median of 3 px and a p95 of 7.5.
        assert np.median(err) < 1.5 and np.percentile(err, 95) < 3.0, (name, err.max())


def test_preview_and_banner():
    ff = np.full((480, 640, 3), 200, np.uint8)
    frame = preview(ff, None, 320)
    assert frame.shape == (480, 320, 3)
    assert frame[:240].mean() == 200 and frame[240:].mean() == 0
    banner(frame, "DF camera reconnecting: connection refused - showing FF only")
    top = frame[:20].reshape(-1, 3).mean(axis=0)
    assert top[2] > top[0] + 40  # a red band (BGR) across the top
    assert to_size(ff, (640, 480)) is ff


def _feed(name: str) -> CameraFeed:
    return CameraFeed(name, CameraSpec("file", f"{name}.mp4"))


def test_pairing_takes_the_newest_and_names_what_is_missing():
    feeds = {"ff": _feed("ff"), "df": _feed("df")}
    pairer = Pairer(feeds, stale_after_s=0.5)
    pair = pairer.newest()
    assert pair.missing == ["ff", "df"] and pair.notice.startswith("No camera")
    image = np.zeros((4, 4, 3), np.uint8)
    now = time.time()
    feeds["ff"].push(image, now - 0.1)
    feeds["ff"].push(image, now - 0.05)
    feeds["df"].push(image, now - 0.2)
    pair = pairer.newest(now)
    assert pair.complete and pair.notice is None
    assert pair.key == (2, 1) and pair.captured == now - 0.2
    feeds["df"].set_state(CameraState.RECONNECTING, "connection refused")
    pair = pairer.newest(now)
    assert pair.present == ["ff"]
    assert pair.notice == "DF camera reconnecting: connection refused - showing FF only"
    feeds["df"].push(image, now - 2.0)  # live again, but its newest frame is stale
    pair = pairer.newest(now)
    assert pair.missing == ["df"] and "no frame for 2.0 s" in pair.notice
