"""aiortc's video encoders, configured from the settings.

aiortc keeps its encoders' bitrates as module constants and opens libx264 at x264's default
preset, "medium": about 20 ms of CPU per 608x720 frame on this machine, 60 % of a core at
30 fps for every viewer whose browser chose H.264 (VP8 at aiortc's settings: 5 ms). The
H.264 encoder here is aiortc's with an x264 preset added to the options aiortc opens libx264
with ("superfast": 4.4 ms per frame, and the same bitrate within 10 %).
"""

from __future__ import annotations

from typing import Any

from aiortc.codecs import h264, vpx


class _WithOptions:
    """A PyAV codec context whose ``options``, whenever they are set, include ``extra``;
    everything else goes to the context itself."""

    def __init__(self, context: Any, extra: dict[str, str]) -> None:
        object.__setattr__(self, "_context", context)
        object.__setattr__(self, "_extra", extra)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._context, name)

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "options":
            value = {**value, **self._extra}
        setattr(self._context, name, value)


class PresetH264Encoder(h264.H264Encoder):
    """aiortc's H.264 encoder with libx264 at ``preset`` (aiortc creates the codec context
    itself, again after a size or bitrate change; each one gets the preset)."""

    preset = "superfast"

    @property
    def codec(self) -> Any:
        return self._context

    @codec.setter
    def codec(self, context: Any) -> None:
        self._context = None if context is None else _WithOptions(context, {"preset": self.preset})


def configure(bitrate: int, max_bitrate: int, h264_preset: str) -> None:
    """Set aiortc's start and largest bitrates (bit/s) and make its senders encode H.264
    with :class:`PresetH264Encoder` at ``h264_preset``."""
    for module in (vpx, h264):
        module.DEFAULT_BITRATE = bitrate
        module.MAX_BITRATE = max_bitrate
        module.MIN_BITRATE = min(module.MIN_BITRATE, bitrate)
    PresetH264Encoder.preset = h264_preset

    from aiortc import rtcrtpsender

    original = getattr(rtcrtpsender.get_encoder, "__wrapped__", rtcrtpsender.get_encoder)

    def get_encoder(codec):
        if codec.mimeType.lower() == "video/h264":
            return PresetH264Encoder()
        return original(codec)

    get_encoder.__wrapped__ = original
    rtcrtpsender.get_encoder = get_encoder
