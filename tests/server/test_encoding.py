"""One encoder per codec for every viewer (server/encoding.py, issue 16): aiortc's real VP8
encoder and PyAV's real VP8 decoder, frames published to a real FrameHub as the service
publishes them. Each viewer's packets must decode on their own, from its first one."""

from __future__ import annotations

import asyncio
import itertools
import time

import av
import cv2
import numpy as np
import pytest
from aiortc.rtcrtpparameters import RTCRtpCodecParameters

from server.encoding import KEYFRAME_INTERVAL_S, CodecStream, FrameClock, ViewerTrack
from server.webrtc import FrameHub
from server.worker import OutputFrame

VP8 = RTCRtpCodecParameters(mimeType="video/VP8", clockRate=90000, payloadType=96)
SIZE = (320, 240)


def _frames(image: np.ndarray, count: int) -> list[OutputFrame]:
    """``count`` frames of ``image`` panning, as the worker's feeder makes them."""
    out = []
    for seq in range(1, count + 1):
        shifted = np.roll(cv2.resize(image, SIZE), seq * 4, axis=1)
        video = av.VideoFrame.from_ndarray(shifted, format="bgr24").reformat(format="yuv420p")
        i420 = video.to_ndarray()
        out.append(
            OutputFrame(i420, SIZE, seq, time.time(), time.time(), "stitched", "m", 1.0, video)
        )
    return out


class Counting:
    """The stream's real encoder, counted."""

    def __init__(self, encoder) -> None:
        self.encoder = encoder
        self.calls = 0

    def encode(self, frame, force_keyframe=False):
        self.calls += 1
        return self.encoder.encode(frame, force_keyframe)


def _decodes(packets: list[av.Packet]) -> int:
    """Frames a fresh VP8 decoder makes of ``packets`` (it raises on a frame it cannot)."""
    decoder = av.CodecContext.create("vp8", "r")
    return sum(len(decoder.decode(p)) for p in packets)


async def _publish(hub: FrameHub, frames: list[OutputFrame], fps: float = 30.0) -> None:
    for frame in frames:
        hub.publish(frame)
        await asyncio.sleep(1.0 / fps)


@pytest.fixture
def image(carpark) -> np.ndarray:
    return carpark[0]


def _is_keyframe(packet: av.Packet) -> bool:
    return not bytes(packet)[0] & 1  # VP8's frame tag: P bit 0 on a key frame


async def _collect(track: ViewerTrack, into: list[av.Packet], pause_after: int = 0) -> None:
    while True:
        into.append(await track.recv())
        if len(into) == pause_after:
            await asyncio.sleep(0.4)  # its sender is busy: frames go by without it


async def _watch(frames, viewers: int, pause_after: int = 0):
    """Publish ``frames`` at 30 fps to ``viewers`` tracks of one stream (the last one pausing
    after ``pause_after`` packets); what each got, the stream's encodes, the tracks."""
    hub = FrameHub()
    stream = CodecStream(VP8, hub.next, FrameClock())
    stream._encoder = counting = Counting(stream._encoder)
    tracks = [ViewerTrack() for _ in range(viewers)]
    for track in tracks:
        track.use(stream)
    stream.start()
    got: list[list[av.Packet]] = [[] for _ in tracks]
    tasks = [
        asyncio.ensure_future(_collect(t, g, pause_after if i == viewers - 1 else 0))
        for i, (t, g) in enumerate(zip(tracks, got, strict=True))
    ]
    started = time.monotonic()
    await _publish(hub, frames)
    await asyncio.sleep(0.3)  # the last frame encoded and taken
    elapsed = time.monotonic() - started
    for task in tasks:
        task.cancel()
    encodes = counting.calls
    assert encodes == stream._seq  # nothing left in the encoder
    for track in tracks:
        track.stop()
    stream.close()
    return got, encodes, tracks, elapsed


def test_every_viewer_gets_the_same_packets_of_one_encode(image):
    (a, b), encodes, _, _ = asyncio.run(_watch(_frames(image, 30), 2))
    assert len(a) >= 10
    assert [bytes(p) for p in a] == [bytes(p) for p in b]
    assert encodes == len(a)  # one encode per frame, for both viewers
    assert _is_keyframe(a[0])
    assert [p.pts for p in a] == sorted(p.pts for p in a)
    assert _decodes(a) == len(a)


