"""A camera's video stream decoded no larger than the stitching needs: the frames leave the
reader thread as BGR at the working size (``process_width`` wide), the size the model is
aligned and the frames stitched at, so that no pixel beyond it is converted, copied through
shared memory or resampled again.

- MJPEG (what webcams send at 1080p) is decoded at 1/2, 1/4 or 1/8 of its size (a scaled
  IDCT drops the high frequencies) whenever that is still at least the working size, by
  libjpeg-turbo (OpenCV's ``imdecode``), straight to BGR: at 1080p it takes under half the
  time of FFmpeg's MJPEG decoder at the same ``lowres``. A frame libjpeg-turbo refuses goes
  to FFmpeg's decoder (with that ``lowres``);
- other codecs decode at their size with FFmpeg's decoder threads;
- then one pass resamples to the working size (swscale converts to BGR in the same pass;
  OpenCV resamples the MJPEG frames, already BGR).

The time of each stage (decoding, resampling) is kept for ``/api/status``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .stats import Timings

#: Frames larger than this many pixels are shrunk (keeping their aspect) before they are
#: handed on, so that the stitching worker's shared memory has a fixed size.
MAX_INPUT_PIXELS = 1920 * 1080
#: The largest ``lowres`` FFmpeg's MJPEG decoder takes (1/8).
MJPEG_MAX_LOWRES = 3
#: swscale's filter when it shrinks: an average over the source pixels, as ``cv2.INTER_AREA``
#: (no aliasing at 1/3 and below, where bilinear reads only some of them).
INTERPOLATION = "AREA"
AV_CODEC_FLAG_LOW_DELAY = 1 << 19
#: ``imdecode`` flags by ``lowres``; a camera's JPEG carries no orientation to apply.
JPEG_FLAGS = {
    k: flag | cv2.IMREAD_IGNORE_ORIENTATION
    for k, flag in enumerate(
        (
            cv2.IMREAD_COLOR,
            cv2.IMREAD_REDUCED_COLOR_2,
            cv2.IMREAD_REDUCED_COLOR_4,
            cv2.IMREAD_REDUCED_COLOR_8,
        )
    )
}


@dataclass(frozen=True)
class JpegFrame:
    """One MJPEG packet decoded by libjpeg-turbo: BGR at 1/2**lowres, and its time (s)."""

    array: np.ndarray
    time: float | None

    @property
    def width(self) -> int:
        return self.array.shape[1]

    @property
    def height(self) -> int:
        return self.array.shape[0]


def working_size(size: tuple[int, int], width: int) -> tuple[int, int]:
    """(w, h) a camera's ``size`` frames are aligned and stitched at: ``width`` wide keeping
    the aspect (even height; ``width`` 0 keeps the size), at most :data:`MAX_INPUT_PIXELS`."""
    w, h = size
    if width and width != w:
        w, h = width, max(2, int(round(h * width / w / 2)) * 2)
    if w * h > MAX_INPUT_PIXELS:
        scale = math.sqrt(MAX_INPUT_PIXELS / (w * h))
        w, h = int(w * scale) & ~1, int(h * scale) & ~1
    return w, h


def lowres_for(codec: str, size: tuple[int, int], target: tuple[int, int]) -> int:
    """The largest ``lowres`` (0: full size, k: 1/2**k) at which ``codec`` decodes a frame of
    ``size`` still at least ``target`` in both sides; 0 for codecs without it."""
    if codec != "mjpeg":
        return 0
    (w, h), (tw, th) = size, target
    k = 0
    while k < MJPEG_MAX_LOWRES and -(-w >> (k + 1)) >= tw and -(-h >> (k + 1)) >= th:
        k += 1
    return k


class StreamDecoder:
    """One PyAV video stream's frames as BGR arrays at the working size.

    Set up before the stream's decoder opens (it opens on the first packet): ``lowres`` for
    MJPEG where the working size allows it; decoder threads: frame threads for files (their
    frames are decoded ahead of the clock), slice threads for live cameras (frame threads
    would hold back a frame per thread). With frame threads the decode figure is the reader
    thread's wait for a decoded frame, not the decoder's CPU time."""

    def __init__(
        self,
        stream: Any,
        process_width: int,
        live: bool,
        decode_ms: Timings | None = None,
        resample_ms: Timings | None = None,
    ) -> None:
        from av.video.reformatter import VideoReformatter

        self.stream = stream
        self.process_width = process_width
        ctx = stream.codec_context
        self.codec = ctx.name
        # The size the demuxer read from the stream's headers; else from its first frame.
        self.camera_size: tuple[int, int] | None = None
        self.size: tuple[int, int] = (0, 0)
        self.lowres = 0
        if ctx.width and ctx.height:
            self.camera_size = (ctx.width, ctx.height)
            self.size = working_size(self.camera_size, process_width)
            self.lowres = lowres_for(self.codec, self.camera_size, self.size)
        if self.lowres:
            ctx.options = {**ctx.options, "lowres": str(self.lowres)}
        ctx.thread_type = "SLICE" if live else "AUTO"
        if live:
            ctx.flags |= AV_CODEC_FLAG_LOW_DELAY
        self.decoded_size: tuple[int, int] | None = None
        #: Which library decoded the last frame: "libjpeg-turbo" or "ffmpeg".
        self.library: str | None = None
        self._reformatter = VideoReformatter()  # keeps its swscale context from frame to frame
        self.decode_ms = decode_ms or Timings()
        self.resample_ms = resample_ms or Timings()

    def frames(self, container: Any) -> Iterator[Any]:
        """The stream's decoded frames (PyAV frames, or :class:`JpegFrame` for MJPEG), each
        decode timed apart from waiting for its packet (for a live camera, most of the time
        between two frames)."""
        spent = 0.0
        for packet in container.demux(self.stream):
            t0 = time.perf_counter()
            frames = self._decoded(packet)
            spent += time.perf_counter() - t0
            if not frames:
                continue  # held back: frame threads' first packets, B-frames, the end's flush
            self.decode_ms.add(1e3 * spent / len(frames))
            spent = 0.0
            yield from frames

    def _decoded(self, packet: Any) -> list[Any]:
        """The frames of one packet: an MJPEG packet by libjpeg-turbo (by FFmpeg if it
        refuses it), any other by FFmpeg."""
        if self.codec == "mjpeg" and packet.size:
            array = cv2.imdecode(np.frombuffer(packet, np.uint8), JPEG_FLAGS[self.lowres])
            if array is not None:
                self.library = "libjpeg-turbo"
                seconds = None if packet.pts is None else float(packet.pts * packet.time_base)
                return [JpegFrame(array, seconds)]
        frames = packet.decode()
        if frames:
            self.library = "ffmpeg"
        return frames

    def image(self, frame: Any) -> np.ndarray:
        """``frame`` as BGR (H, W, 3) uint8 at the working size: one resampling pass."""
        t0 = time.perf_counter()
        if (frame.width, frame.height) != self.decoded_size:
            self._sized(frame.width, frame.height)
        w, h = self.size
        if isinstance(frame, JpegFrame):
            out = frame.array
            if out.shape[:2] != (h, w):
                # The scaled IDCT has already low-passed the frame: under 2x, bilinear is
                # closer to the whole frame area-shrunk than an area average (39-39.9 dB
                # against 35.7-39.3 on photos at 1080p -> 640x360) and ~5x faster.
                shrink = cv2.INTER_LINEAR if out.shape[1] < 2 * w else cv2.INTER_AREA
                out = cv2.resize(out, (w, h), interpolation=shrink)
        else:
            out = self._reformatter.reformat(
                frame, w, h, "bgr24", interpolation=INTERPOLATION
            ).to_ndarray()
        self.resample_ms.add(1e3 * (time.perf_counter() - t0))
        return out

    def _sized(self, w: int, h: int) -> None:
        """The first frame, or a stream whose frame size changed (an RTSP camera set to
        another resolution): the camera's size from the decoded one, and the working size."""
        expected = None
        if self.camera_size is not None:
            expected = tuple(-(-side >> self.lowres) for side in self.camera_size)
        if expected != (w, h):
            self.camera_size = (w << self.lowres, h << self.lowres)
            self.size = working_size(self.camera_size, self.process_width)
        self.decoded_size = (w, h)
