"""Each stitched frame encoded once per codec, for every viewer of that codec.

:class:`CodecStream` runs one encoder (aiortc's own, as a sender would make it, with the
settings' bitrate and preset) in a thread of its own and publishes each
:class:`EncodedFrame`: the codec's bitstream of the frame. :class:`ViewerTrack` is a viewer's
track: it hands its sender that bitstream as an ``av.Packet``, which aiortc's sender packs
into RTP as it is (as it does for a ``MediaPlayer(decode=False)``), with no encoder of its
own. A viewer starts on a keyframe (asked for by its first ``recv``), and one that falls
behind (its sender was not ready for the next frame) skips to the next keyframe by itself,
asking for one; the others never wait for it. New viewers and their PLI / FIR ask the encoder
for a keyframe, granted at most once per ``KEYFRAME_INTERVAL_S``.
"""

from __future__ import annotations

import asyncio
import fractions
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import av
from aiortc import MediaStreamTrack, RTCRtpCodecParameters, RTCRtpSender, rtcrtpsender
from aiortc.codecs import h264, vpx

from . import aiortc_shim
from .stats import Timings
from .worker import OutputFrame

log = logging.getLogger(__name__)

VIDEO_CLOCK = 90_000
TIME_BASE = fractions.Fraction(1, VIDEO_CLOCK)
#: Keyframes asked for (new viewers, PLI, FIR) come at most this often: about once a second,
#: and short enough that a viewer who asks just after another's keyframe still gets its own
#: within a second (the interval, a frame period and the encode).
KEYFRAME_INTERVAL_S = 0.8


@dataclass(frozen=True)
class EncodedFrame:
    """One frame encoded for one codec: its bitstream at ``pts`` (90 kHz units) and the
    stitched frame it came from."""

    seq: int
    data: bytes
    pts: int
    keyframe: bool
    frame: OutputFrame

    def packet(self) -> av.Packet:
        """A packet of its own for one sender (which sets nothing on it but reads it)."""
        return sender_packet(self.data, self.pts, TIME_BASE)


def sender_packet(data: bytes, pts: int, time_base: fractions.Fraction) -> av.Packet:
    """An ``av.Packet`` of ``data`` at ``pts`` (in ``time_base``) for one sender: each sender
    gets a packet of its own, though every viewer is sent the same encoded bytes."""
    packet = av.Packet(data)
    packet.pts = pts
    packet.time_base = time_base
    return packet


def _is_vp8_keyframe(data: bytes) -> bool:
    return bool(data) and not data[0] & 1  # the frame tag's P bit: 0 for a key frame


def _is_h264_keyframe(data: bytes) -> bool:
    # An IDR slice (NAL type 5) after any Annex B start code.
    return any(part and part[0] & 0x1F == 5 for part in data.split(b"\x00\x00\x01")[1:])


#: Per codec: the bitstream from aiortc's RTP payloads, and whether it is a keyframe.
BITSTREAMS: dict[str, tuple[Callable[[bytes], bytes], Callable[[bytes], bool]]] = {
    "video/vp8": (vpx.vp8_depayload, _is_vp8_keyframe),
    "video/h264": (h264.h264_depayload, _is_h264_keyframe),
}


def own_video_frame(frame: OutputFrame) -> av.VideoFrame:
    """A frame of its own for one codec's encoder, on the same pixels (no copy): aiortc's
    encoders write ``pict_type`` into the frame they encode (I to force a keyframe; the H.264
    one NONE otherwise), so two encoders sharing one ``av.VideoFrame`` in two threads could
    take each other's keyframe or lose their own."""
    try:
        return av.VideoFrame.from_numpy_buffer(frame.i420, format="yuv420p")
    except ValueError:  # a layout PyAV cannot wrap as it is (e.g. not contiguous): a copy
        return av.VideoFrame.from_ndarray(frame.i420, format="yuv420p")


class FrameClock:
    """Presentation times from the capture clock, not from when the encoder asked: the
    browser's jitter buffer then spaces the frames as the cameras took them. One per service,
    so that every codec stamps a frame alike."""

    def __init__(self) -> None:
        self._t0: float | None = None
        self._last = -1
        self._seq = -1

    def pts(self, frame: OutputFrame) -> int:
        if frame.seq != self._seq:
            when = frame.captured if frame.captured is not None else time.time()
            if self._t0 is None:
                self._t0 = when
            self._last = max(self._last + 1, int((when - self._t0) * VIDEO_CLOCK))
            self._seq = frame.seq
        return self._last


