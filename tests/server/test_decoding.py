"""A camera is decoded no larger than the stitching needs: real clips (MJPEG as webcams send
it, H.264), encoded here with PyAV, read by the service's own file source; the frames it hands
on are at the working size, and an MJPEG camera is decoded at a fraction of its size when
that is still at least the working size."""

from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from server.decoding import lowres_for, working_size
from server.settings import load_settings
from server.sources import FrameBus, PyAVSource, make_sources

from .conftest import write_frames
from .harness import wait_for


def _scene(size: tuple[int, int]) -> np.ndarray:
    """A smooth random picture (JPEG and H.264 keep it), the same at every size."""
    rng = np.random.default_rng(1)
    small = rng.integers(0, 256, (18, 32, 3), dtype=np.uint8)
    return cv2.resize(small, size, interpolation=cv2.INTER_CUBIC)


def write_clip(path: Path, codec: str, size: tuple[int, int], frames: int = 6) -> Path:
    image = _scene(size)
    options = {"preset": "ultrafast"} if codec == "libx264" else None
    moving = (np.roll(image, i, axis=1) for i in range(frames))
    return write_frames(path, moving, size, codec, options=options)


@pytest.fixture(scope="module")
def clips(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("clips")
    return {
        "mjpeg1080": write_clip(d / "mjpeg1080.mkv", "mjpeg", (1920, 1080)),
        "mjpeg720": write_clip(d / "mjpeg720.mkv", "mjpeg", (1280, 720)),
        "h264720": write_clip(d / "h264720.mp4", "libx264", (1280, 720)),
        # One frame, looping: every frame the camera hands on is that one.
        "still1080": write_clip(d / "still1080.mkv", "mjpeg", (1920, 1080), frames=1),
    }


def _first_frames(tmp_path, clip: Path, process_width: int, frames: int = 3):
    """The status of the file camera once it has handed on ``frames`` frames, and its
    newest frame."""
    settings = load_settings(state_dir=tmp_path, ff=f"file:{clip}", process_width=process_width)
    feeds, sources = make_sources(settings, FrameBus())
    feed = feeds["ff"]
    source = next(s for s in sources if isinstance(s, PyAVSource))
    source.start()
    try:
        wait_for(lambda: feed.status()["frames"] >= frames, 20, "the camera's frames")
    finally:
        source.stop()
        source.join(timeout=10)
    return feed.status(), feed.latest().image, feed.stages()


@pytest.mark.parametrize(
    ("clip", "lowres", "decoded", "library"),
    [
        ("mjpeg1080", 1, [960, 540], "libjpeg-turbo"),  # 1/4 would be 480x270, under 640
        ("mjpeg720", 1, [640, 360], "libjpeg-turbo"),  # 1/2 is the working size itself
        ("h264720", 0, [1280, 720], "ffmpeg"),  # H.264 has no reduced-size decoding
    ],
)
def test_a_camera_is_decoded_no_larger_than_the_working_size_needs(
    tmp_path, clips, clip, lowres, decoded, library
):
    status, image, stages = _first_frames(tmp_path, clips[clip], process_width=640)
    camera = [1920, 1080] if clip == "mjpeg1080" else [1280, 720]
    assert status["size"] == camera
    assert status["lowres"] == lowres
    assert status["decoder"] == library
    assert status["decoded_size"] == decoded
    assert status["frame_size"] == [640, 360]
    assert image.shape == (360, 640, 3) and image.dtype == np.uint8
    # A file decodes with FFmpeg's frame threads: its decode figure is the wait, at times ~0.
    assert stages["decode"]["ms_p50"] is not None
    # A frame decoded at the working size is not resampled: its figure may round to 0.
    resampled = stages["resample"]["ms_p50"]
    assert resampled is not None and (decoded == [640, 360] or resampled > 0)


def test_the_reduced_decode_shows_the_same_picture(tmp_path, clips):
    """1080p MJPEG decoded at half size and resampled once (swscale, in YUV) is the frame
    decoded whole and shrunk in BGR (as the worker used to), within a few grey levels."""
    _, image, _ = _first_frames(tmp_path, clips["still1080"], process_width=640, frames=1)
    with av.open(str(clips["still1080"])) as container:
        whole = next(container.decode(video=0)).to_ndarray(format="bgr24")
    expected = cv2.resize(whole, (640, 360), interpolation=cv2.INTER_AREA)
    diff = np.abs(image.astype(np.int16) - expected.astype(np.int16))
    assert float(np.mean(diff)) < 3.0 and float(np.percentile(diff, 99)) <= 10


def test_a_jpeg_libjpeg_turbo_refuses_is_decoded_by_ffmpeg(tmp_path, clips, monkeypatch):
    """libjpeg-turbo decodes every JPEG our encoders make, so its refusal is stood in for
    (``imdecode`` returning None, as it does for a frame it cannot read): FFmpeg's decoder
    takes the frame, at the same reduced size."""
    monkeypatch.setattr("server.decoding.cv2.imdecode", lambda *_: None)
    status, image, _ = _first_frames(tmp_path, clips["mjpeg1080"], process_width=640)
    assert status["decoder"] == "ffmpeg"
    assert status["lowres"] == 1 and status["decoded_size"] == [960, 540]
    assert image.shape == (360, 640, 3)


def test_without_a_working_width_the_camera_is_decoded_whole(tmp_path, clips):
    status, image, _ = _first_frames(tmp_path, clips["mjpeg1080"], process_width=0)
    assert status["lowres"] == 0 and status["decoded_size"] == [1920, 1080]
    assert image.shape == (1080, 1920, 3)


def test_working_size_and_lowres_choice():
    assert working_size((1920, 1080), 640) == (640, 360)
    assert working_size((640, 480), 640) == (640, 480)
    assert working_size((3840, 2160), 0) == (1920, 1080)  # within the shared memory's slot
    assert lowres_for("mjpeg", (1920, 1080), (640, 360)) == 1
    assert lowres_for("mjpeg", (3840, 2160), (640, 360)) == 2
    assert lowres_for("mjpeg", (5120, 2880), (640, 360)) == 3  # FFmpeg's deepest
    assert lowres_for("mjpeg", (640, 480), (640, 480)) == 0
    assert lowres_for("h264", (1920, 1080), (640, 360)) == 0
