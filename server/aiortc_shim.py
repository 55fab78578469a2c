"""Every place telestitch reaches into aiortc or aioice beyond their public API, in one module.

Each target is checked by :func:`check` when the service starts, against the versions the
lock pins (requirements/*.lock): a release that moved or renamed one fails the start with
an error naming the target and the installed version, instead of quietly streaming without
the adaptation.

- ``aiortc.codecs.h264`` / ``vpx`` ``DEFAULT_BITRATE``, ``MAX_BITRATE``, ``MIN_BITRATE``: the
  encoders' bitrates (bit/s), module constants in aiortc.
- ``aiortc.rtcrtpsender.get_encoder``: wrapped, so that H.264 senders get
  :class:`PresetH264Encoder`: aiortc opens libx264 at x264's default preset, "medium"
  (several times the CPU per frame of "superfast" for about the same bitrate), and its
  ``H264Encoder`` keeps the PyAV context in ``codec``; and VP8 senders
  :class:`FastVp8Encoder` (aiortc's ``Vp8Encoder`` keeps it there too).
- ``aiortc.codecs.HEADER_EXTENSIONS["video"]``: the RTP header extensions aiortc answers
  with; the playout-delay extension is added (zero playout delay: Chromium then renders each
  frame at once instead of holding it in its jitter buffer).
- ``RTCRtpSender._RTCRtpSender__rtp_header_extensions_map`` (name-mangled, private): each
  sender's extension map, replaced by :class:`PlayoutDelayMap`, which writes that extension.
- ``RTCRtpSender._send_keyframe`` (private): what a sender does on the browser's PLI or FIR;
  wrapped, so that the request also reaches the shared encoder through the sender's track
  (``keyframe_wanted()``, ``server.encoding``): a sender that sends encoded packets has no
  encoder of its own to ask.
- ``RTCRtpSender._RTCRtpSender__encoder`` (name-mangled, private): a sender's encoder, whose
  ``target_bitrate`` the browser's REMB sets; read as that viewer's estimate for the shared
  encoder.
- ``RTCRtpSender._RTCRtpSender__rtp_time`` (name-mangled, private): when a sender sent its
  last frame, from which its RTCP sender reports map RTP time to wall-clock time; set to that
  frame's capture time instead (:func:`report_capture_time`), so that the browser, which
  lines audio and video up by those reports, sees when both were captured (the video spends
  longer between capture and sending than the sound: stitching, encoding).
- ``aioice.ice.get_host_addresses(use_ipv4, use_ipv6)``: replaced to offer only the host
  addresses the settings name (e.g. loopback for tests and benchmarks).

Used as they are, but checked as well, since a release without them would otherwise fail
only later, at a viewer's connection or the SFU's first frame:

- ``RTCConfiguration.iceTransportPolicy`` (``ice_transport_policy``: relay-only ICE; aioice's
  ``TransportPolicy.RELAY`` underneath).
- ``aiortc.codecs.get_encoder`` and its encoders' ``pack(packet)``: aiortc's RTP packetiser of
  an encoded frame, and ``aiortc.rtp.RtpPacket``: the SFU stream (``server.sfu``).
"""

from __future__ import annotations

import time
from importlib import metadata
from typing import Any

from aiortc import RTCConfiguration, RTCRtpSender, rtp
from aiortc.codecs import h264, vpx
from aiortc.rtcrtpparameters import RTCRtpHeaderExtensionParameters

SENDER_MAP = "_RTCRtpSender__rtp_header_extensions_map"
SENDER_ENCODER = "_RTCRtpSender__encoder"
SENDER_RTP_TIME = "_RTCRtpSender__rtp_time"


class ShimError(RuntimeError):
    """An aiortc or aioice internal that telestitch adapts is not where it was."""


