"""Fixtures of the live-service tests: still-image video files of real image pairs, a saved
model of the carpark pair, JPEG frames for the RTSP servers."""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from ..shared_data import real_image


def write_frames(
    path: Path,
    frames,
    size: tuple[int, int],
    codec: str = "libx264",
    fps: int = 30,
    options: dict[str, str] | None = None,
) -> Path:
    """``frames`` (BGR arrays of ``size``) as a video file in ``codec``: H.264 in 4:2:0, or
    MJPEG in 4:2:2 as webcams send it."""
    pix_fmt = {"mjpeg": "yuvj422p", "libx264": "yuv420p"}[codec]
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=fps)
        stream.width, stream.height = size
        stream.pix_fmt = pix_fmt
        stream.time_base = Fraction(1, fps)
        stream.options = dict(options or {})
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="bgr24")
            frame.pts = i
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def write_video(
    path: Path,
    image: np.ndarray,
    frames: int = 30,
    fps: int = 30,
    edit: Callable[[int, np.ndarray], None] | None = None,
) -> Path:
    """``image`` repeated ``frames`` times as an H.264 MP4 (a little noise, so frames differ);
    ``edit(i, frame)`` may draw into frame ``i`` first."""
    rng = np.random.default_rng(0)

    def noisy():
        for i in range(frames):
            frame = np.clip(image.astype(np.int16) + rng.integers(-2, 3, image.shape), 0, 255)
            frame = frame.astype(np.uint8)
            if edit is not None:
                edit(i, frame)
            yield frame

    size = (image.shape[1], image.shape[0])
    options = {"preset": "ultrafast", "crf": "18"}
    return write_frames(path, noisy(), size, fps=fps, options=options)


@pytest.fixture(scope="session")
def media_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("media")


@pytest.fixture(scope="session")
def carpark_videos(carpark, media_dir) -> dict[str, Path]:
    """The carpark pair (640x480) as two one-second looping clips."""
    ff, df = carpark
    return {
        "ff": write_video(media_dir / "carpark_ff.mp4", ff),
        "df": write_video(media_dir / "carpark_df.mp4", df),
    }


@pytest.fixture(scope="session")
def unrelated_video(media_dir) -> Path:
    """A texture that shares nothing with the carpark: alignment with it must fail."""
    image = real_image("textures/boat1.jpg", width=640)
    image = cv2.resize(image, (640, 480), interpolation=cv2.INTER_AREA)
    return write_video(media_dir / "unrelated.mp4", image)


@pytest.fixture(scope="session")
def carpark_model_file(carpark_model, media_dir) -> Path:
    path = media_dir / "carpark_model.npz"
    carpark_model.save(path)
    return path


@pytest.fixture(scope="session")
def carpark_jpegs(carpark, media_dir) -> dict[str, Path]:
    paths = {}
    for name, image in zip(("ff", "df"), carpark, strict=True):
        paths[name] = media_dir / f"carpark_{name}.jpg"
        cv2.imwrite(str(paths[name]), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return paths