def test_a_slow_viewer_skips_to_a_keyframe_alone_and_keyframes_are_rate_limited(image):
    (fast, slow), encodes, (fast_track, slow_track), elapsed = asyncio.run(
        _watch(_frames(image, 90), 2, pause_after=5)
    )
    assert slow_track.skipped > 0 and fast_track.skipped == 0
    assert len(fast) == encodes > len(slow)
    # Both decode from their first packet on: the slow one went on from a keyframe.
    assert _decodes(fast) == len(fast)
    assert _decodes(slow) == len(slow)
    # The start's keyframe and the one the slow viewer asked for, no more than one a second.
    keyframes = sum(_is_keyframe(p) for p in fast)
    assert 2 <= keyframes <= 1 + elapsed / KEYFRAME_INTERVAL_S


H264 = RTCRtpCodecParameters(mimeType="video/H264", clockRate=90000, payloadType=102)


def _is_h264_keyframe(packet: av.Packet) -> bool:
    data = bytes(packet)
    return any(part and part[0] & 0x1F == 5 for part in data.split(b"\x00\x00\x01")[1:])


async def _two_codecs(frames: list[OutputFrame]) -> tuple[list[av.Packet], list[av.Packet]]:
    """One VP8 and one H.264 stream on one hub, each with a viewer; the H.264 one is made to
    force a keyframe on every frame, the VP8 one never asked for one after the start."""
    hub = FrameHub()
    clock = FrameClock()
    h264 = CodecStream(H264, hub.next, clock)
    h264.on_frame = lambda frame: h264.request_keyframe()
    vp8 = CodecStream(VP8, hub.next, clock)
    tracks = [ViewerTrack(), ViewerTrack()]
    tracks[0].use(h264)
    tracks[1].use(vp8)
    for stream in (h264, vp8):
        stream._last_keyframe = -1e9
        stream.start()
    got: list[list[av.Packet]] = [[], []]
    tasks = [asyncio.ensure_future(_collect(t, g)) for t, g in zip(tracks, got, strict=True)]
    await _publish(hub, frames)
    await asyncio.sleep(0.3)
    for task in tasks:
        task.cancel()
    for track in tracks:
        track.stop()
    for stream in (h264, vp8):
        stream.close()
    return got[0], got[1]


def test_a_keyframe_forced_on_one_codec_is_not_the_others(image, monkeypatch):
    """aiortc's encoders write ``pict_type`` into the frame they encode: were one
    ``av.VideoFrame`` shared by both codecs' encoder threads, the H.264 encoder's forced
    keyframes would make VP8 keyframes (or its NONE undo VP8's own)."""
    monkeypatch.setattr("server.encoding.KEYFRAME_INTERVAL_S", 0.0)
    h264, vp8 = asyncio.run(_two_codecs(_frames(image, 60)))
    assert len(vp8) >= 30 and len(h264) >= 30
    assert sum(_is_h264_keyframe(p) for p in h264) >= len(h264) - 1
    # VP8: the keyframe its viewer started on, and nothing forced after it.
    assert [i for i, p in enumerate(vp8) if _is_keyframe(p)] == [0]
    assert _decodes(vp8) == len(vp8)


async def _late_viewer(frames: list[OutputFrame]) -> tuple[float, av.Packet, list[av.Packet]]:
    """A viewer joins just after the stream's keyframe for another one (the worst case of
    the rate limit); the seconds until its first packet, that packet, the first viewer's."""
    hub = FrameHub()
    stream = CodecStream(VP8, hub.next, FrameClock())
    first = ViewerTrack()
    first.use(stream)
    stream.start()
    got: list[av.Packet] = []
    collecting = asyncio.ensure_future(_collect(first, got))
    publishing = asyncio.ensure_future(_publish(hub, frames))
    while len(got) < 2:  # the first viewer's keyframe was just granted, and has gone by
        await asyncio.sleep(0.001)
    late = ViewerTrack()
    late.use(stream)
    t0 = time.monotonic()
    packet = await late.recv()
    waited = time.monotonic() - t0
    await publishing
    collecting.cancel()
    for track in (first, late):
        track.stop()
    stream.close()
    return waited, packet, got


def test_a_late_viewer_gets_a_keyframe_within_a_second_and_the_other_misses_nothing(image):
    waited, packet, first = asyncio.run(_late_viewer(_frames(image, 60)))
    print(f"late viewer's first packet (a keyframe) after {waited * 1000:.0f} ms")
    assert _is_keyframe(packet) and waited <= 1.0
    # The first viewer got every frame, in order, through the other's keyframe.
    assert _decodes(first) == len(first) >= 55