def _targets() -> list[tuple[str, str, Any]]:
    """(package, target, whether it is there) for every internal this module touches."""
    import aioice.ice
    from aiortc import codecs, rtcrtpsender

    return [
        *(
            ("aiortc", f"aiortc.codecs.{m.__name__.rsplit('.', 1)[1]}.{name}", hasattr(m, name))
            for m in (h264, vpx)
            for name in ("DEFAULT_BITRATE", "MAX_BITRATE", "MIN_BITRATE")
        ),
        (
            "aiortc",
            "aiortc.rtcrtpsender.get_encoder",
            callable(getattr(rtcrtpsender, "get_encoder", None)),
        ),
        ("aiortc", "aiortc.codecs.h264.H264Encoder", hasattr(h264, "H264Encoder")),
        (
            "aiortc",
            'aiortc.codecs.HEADER_EXTENSIONS["video"]',
            isinstance(getattr(codecs, "HEADER_EXTENSIONS", {}).get("video"), list),
        ),
        # A private attribute exists only on a sender; its __init__ names it when it sets it.
        (
            "aiortc",
            f"RTCRtpSender.{SENDER_MAP}",
            SENDER_MAP in RTCRtpSender.__init__.__code__.co_names,
        ),
        ("aiortc", "aiortc.rtp.HeaderExtensionsMap", hasattr(rtp, "HeaderExtensionsMap")),
        (
            "aiortc",
            f"RTCRtpSender.{SENDER_ENCODER}",
            SENDER_ENCODER in RTCRtpSender.__init__.__code__.co_names,
        ),
        (
            "aiortc",
            f"RTCRtpSender.{SENDER_RTP_TIME}",
            SENDER_RTP_TIME in RTCRtpSender.__init__.__code__.co_names,
        ),
        (
            "aiortc",
            "RTCRtpSender._send_keyframe",
            callable(getattr(RTCRtpSender, "_send_keyframe", None)),
        ),
        (
            "aioice",
            "aioice.ice.get_host_addresses",
            callable(getattr(aioice.ice, "get_host_addresses", None)),
        ),
        (
            "aiortc",
            "RTCConfiguration.iceTransportPolicy",
            "iceTransportPolicy" in getattr(RTCConfiguration, "__dataclass_fields__", {}),
        ),
        *(
            ("aiortc", f"aiortc.codecs.{name}.pack", callable(getattr(cls, "pack", None)))
            for name, cls in (
                ("vpx.Vp8Encoder", vpx.Vp8Encoder),
                ("h264.H264Encoder", h264.H264Encoder),
            )
        ),
        ("aiortc", "aiortc.codecs.get_encoder", callable(getattr(codecs, "get_encoder", None))),
        ("aiortc", "aiortc.rtp.RtpPacket", callable(getattr(rtp.RtpPacket, "serialize", None))),
    ]


def check() -> None:
    """Nothing when every adapted internal is there; :class:`ShimError` naming those that
    are not, with the installed versions of their packages."""
    missing = [(package, target) for package, target, there in _targets() if not there]
    if missing:
        versions = {p: metadata.version(p) for p, _ in missing}
        names = "; ".join(f"{t} (not in {p} {versions[p]})" for p, t in missing)
        raise ShimError(
            f"this aiortc/aioice lacks what telestitch adapts: {names}. Install the locked "
            "versions (requirements/runtime.lock), or update server/aiortc_shim.py"
        )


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


#: libvpx options over aiortc's (which has cpu-used -6, noise-sensitivity 4).
VP8_OPTIONS = {"cpu-used": "-8", "noise-sensitivity": "0"}


class _WithExtraOptions:
    """An aiortc encoder whose PyAV context, which aiortc creates itself (again after a size
    or bitrate change), always gets :meth:`extra_options` on top of aiortc's; aiortc's
    encoders keep that context in ``codec``."""

    def extra_options(self) -> dict[str, str]:
        raise NotImplementedError

    @property
    def codec(self) -> Any:
        return self._context

    @codec.setter
    def codec(self, context: Any) -> None:
        self._context = None if context is None else _WithOptions(context, self.extra_options())


class PresetH264Encoder(_WithExtraOptions, h264.H264Encoder):
    """aiortc's H.264 encoder with libx264 at ``preset``."""

    preset = "superfast"

    def extra_options(self) -> dict[str, str]:
        return {"preset": self.preset}


class FastVp8Encoder(_WithExtraOptions, vpx.Vp8Encoder):
    """aiortc's VP8 encoder (libvpx realtime, CBR) without the temporal denoiser and one
    speed step faster: on stitched FDF video (610x720 of pano_level, 2.5 Mbit/s) that is
    19-31 % less CPU a frame, at 0.2-0.4 dB more PSNR with sensor noise of sigma 0-3 grey
    levels and 0.1 dB less at sigma 8 (``telestitch bench encode``, 2026-12-24)."""

    def extra_options(self) -> dict[str, str]:
        return dict(VP8_OPTIONS)


