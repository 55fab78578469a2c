"""Sound devices: opened with PyAV (ALSA, PulseAudio through ALSA's plugin), their state
(live / reconnecting / failed: why) and the retry with backoff; the Opus encoder."""

from __future__ import annotations

import glob
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import av

from .sound import OPUS_BITRATE, SAMPLE_RATE, SILENCE_DBFS, TIME_BASE
from .uri import AudioSpec

log = logging.getLogger(__name__)


#: Reconnection delays of a microphone or speaker that failed (s), doubling.
RETRY_MIN_S, RETRY_MAX_S = 0.5, 5.0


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


def retrying(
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
#: Where distributions keep ALSA's plugins (Debian's multiarch directory first).
SYSTEM_ALSA_PLUGIN_DIRS = ("/usr/lib/*/alsa-lib", "/usr/lib64/alsa-lib", "/usr/lib/alsa-lib")


def use_system_alsa_config() -> None:
    """PyAV's wheel carries its own libasound, built to read its configuration (which names
    every device, ``hw:1,0`` included) from its build directory (``/tmp/vendor/share/alsa``)
    and to load its plugins (PulseAudio's among them) from ``/tmp/vendor/lib/alsa-lib``,
    which no machine has: point it at the system's, unless told otherwise."""
    if (SYSTEM_ALSA_DIR / "alsa.conf").is_file():
        os.environ.setdefault("ALSA_CONFIG_DIR", str(SYSTEM_ALSA_DIR))
        os.environ.setdefault("ALSA_CONFIG_PATH", str(SYSTEM_ALSA_DIR / "alsa.conf"))
    plugins = [d for pattern in SYSTEM_ALSA_PLUGIN_DIRS for d in sorted(glob.glob(pattern))]
    if plugins:
        os.environ.setdefault("ALSA_PLUGIN_DIR", plugins[0])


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
