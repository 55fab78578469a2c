"""Two-way audio (issue 17): the robot's microphone to every page, the driver's voice to the
robot's speaker, and the microphone ducked while the driver speaks (the robot has no echo
canceller, so without it the operator hears themself back).

Units throughout: samples are mono signed 16-bit at :data:`SAMPLE_RATE` (48 000 Hz), in frames
of :data:`FRAME_SAMPLES` (960 samples = 20 ms, one Opus packet each); levels are RMS in dBFS
(0 dBFS: a full-scale square wave; :data:`SILENCE_DBFS` for digital silence); times are in
seconds, capture times on ``time.time()``, the clock the cameras stamp their frames with.

- :class:`Microphone` (``TELESTITCH_MIC``): ``none``, ``demo`` (a short synthetic chime every
  two seconds), ``alsa:DEVICE``, ``pulse:SOURCE`` or ``file:PATH`` (a WAV, looped). One thread
  captures it with PyAV, ducks each frame and encodes it ONCE with Opus, whatever the number of
  pages; :class:`MicTrack` hands each page's sender those packets. The demo and a file play on
  the service's playback clock, the one the file cameras play on, so that a clip's sound and
  pictures are stamped alike (lip sync); a device's frames are stamped when captured.
- :class:`Speaker` (``TELESTITCH_SPEAKER``): ``none``, ``alsa:DEVICE``, ``pulse:SINK`` or
  ``file:PATH`` (a 48 kHz mono WAV that plays like a device: silence where no voice came, so
  sample n was "played" at ``started_at + n / 48000``). One thread writes it.
- Who may talk is :mod:`server.uplink`'s: only frames it lets through reach the speaker.

A dead microphone or speaker is a state (``failed: why``) in ``/api/status``, retried with
backoff; the video never waits for audio.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import queue
import threading
import time
import wave
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import av
import numpy as np
from aiortc import MediaStreamTrack
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from . import aiortc_shim
from .playback import PlaybackClock

log = logging.getLogger(__name__)

SAMPLE_RATE = 48_000  # Hz
FRAME_SAMPLES = 960  # samples: 20 ms, one Opus packet
FRAME_S = FRAME_SAMPLES / SAMPLE_RATE
TIME_BASE = Fraction(1, SAMPLE_RATE)
#: Opus bitrate of the robot's microphone (bit/s): plenty for one mono voice channel.
OPUS_BITRATE = 32_000
SILENCE_DBFS = -120.0
FULL_SCALE = 32768.0
#: Packets a page's track keeps when its sender is slow: beyond this it loses the oldest
#: (100 ms of sound), as the video drops stale frames, rather than drift behind.
TRACK_BACKLOG = 5
#: The ducked microphone comes back this long (s) after the operator's voice fell below the
#: threshold: the pauses between words must not pump the room's sound up and down.
DUCK_HOLD_S = 0.4
#: Reconnection delays of a microphone or speaker that failed (s), doubling.
RETRY_MIN_S, RETRY_MAX_S = 0.5, 5.0
#: Longest WAV a ``file:`` microphone loads (s): it is held in memory (5.8 MB a minute).
MAX_FILE_S = 600.0
#: Operator frames the speaker thread may have queued (s of sound) before it drops them.
SPEAKER_QUEUE_S = 0.5
#: A file speaker whose queue (written ahead of its clock) is this long drops (s), as a full
#: device buffer would; an underrun (nothing came) is filled with silence. Three frames: a
#: burst of late frames must not become lasting delay (the input rate is the output rate, so
#: a queue, once there, stays).
SPEAKER_AHEAD_S = 0.06

AUDIO_URI_HELP = {
    "mic": "use none, demo, alsa:DEVICE, pulse:SOURCE or file:PATH (a WAV)",
    "speaker": "use none, alsa:DEVICE, pulse:SINK or file:PATH (a WAV to write)",
}


@dataclass(frozen=True)
class AudioSpec:
    """A parsed ``TELESTITCH_MIC`` / ``TELESTITCH_SPEAKER``: ``kind`` and its device, PulseAudio
    source or sink, or path ("" for none and demo)."""

    kind: Literal["none", "demo", "alsa", "pulse", "file"]
    target: str = ""

    @property
    def uri(self) -> str:
        return f"{self.kind}:{self.target}" if self.target else self.kind

    @property
    def enabled(self) -> bool:
        return self.kind != "none"


def parse_audio_uri(value: str, role: Literal["mic", "speaker"]) -> AudioSpec:
    """``value`` as the ``role`` setting names it; ValueError saying what is wrong."""
    text = value.strip()
    kinds = ("none", "demo") if role == "mic" else ("none",)
    if text.lower() in kinds:
        return AudioSpec(text.lower())  # type: ignore[arg-type]
    scheme, sep, target = text.partition(":")
    scheme = scheme.lower()
    if sep and scheme in ("alsa", "pulse", "file"):
        if not target.strip():
            raise ValueError(f"{role} {value!r} names no {_target_word(scheme, role)}")
        return AudioSpec(scheme, target.strip())  # type: ignore[arg-type]
    raise ValueError(f"unknown {role} {value!r}: {AUDIO_URI_HELP[role]}")


def _target_word(scheme: str, role: str) -> str:
    if scheme == "file":
        return "file (file:PATH)"
    if scheme == "alsa":
        return "device (alsa:DEVICE, e.g. alsa:default or alsa:hw:1,0)"
    return "source (pulse:SOURCE)" if role == "mic" else "sink (pulse:SINK)"


def dbfs(samples: np.ndarray) -> float:
    """RMS level of int16 ``samples`` in dBFS (:data:`SILENCE_DBFS` for silence)."""
    if samples.size == 0:
        return SILENCE_DBFS
    rms = math.sqrt(float(np.mean(np.square(samples, dtype=np.float64)))) / FULL_SCALE
    return max(SILENCE_DBFS, 20.0 * math.log10(rms)) if rms > 0 else SILENCE_DBFS


def demo_chime(period_s: float = 2.0) -> np.ndarray:
    """The demo microphone's sound: two 150 ms tone bursts (660 Hz, then 880 Hz) at about
    -18 dBFS with raised-cosine edges, then silence to ``period_s`` s; int16 samples."""
    burst = int(0.15 * SAMPLE_RATE)
    t = np.arange(burst) / SAMPLE_RATE
    edge = int(0.01 * SAMPLE_RATE)
    envelope = np.ones(burst)
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(edge) / edge)
    envelope[:edge], envelope[-edge:] = ramp, ramp[::-1]
    out = np.zeros(int(period_s * SAMPLE_RATE))
    for start, hz in ((0.0, 660.0), (0.2, 880.0)):
        i = int(start * SAMPLE_RATE)
        out[i : i + burst] = 0.18 * envelope * np.sin(2 * np.pi * hz * t)
    return (out * (FULL_SCALE - 1)).astype(np.int16)


def read_wav(path: Path) -> np.ndarray:
    """A sound file (any format FFmpeg reads) as mono 48 kHz int16 samples; ValueError if it
    holds no sound or is longer than :data:`MAX_FILE_S`."""
    resampler = av.AudioResampler(format="s16", layout="mono", rate=SAMPLE_RATE)
    chunks: list[np.ndarray] = []
    with av.open(str(path)) as container:
        if not container.streams.audio:
            raise ValueError(f"{path} has no audio stream")
        for frame in container.decode(container.streams.audio[0]):
            chunks += [f.to_ndarray().reshape(-1) for f in resampler.resample(frame)]
            if sum(len(c) for c in chunks) > MAX_FILE_S * SAMPLE_RATE:
                raise ValueError(f"{path} is over {MAX_FILE_S:.0f} s: too long to loop")
    chunks += [f.to_ndarray().reshape(-1) for f in resampler.resample(None)]
    samples = np.concatenate(chunks) if chunks else np.zeros(0, np.int16)
    if samples.size < FRAME_SAMPLES:
        raise ValueError(f"{path} holds less than {FRAME_S * 1000:.0f} ms of sound")
    return samples.astype(np.int16)


class Ducker:
    """The microphone's gain while the operator speaks: ``duck_db`` dB down from the moment a
    frame of the operator's voice above ``threshold_dbfs`` reaches the speaker, until
    :data:`DUCK_HOLD_S` after the last one. Written by the speaker thread, read by the
    microphone's (a float's assignment is atomic)."""

    def __init__(self, duck_db: float, threshold_dbfs: float) -> None:
        self.ducked_gain = 10.0 ** (-duck_db / 20.0)
        self.threshold_dbfs = threshold_dbfs
        self._loud_at = -math.inf  # monotonic s of the last loud operator frame

    def heard(self, level_dbfs: float, now: float | None = None) -> None:
        if level_dbfs >= self.threshold_dbfs:
            self._loud_at = time.monotonic() if now is None else now

    def ducked(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        return now - self._loud_at < DUCK_HOLD_S

    def gain(self, now: float | None = None) -> float:
        """Linear gain for the microphone's next frame."""
        return self.ducked_gain if self.ducked(now) else 1.0


