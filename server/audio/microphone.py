"""The robot's microphone: one capture thread, ducked and encoded once with Opus for all
pages, and each page's track of those packets."""

from __future__ import annotations

import asyncio
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import numpy as np
from aiortc import MediaStreamTrack

from .. import aiortc_shim
from ..encoding import sender_packet
from ..playback import PlaybackClock
from .devices import DeviceState, open_device, opus_encoder, retrying
from .sound import (
    FRAME_S,
    FRAME_SAMPLES,
    SAMPLE_RATE,
    TIME_BASE,
    Ducker,
    apply_gain,
    dbfs,
    demo_chime,
    read_wav,
)
from .uri import AudioSpec

#: Packets a page's track keeps when its sender is slow: beyond this it loses the oldest
#: (100 ms of sound), as the video drops stale frames, rather than drift behind.
TRACK_BACKLOG = 5


@dataclass(frozen=True)
class MicPacket:
    """One 20 ms Opus packet of the robot's microphone: ``pts`` in samples (48 kHz) on the
    capture clock, ``captured`` the capture time of its first sample (s, ``time.time()``)."""

    data: bytes
    pts: int
    captured: float

    def packet(self) -> av.Packet:
        """An ``av.Packet`` of its own for one sender."""
        return sender_packet(self.data, self.pts, TIME_BASE)


class Microphone(threading.Thread):
    """Captures ``spec`` in 20 ms frames, ducks them (``ducker``), encodes each once with Opus
    and hands the :class:`MicPacket` to ``publish`` (in this thread)."""

    def __init__(
        self,
        spec: AudioSpec,
        clock: PlaybackClock,
        ducker: Ducker,
        publish: Callable[[MicPacket], None],
    ) -> None:
        super().__init__(name="audio-mic", daemon=True)
        self.spec = spec
        self.clock = clock
        self.ducker = ducker
        self.publish = publish
        self.device = DeviceState(spec)
        self.ducked = False
        #: Whether any page gets the microphone: without one it is captured (a device must be
        #: read, the level shown) but not encoded.
        self.listened = True
        self._stopped = threading.Event()
        self._t0: float | None = None  # capture time of pts 0
        self._last_pts = -FRAME_SAMPLES

    def stop(self) -> None:
        self._stopped.set()

    def run(self) -> None:
        retrying("microphone", self.device, self._stopped, self._capture)

    def _capture(self) -> None:
        encoder = opus_encoder()
        gain = 1.0
        for samples, captured in self.frames():
            if self._stopped.is_set():
                return
            if self.device.state != "live":
                self.device.set("live")
            target = self.ducker.gain()
            self.ducked = target < 1.0
            samples = apply_gain(samples, gain, target)
            gain = target
            pts = self._pts(captured)
            if self.listened:
                frame = av.AudioFrame.from_ndarray(
                    samples.reshape(1, -1), format="s16", layout="mono"
                )
                frame.sample_rate = SAMPLE_RATE
                frame.pts = pts
                for packet in encoder.encode(frame):  # one packet per 20 ms frame
                    self.publish(MicPacket(bytes(packet), pts, captured))
            self.device.frame(dbfs(samples))

    def _pts(self, captured: float) -> int:
        """The frame's pts: its capture time on the 48 kHz clock, never going back (a source
        reopened later starts after the last frame sent)."""
        if self._t0 is None:
            self._t0 = captured
        pts = max(self._last_pts + FRAME_SAMPLES, round((captured - self._t0) * SAMPLE_RATE))
        self._last_pts = pts
        return pts

    def frames(self) -> Iterator[tuple[np.ndarray, float]]:
        """(960 int16 samples, capture time of the first) for each frame, in real time."""
        if self.spec.kind == "demo":
            return self._play(demo_chime())
        if self.spec.kind == "file":
            path = Path(self.spec.target).expanduser()
            if not path.is_file():
                raise FileNotFoundError(f"cannot open {path}: no such file")
            return self._play(read_wav(path))
        return self._device()

    def _play(self, sound: np.ndarray) -> Iterator[tuple[np.ndarray, float]]:
        """``sound`` looped without a gap, each frame when the playback clock says it is due
        and stamped with that time, as the file cameras' frames are."""
        offset = self.clock.join(FRAME_S)
        # The start again at the end: every frame is a slice, across the loop's seam too.
        looped = np.concatenate([sound, sound[:FRAME_SAMPLES]])
        n = 0
        while not self._stopped.is_set():
            start = (n * FRAME_SAMPLES) % sound.size
            samples = looped[start : start + FRAME_SAMPLES]
            due = self.clock.origin() + offset + n * FRAME_S
            now = time.monotonic()
            if due > now:
                if self._stopped.wait(due - now):
                    return
            elif now - due > PlaybackClock.MAX_LAG_S:  # too slow to keep up
                self.clock.hold(now - due)
            yield samples, self.clock.wall_time(due)
            n += 1

    def _device(self) -> Iterator[tuple[np.ndarray, float]]:
        """An ALSA device or a PulseAudio source through PyAV, resampled to 20 ms mono frames;
        each stamped with the time its first sample was captured."""
        container = open_device(self.spec, "r")
        try:
            resampler = av.AudioResampler(
                format="s16", layout="mono", rate=SAMPLE_RATE, frame_size=FRAME_SAMPLES
            )
            anchor: float | None = None
            n = 0
            for decoded in container.decode(container.streams.audio[0]):
                for frame in resampler.resample(decoded):
                    samples = frame.to_ndarray().reshape(-1)
                    if samples.size < FRAME_SAMPLES:
                        continue
                    if anchor is None:  # the newest sample was captured now
                        anchor = time.time() - FRAME_S
                    # On the sound card's sample clock from there: evenly spaced stamps.
                    yield samples[:FRAME_SAMPLES], anchor + n * FRAME_S
                    n += 1
        finally:
            container.close()


class MicTrack(MediaStreamTrack):
    """One page's audio track: the robot microphone's Opus packets, which its sender puts into
    RTP as they are (no encoder of its own). A slow sender loses the oldest packets."""

    kind = "audio"

    def __init__(self, on_sent: Callable[[], None]) -> None:
        super().__init__()
        self._packets: deque[MicPacket] = deque(maxlen=TRACK_BACKLOG)
        self._ready = asyncio.Event()
        self._on_sent = on_sent
        self.sender: Any = None  # set once its transceiver exists
        self._sent_captured: float | None = None

    def put(self, packet: MicPacket) -> None:
        self._packets.append(packet)
        self._ready.set()

    async def recv(self) -> av.Packet:  # type: ignore[override]
        # The last packet is sent: the sender's reports are dated from its capture, as the
        # video's are (lip sync).
        aiortc_shim.report_capture_time(self.sender, self._sent_captured)
        while not self._packets:
            self._ready.clear()
            await self._ready.wait()
        self._on_sent()
        packet = self._packets.popleft()
        self._sent_captured = packet.captured
        return packet.packet()
