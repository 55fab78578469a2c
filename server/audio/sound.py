"""Sound as numbers: the sample format (48 kHz mono int16, 20 ms frames), levels in dBFS, the
demo chime, WAV files, and the ducker that lowers the microphone while the driver speaks."""

from __future__ import annotations

import math
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

SAMPLE_RATE = 48_000  # Hz


FRAME_SAMPLES = 960  # samples: 20 ms, one Opus packet


FRAME_S = FRAME_SAMPLES / SAMPLE_RATE


TIME_BASE = Fraction(1, SAMPLE_RATE)


#: Opus bitrate of the robot's microphone (bit/s): plenty for one mono voice channel.
OPUS_BITRATE = 32_000


SILENCE_DBFS = -120.0


FULL_SCALE = 32768.0


#: The ducked microphone comes back this long (s) after the operator's voice fell below the
#: threshold: the pauses between words must not pump the room's sound up and down.
DUCK_HOLD_S = 0.4


#: Longest WAV a ``file:`` microphone loads (s): it is held in memory (5.8 MB a minute).
MAX_FILE_S = 600.0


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