def apply_gain(samples: np.ndarray, start: float, end: float) -> np.ndarray:
    """``samples`` (int16) scaled from gain ``start`` to ``end`` across the frame: a ramp, so
    that ducking does not click."""
    if start == end == 1.0:
        return samples
    ramp = np.linspace(start, end, samples.size, endpoint=False)
    return np.clip(samples * ramp, -FULL_SCALE, FULL_SCALE - 1).astype(np.int16)


class DeviceState:
    """What a microphone or speaker is doing, for ``/api/status``: off, starting, live,
    reconnecting or failed (with why), its level, its frames (one Opus packet each), and the
    CPU time its thread has used (s: capture, ducking and encoding, or decoding's aftermath
    and writing), measured by the thread itself, so a busy machine does not inflate it."""

    def __init__(self, spec: AudioSpec) -> None:
        self.spec = spec
        self.state = "starting" if spec.enabled else "off"
        self.error: str | None = None
        self.level_dbfs = SILENCE_DBFS
        self.packets = 0
        self.restarts = 0
        self.cpu_s = 0.0

    def frame(self, level_dbfs: float) -> None:
        """One 20 ms frame handled, in the device's own thread."""
        self.level_dbfs = level_dbfs
        self.packets += 1
        self.cpu_s = time.thread_time()

    def set(self, state: str, error: str | None = None) -> None:
        if state != self.state or error != self.error:
            shown = f": {error}" if error else ""
            log.log(
                logging.WARNING if error else logging.INFO,
                "audio %s: %s%s",
                self.spec.uri,
                state,
                shown,
            )
        self.state, self.error = state, error

    def status(self) -> dict[str, Any]:
        return {
            "uri": self.spec.uri,
            "state": self.state,
            "error": self.error,
            "level_dbfs": round(self.level_dbfs, 1),
            "restarts": self.restarts,
            "cpu_s": round(self.cpu_s, 3),
        }