class CodecStream:
    """One codec's shared encoder, fed the newest frame of ``next_frame`` while anyone
    watches."""

    def __init__(
        self,
        codec: RTCRtpCodecParameters,
        next_frame: Callable[[int], Any],
        clock: FrameClock,
        on_frame: Callable[[OutputFrame], None] | None = None,
    ) -> None:
        self.codec = codec
        self.next_frame = next_frame
        self.clock = clock
        self.on_frame = on_frame
        self.latest: EncodedFrame | None = None
        self.tracks: set[ViewerTrack] = set()
        # The function a sender makes its encoder with (server.aiortc_shim configures it).
        self._encoder = rtcrtpsender.get_encoder(codec)
        self._depayload, self._is_keyframe = BITSTREAMS[codec.mimeType.lower()]
        self._executor = ThreadPoolExecutor(1, thread_name_prefix=f"encode-{codec.mimeType}")
        self._published = asyncio.Event()
        self._watched = asyncio.Event()
        self._keyframe_wanted = False
        self._last_keyframe = -KEYFRAME_INTERVAL_S
        self._seq = 0
        self._task: asyncio.Task | None = None
        self.encode_ms = Timings()  # per frame, for GET /api/status

    @property
    def name(self) -> str:
        return self.codec.mimeType.split("/", 1)[1].upper()

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    def request_keyframe(self) -> None:
        self._keyframe_wanted = True

    @property
    def viewers(self) -> int:
        return len(self.tracks)

    def subscribe(self, track: ViewerTrack) -> None:
        """A viewer's keyframe is asked for when its sender first wants a frame (its
        connection is up), not here: one granted while it still connects would be lost to
        it, and the one it then needs would wait for the once-a-second limit."""
        self.tracks.add(track)
        self._watched.set()

    def unsubscribe(self, track: ViewerTrack) -> None:
        self.tracks.discard(track)
        if not self.tracks:
            self._watched.clear()

    def _bitrate(self) -> int | None:
        """The lowest of the viewers' receiver estimates (None before any)."""
        estimates = [e for t in self.tracks if (e := t.estimated_bitrate()) is not None]
        return min(estimates) if estimates else None

    async def next(self, after_seq: int) -> EncodedFrame:
        """The newest encoded frame with ``seq > after_seq`` (waits for one)."""
        while self.latest is None or self.latest.seq <= after_seq:
            await self._published.wait()
        return self.latest

    def _encode(self, video: av.VideoFrame, force_keyframe: bool) -> bytes:
        t0 = time.perf_counter()
        payloads, _ = self._encoder.encode(video, force_keyframe)
        self.encode_ms.add((time.perf_counter() - t0) * 1000.0)
        return b"".join(self._depayload(p) for p in payloads)

    def _force_keyframe(self) -> bool:
        now = time.monotonic()
        if self._keyframe_wanted and now - self._last_keyframe >= KEYFRAME_INTERVAL_S:
            self._keyframe_wanted = False
            return True
        return False

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        last_seq = 0
        while True:
            await self._watched.wait()
            frame = await self.next_frame(last_seq)
            last_seq = frame.seq
            video = own_video_frame(frame)
            # Kept here: PyAV rebases the frame's pts to its codec's time base as it encodes.
            pts = video.pts = self.clock.pts(frame)
            video.time_base = TIME_BASE
            if self.on_frame is not None:
                self.on_frame(frame)
            force = self._force_keyframe()
            bitrate = self._bitrate()
            if bitrate is not None:  # aiortc's encoder keeps it within its bounds
                self._encoder.target_bitrate = bitrate
            try:
                data = await loop.run_in_executor(self._executor, self._encode, video, force)
            except Exception:  # one bad frame must not end the stream
                log.exception("%s encoder", self.name)
                continue
            if not data:
                continue
            keyframe = self._is_keyframe(data)
            if keyframe:
                self._last_keyframe = time.monotonic()
            self._seq += 1
            self.latest = EncodedFrame(self._seq, data, pts, keyframe, frame)
            event, self._published = self._published, asyncio.Event()
            event.set()

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        self._executor.shutdown(wait=False, cancel_futures=True)


class ViewerTrack(MediaStreamTrack):
    """A viewer's FDF video: the frames of its codec's :class:`CodecStream`, from a keyframe
    on; known once the offer is answered (:meth:`use`)."""

    kind = "video"

    def __init__(self) -> None:
        super().__init__()
        self.stream: CodecStream | None = None
        self.sender: RTCRtpSender | None = None
        self._chosen = asyncio.Event()
        self._last_seq: int | None = None
        self._sent_captured: float | None = None  # the capture time of the frame sent last
        self._waiting = True  # for a keyframe: at the start and after a gap
        self.skipped = 0  # frames this viewer was too slow for

    def use(self, stream: CodecStream, sender: RTCRtpSender | None = None) -> None:
        self.stream, self.sender = stream, sender
        stream.subscribe(self)
        self._chosen.set()

    def estimated_bitrate(self) -> int | None:
        """The bitrate the browser's estimate (REMB) gave this viewer's sender."""
        return None if self.sender is None else aiortc_shim.estimated_bitrate(self.sender)

    def keyframe_wanted(self) -> None:
        """The browser's PLI or FIR."""
        if self.stream is not None:
            self.stream.request_keyframe()

    async def recv(self) -> av.Packet:  # type: ignore[override]
        # The last frame is sent: the sender's reports are dated from its capture (lip sync).
        aiortc_shim.report_capture_time(self.sender, self._sent_captured)
        await self._chosen.wait()
        stream = self.stream
        assert stream is not None
        while True:
            encoded = await stream.next(self._last_seq or 0)
            if self._last_seq is not None and encoded.seq != self._last_seq + 1:
                self.skipped += encoded.seq - self._last_seq - 1
                self._waiting = True  # a gap: the decoder cannot go on before a keyframe
            self._last_seq = encoded.seq
            if encoded.keyframe:
                self._waiting = False
            if not self._waiting:
                self._sent_captured = encoded.frame.captured
                return encoded.packet()
            stream.request_keyframe()

    def stop(self) -> None:
        if self.stream is not None and self.readyState != "ended":
            self.stream.unsubscribe(self)
        super().stop()
