"""The robot's speaker: one thread writing the driver's voice to a device, or to a 48 kHz WAV
that plays like one."""

from __future__ import annotations

import queue
import threading
import time
import wave
from pathlib import Path
from typing import Any

import av
import numpy as np

from .devices import DeviceState, open_device, retrying
from .sound import FRAME_S, FRAME_SAMPLES, SAMPLE_RATE, Ducker, dbfs
from .uri import AudioSpec

#: Operator frames the speaker thread may have queued (s of sound) before it drops them.
SPEAKER_QUEUE_S = 0.5


#: A file speaker whose queue (written ahead of its clock) is this long drops (s), as a full
#: device buffer would; an underrun (nothing came) is filled with silence. Three frames: a
#: burst of late frames must not become lasting delay (the input rate is the output rate, so
#: a queue, once there, stays).
SPEAKER_AHEAD_S = 0.06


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
        retrying("speaker", self.device, self._stopped, self._write)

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