def _retrying(
    name: str, state: DeviceState, stopped: threading.Event, body: Callable[[], None]
) -> None:
    """Run ``body`` until ``stopped``; on an error, say why in ``state`` and run it again after
    a backoff. A device that never comes up is "failed", one that dropped "reconnecting"."""
    delay = RETRY_MIN_S
    while not stopped.is_set():
        try:
            body()
            if stopped.is_set():
                break
            error = "the stream ended"
        except Exception as exc:  # any device error: report it, and try again
            error = str(exc).strip() or type(exc).__name__
        was_live = state.state == "live"
        state.restarts += was_live
        state.set("reconnecting" if was_live else "failed", f"{name}: {error}")
        if was_live:
            delay = RETRY_MIN_S
        stopped.wait(delay)
        delay = min(delay * 2, RETRY_MAX_S)
    state.set("stopped")


@dataclass(frozen=True)
class MicPacket:
    """One 20 ms Opus packet of the robot's microphone: ``pts`` in samples (48 kHz) on the
    capture clock, ``captured`` the capture time of its first sample (s, ``time.time()``)."""

    data: bytes
    pts: int
    captured: float

    def packet(self) -> av.Packet:
        """An ``av.Packet`` of its own for one sender."""
        packet = av.Packet(self.data)
        packet.pts = self.pts
        packet.time_base = TIME_BASE
        return packet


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
        _retrying("microphone", self.device, self._stopped, self._capture)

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


def opus_encoder() -> Any:
    """A libopus encoder for 20 ms mono frames at :data:`OPUS_BITRATE` (voice)."""
    encoder = av.CodecContext.create("libopus", "w")
    encoder.sample_rate = SAMPLE_RATE
    encoder.layout = "mono"
    encoder.format = "s16"
    encoder.bit_rate = OPUS_BITRATE
    encoder.time_base = TIME_BASE
    encoder.options = {"application": "voip", "frame_duration": "20"}
    return encoder


#: Where Debian keeps ALSA's configuration (package libasound2-data).
SYSTEM_ALSA_DIR = Path("/usr/share/alsa")


def use_system_alsa_config() -> None:
    """PyAV's wheel carries its own libasound, built to read its configuration (which names
    every device, ``hw:1,0`` included) from its build directory (``/tmp/vendor/share/alsa``),
    which no machine has: point it at the system's, unless told otherwise."""
    if (SYSTEM_ALSA_DIR / "alsa.conf").is_file():
        os.environ.setdefault("ALSA_CONFIG_DIR", str(SYSTEM_ALSA_DIR))
        os.environ.setdefault("ALSA_CONFIG_PATH", str(SYSTEM_ALSA_DIR / "alsa.conf"))