def configure_encoders(bitrate: int, max_bitrate: int, h264_preset: str) -> None:
    """Set aiortc's start and largest bitrates (bit/s) and make its senders encode H.264
    with :class:`PresetH264Encoder` at ``h264_preset`` and VP8 with :class:`FastVp8Encoder`."""
    for module in (vpx, h264):
        module.DEFAULT_BITRATE = bitrate
        module.MAX_BITRATE = max_bitrate
        module.MIN_BITRATE = min(module.MIN_BITRATE, bitrate)
    PresetH264Encoder.preset = h264_preset

    from aiortc import rtcrtpsender

    original = getattr(rtcrtpsender.get_encoder, "__wrapped__", rtcrtpsender.get_encoder)

    def get_encoder(codec):
        mime = codec.mimeType.lower()
        if mime == "video/h264":
            return PresetH264Encoder()
        if mime == "video/vp8":
            return FastVp8Encoder()
        return original(codec)

    get_encoder.__wrapped__ = original
    rtcrtpsender.get_encoder = get_encoder


PLAYOUT_DELAY_URI = "http://www.webrtc.org/experiments/rtp-hdrext/playout-delay"
#: The extension's 3 bytes: 12-bit minimum and maximum delay in 10 ms units, both 0.
ZERO_PLAYOUT_DELAY = b"\x00\x00\x00"


class PlayoutDelayMap(rtp.HeaderExtensionsMap):
    """aiortc's RTP header extension map, writing the playout-delay extension (min = max = 0)
    on every packet once the negotiation gave it an id."""

    def __init__(self) -> None:
        super().__init__()
        self.playout_delay_id: int | None = None

    def configure(self, parameters) -> None:
        super().configure(parameters)
        ids = [e.id for e in parameters.headerExtensions if e.uri == PLAYOUT_DELAY_URI]
        self.playout_delay_id = ids[0] if ids else None

    def set(self, values) -> tuple[int, bytes]:
        profile, value = super().set(values)
        if self.playout_delay_id is None:
            return profile, value
        extensions = rtp.unpack_header_extensions(profile, value) if value else []
        extensions.append((self.playout_delay_id, ZERO_PLAYOUT_DELAY))
        return rtp.pack_header_extensions(extensions)


def answer_with_playout_delay() -> None:
    """Let aiortc accept the browser's offer of the playout-delay extension."""
    from aiortc import codecs

    video = codecs.HEADER_EXTENSIONS["video"]
    if all(e.uri != PLAYOUT_DELAY_URI for e in video):
        free = max(e.id for e in video) + 1
        video.append(RTCRtpHeaderExtensionParameters(id=free, uri=PLAYOUT_DELAY_URI))


def zero_playout_delay(sender: RTCRtpSender) -> bool:
    """Give ``sender`` a :class:`PlayoutDelayMap` (False if this aiortc has no such map)."""
    attribute = "_RTCRtpSender__rtp_header_extensions_map"
    if not isinstance(getattr(sender, attribute, None), rtp.HeaderExtensionsMap):
        return False
    setattr(sender, attribute, PlayoutDelayMap())
    return True


def estimated_bitrate(sender: RTCRtpSender) -> int | None:
    """The bitrate (bit/s) the browser's last REMB gave ``sender`` (its encoder's target;
    None until it packed a first frame)."""
    return getattr(getattr(sender, SENDER_ENCODER, None), "target_bitrate", None)


def report_capture_time(sender: RTCRtpSender | None, captured: float | None) -> None:
    """Date ``sender``'s next RTCP sender reports from ``captured`` (s, ``time.time()``), the
    capture time of the frame it sent last, rather than from when it sent it. Called by a
    track as its sender asks for the next frame: the last one is then sent."""
    if sender is not None and captured is not None:
        setattr(sender, SENDER_RTP_TIME, captured - time.time() + time.monotonic())


def pass_keyframe_requests() -> None:
    """A sender's PLI / FIR also goes to its track's ``keyframe_wanted()``, if it has one."""
    original = getattr(RTCRtpSender._send_keyframe, "__wrapped__", RTCRtpSender._send_keyframe)

    def _send_keyframe(self: RTCRtpSender) -> None:
        original(self)
        wanted = getattr(self.track, "keyframe_wanted", None)
        if wanted is not None:
            wanted()

    _send_keyframe.__wrapped__ = original  # type: ignore[attr-defined]
    RTCRtpSender._send_keyframe = _send_keyframe  # type: ignore[method-assign]


def offer_host_addresses(addresses: list[str]) -> None:
    """Make aioice offer only ``addresses`` as host candidates (e.g. 127.0.0.1)."""
    import aioice.ice

    if not addresses:
        return
    chosen = list(addresses)

    def get_host_addresses(use_ipv4: bool, use_ipv6: bool) -> list[str]:
        return [a for a in chosen if (":" in a and use_ipv6) or (":" not in a and use_ipv4)]

    aioice.ice.get_host_addresses = get_host_addresses
