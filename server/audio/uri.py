"""The ``mic`` and ``speaker`` settings: ``none``, ``demo`` (mic only), ``alsa:DEVICE``,
``pulse:NAME`` or ``file:PATH``, parsed into an :class:`AudioSpec`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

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