def open_device(spec: AudioSpec, mode: Literal["r", "w"]) -> Any:
    """An ALSA device or PulseAudio source / sink opened with PyAV. PyAV's own FFmpeg has no
    PulseAudio format, so ``pulse:NAME`` goes through ALSA's PulseAudio plugin (Debian's
    ``libasound2-plugins``), which takes its source or sink from ``PULSE_SOURCE`` /
    ``PULSE_SINK`` (and the server from ``PULSE_SERVER``)."""
    use_system_alsa_config()
    options = {"sample_rate": str(SAMPLE_RATE), "channels": "1"} if mode == "r" else {}
    if spec.kind == "alsa":
        return av.open(spec.target, mode, format="alsa", options=options)
    if spec.kind == "pulse":
        if "pulse" in av.formats_available:
            return av.open(spec.target, mode, format="pulse", options=options)
        if spec.target != "default":
            os.environ["PULSE_SOURCE" if mode == "r" else "PULSE_SINK"] = spec.target
        return av.open("pulse", mode, format="alsa", options=options)
    raise ValueError(f"{spec.uri} is not a sound device")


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


class Speaker(threading.Thread):
    """Plays the driver's voice on ``spec``: frames come from the event loop through
    :meth:`play` (never blocking it) and are written here; each frame's level goes to
    ``ducker``."""

    def __init__(self, spec: AudioSpec, ducker: Ducker) -> None:
        super().__init__(name="audio-speaker", daemon=True)
        self.spec = spec
        self.ducker = ducker
        self.device = DeviceState(spec)
        self.dropped = 0  # frames the queue had no room for
        self.started_at: float | None = None  # a file's: time.time() of its sample 0
        self.samples = 0  # written to a file (silence included)
        self.queued_s = 0.0  # a file's: how far its writing was ahead of its clock (s)
        self._queue: queue.Queue[tuple[np.ndarray, int]] = queue.Queue(
            int(SPEAKER_QUEUE_S / FRAME_S)
        )
        self._stopped = threading.Event()

    def play(self, frame: av.AudioFrame) -> None:
        """Queue one decoded frame of the driver's voice (any layout, 48 kHz)."""
        try:
            self._queue.put_nowait((frame.to_ndarray(), len(frame.layout.channels)))
        except queue.Full:
            self.dropped += 1

    def stop(self) -> None:
        self._stopped.set()

    def run(self) -> None:
        _retrying("speaker", self.device, self._stopped, self._write)

    def _next(self) -> np.ndarray | None:
        """The next queued frame as mono int16 (its channels averaged), or None after a
        tenth of a second without one."""
        try:
            raw, channels = self._queue.get(timeout=0.1)
        except queue.Empty:
            return None
        # Packed (1, n * channels) or planar (channels, n): averaged to one channel either way.
        samples = raw.reshape(-1, channels) if raw.shape[0] == 1 else raw.T
        mono = samples.mean(axis=1).astype(np.int16)
        self.device.frame(dbfs(mono))
        self.ducker.heard(self.device.level_dbfs)
        return mono

    def _write(self) -> None:
        if self.spec.kind == "file":
            self._write_file(Path(self.spec.target).expanduser())
        else:
            self._write_device()

    def _write_file(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with wave.open(str(path), "wb") as out:
            out.setnchannels(1)
            out.setsampwidth(2)
            out.setframerate(SAMPLE_RATE)
            self.device.set("live")
            self.samples = 0
            start: float | None = None
            while not self._stopped.is_set():
                mono = self._next()
                if mono is None:
                    continue
                now = time.monotonic()
                if start is None:
                    start = now
                    self.started_at = time.time()
                # The file's clock: by now the "device" has played this many samples.
                played = int((now - start) * SAMPLE_RATE)
                if self.samples < played - FRAME_SAMPLES:  # underrun: silence filled in
                    gap = played - self.samples
                    out.writeframes(np.zeros(gap, np.int16).tobytes())
                    self.samples += gap
                elif self.samples > played + SPEAKER_AHEAD_S * SAMPLE_RATE:  # buffer full
                    self.dropped += 1
                    continue
                # writeframes rewrites the header each time: the file is readable while open.
                out.writeframes(mono.tobytes())
                self.samples += mono.size
                self.queued_s = (self.samples - played) / SAMPLE_RATE

    def _write_device(self) -> None:
        container = open_device(self.spec, "w")
        try:
            stream = container.add_stream("pcm_s16le", rate=SAMPLE_RATE)
            stream.layout = "mono"
            self.device.set("live")
            pts = 0
            while not self._stopped.is_set():
                mono = self._next()
                if mono is None:
                    continue
                frame = av.AudioFrame.from_ndarray(mono.reshape(1, -1), format="s16", layout="mono")
                frame.sample_rate = SAMPLE_RATE
                frame.pts = pts
                pts += mono.size
                for packet in stream.encode(frame):
                    container.mux(packet)  # blocks while the device's buffer is full
        finally:
            container.close()

    def status(self) -> dict[str, Any]:
        return {
            **self.device.status(),
            "packets_in": self.device.packets,
            "dropped": self.dropped,
            "started_at": self.started_at,
            "samples": self.samples,
            "queued_ms": round(self.queued_s * 1000, 1),
        }


def audio_metrics(audio: dict[str, Any]) -> Iterator[Any]:
    """The Prometheus families of ``/api/status``'s ``audio`` section."""
    up = GaugeMetricFamily("telestitch_audio_up", "1 while the device is live", labels=["device"])
    level = GaugeMetricFamily(
        "telestitch_audio_level_dbfs", "RMS level of the newest 20 ms frame", labels=["device"]
    )
    for name in ("mic", "speaker"):
        up.add_metric([name], 1.0 if audio[name]["state"] == "live" else 0.0)
        level.add_metric([name], audio[name]["level_dbfs"])
    packets = CounterMetricFamily(
        "telestitch_audio_packets",
        "Audio packets: out = the robot's microphone sent to pages, in = the driver's voice "
        "played, refused = sent by a page that may not talk",
        labels=["direction"],
    )
    packets.add_metric(["out"], audio["packets_out"])
    packets.add_metric(["in"], audio["speaker"]["packets_in"])
    packets.add_metric(["refused"], audio["packets_refused"])
    yield from (up, level, packets)
    yield GaugeMetricFamily(
        "telestitch_audio_ducked", "1 while the microphone is ducked", 1.0 if audio["ducked"] else 0
    )
    yield GaugeMetricFamily(
        "telestitch_audio_listeners", "Pages sent the robot's microphone", audio["listeners"]
    )


class Audio:
    """The service's audio: the microphone with its pages' tracks, the speaker, the ducker.
    Lives on the event loop; its threads hand over through ``call_soon_threadsafe``. A
    microphone or speaker set to ``none`` is never started and shows as "off"."""

    def __init__(
        self,
        mic: AudioSpec,
        speaker: AudioSpec,
        clock: PlaybackClock,
        duck_db: float,
        duck_threshold_dbfs: float,
    ) -> None:
        self.ducker = Ducker(duck_db, duck_threshold_dbfs)
        self.tracks: set[MicTrack] = set()
        self.packets_out = 0
        self.packets_refused = 0
        self.loop: Any = None
        self.mic = Microphone(mic, clock, self.ducker, self._from_mic)
        self.mic.listened = False  # until a page gets it
        self.speaker = Speaker(speaker, self.ducker)

    def _threads(self) -> list[Microphone | Speaker]:
        return [t for t in (self.mic, self.speaker) if t.spec.enabled]

    def start(self, loop: Any) -> None:
        self.loop = loop
        for thread in self._threads():
            thread.start()

    async def stop(self) -> None:
        for thread in self._threads():
            thread.stop()
        await asyncio.to_thread(self._join)

    def _join(self) -> None:
        for thread in self._threads():
            if thread.is_alive():
                thread.join(timeout=5)

    def _from_mic(self, packet: MicPacket) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed
            self.loop.call_soon_threadsafe(self._fan_out, packet)

    def _fan_out(self, packet: MicPacket) -> None:
        for track in self.tracks:
            track.put(packet)

    def _sent(self) -> None:
        self.packets_out += 1

    def track(self) -> MicTrack | None:
        """A new page's track of the microphone (None without one)."""
        if not self.mic.spec.enabled:
            return None
        track = MicTrack(self._sent)
        self.tracks.add(track)
        self.mic.listened = True
        return track

    def forget(self, track: MicTrack | None) -> None:
        if track is not None:
            self.tracks.discard(track)
            self.mic.listened = bool(self.tracks)
            track.stop()

    @property
    def can_play(self) -> bool:
        return self.speaker.spec.enabled

    def status(self) -> dict[str, Any]:
        return {
            "mic": self.mic.device.status(),
            "speaker": self.speaker.status(),
            "ducked": self.mic.ducked,
            "duck_db": round(-20.0 * math.log10(self.ducker.ducked_gain), 1),
            "listeners": len(self.tracks),
            "packets_out": self.packets_out,
            "packets_refused": self.packets_refused,
        }