RECONNECT = "window.telestitch.stream._connect()"
#: The other page's frames are counted over this long from the reconnection: long enough
#: that a busy host's noise averages out, short enough that a stall of half a second shows.
WINDOW_S = 4.0
FPS_BETWEEN = """([a, b]) => {
  const t = window.telestitch.stream.frameTimes.filter((x) => x >= a && x < b);
  let gap = 0;
  for (let i = 1; i < t.length; i++) gap = Math.max(gap, t[i] - t[i - 1]);
  return {fps: t.length > 1 ? (t.length - 1) / ((t.at(-1) - t[0]) / 1000) : 0, gap};
}"""


@pytest.mark.browser
@pytest.mark.slow
def test_a_reconnecting_page_gets_a_keyframe_within_a_second_and_the_other_plays_on(tmp_path):
    """Two real Chromium pages on one encoder; one reconnects (a new peer connection, as
    after a network change): its first frame is shown within a second of its connection,
    and the other page's frame rate does not dip meanwhile: it shows as many frames a second
    as it did before."""
    from .harness import CHROMIUM, ServerProcess, chromium, require, wait_for

    require(CHROMIUM, "chromium")
    server = ServerProcess(tmp_path / "state", tmp_path / "server.log").start()
    try:
        server.wait_healthy()
        wait_for(lambda: server.status()["model"], 120, "the demo's initial alignment", 0.5)
        with chromium() as browser:
            watching, reconnecting = (browser.new_page() for _ in range(2))
            for page in (watching, reconnecting):
                page.goto(server.url + "/?view=1")
            for page in (watching, reconnecting):
                wait_for(
                    lambda page=page: page.evaluate("window.telestitch.stream.frames") > 30,
                    60,
                    "both pages playing",
                )
            time.sleep(WINDOW_S)
            now = "performance.timeOrigin + performance.now()"
            seq0 = server.status()["output"]["seq"]
            t0 = watching.evaluate(now)
            reconnecting.evaluate(RECONNECT)
            first_ms = wait_for(
                lambda: reconnecting.evaluate("window.telestitch.stream.firstFrameMs"),
                20,
                "the reconnected page's first frame",
            )
            time.sleep(max(0.0, WINDOW_S - (watching.evaluate(now) - t0) / 1000))
            t1 = watching.evaluate(now)
            stitched = (server.status()["output"]["seq"] - seq0) / ((t1 - t0) / 1000)
            before = watching.evaluate(FPS_BETWEEN, [t0 - (t1 - t0), t0])
            during = watching.evaluate(FPS_BETWEEN, [t0, t1])
    finally:
        server.stop()
        print(server.log_tail(10))
    print(
        f"reconnected page: first frame {first_ms:.0f} ms after connecting; the other page "
        f"{before['fps']:.1f} fps before (longest gap {before['gap']:.0f} ms), "
        f"{during['fps']:.1f} fps during (longest gap {during['gap']:.0f} ms), of "
        f"{stitched:.1f} fps stitched"
    )
    assert first_ms <= 1000
    # The other page does not dip: no stall (a shared encoder held up by the new viewer's
    # keyframe would leave a gap of many frames), and it keeps most of its own earlier rate,
    # measured against itself so that the host's load cancels. The new peer's handshake and
    # decoder take their share of the two cores meanwhile.
    assert during["gap"] <= 500, (before, during, stitched)
    assert during["fps"] >= 0.7 * before["fps"], (before, during, stitched)


def test_packets_are_stamped_on_the_capture_clock_at_90_khz(image):
    """The RTP timestamps (every viewer's, the SFU's) advance as the cameras' clock did: a
    frame captured 1/30 s after the previous one is 3000 ticks later. (PyAV rebases a frame's
    pts to its codec's time base while it encodes: read after, they ran ~11x too fast.)"""
    frames = _frames(image, 30)
    for frame in frames:
        frame.captured = 1_700_000_000.0 + frame.seq / 30.0
    (packets,), _, _, _ = asyncio.run(_watch(frames, 1))
    assert len(packets) >= 20
    # A whole number of frame periods (a busy encoder skips to the newest frame), to a tick.
    steps = [b.pts - a.pts for a, b in itertools.pairwise(packets)]
    assert all(s >= 2999 and abs(s - 3000 * round(s / 3000)) <= 1 for s in steps), steps
    assert sorted(steps)[len(steps) // 2] in (2999, 3000, 3001), steps
