"""WebRTC: offer/answer signalling and one peer connection per viewer, fed by one encoder
per codec (``server.encoding``).

- The server answers as DTLS *server*: aiortc 1.16 with cryptography 51 never completes the
  handshake as DTLS client with Chromium (docs/design.md, known pitfalls), so the offer's
  ``a=setup:actpass`` is read as ``active`` (the browser is the DTLS client).
- Each stitched frame is encoded once per codec, whatever the number of viewers; each viewer
  only ever gets the newest frame: stale frames are dropped, never queued.
- Zero playout delay (``Settings.zero_playout_delay``): every RTP packet carries the
  playout-delay header extension with min = max = 0, which Chromium takes as "render at
  once": no jitter buffer, so lower latency and no frame held back and then shown in the
  same display refresh as the next one. aiortc does
  not know this extension: it is added to the extensions aiortc answers with, and each
  sender's extension map writes it.
- Audio and the driver's camera (``server.uplink``): each page also gets the robot's
  microphone, and the driver's page may send its voice and camera; a robot screen's page
  (``show="face"``) gets the driver's camera instead of the FDF video.
- The encoders do no conversion: the frame was stitched, converted to I420 and wrapped in an
  ``av.VideoFrame`` by the stitching worker and its feeder thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import time
import uuid
from collections import Counter, OrderedDict
from typing import Any

from aiortc import (
    RTCConfiguration,
    RTCIceServer,
    RTCIceTransportPolicy,
    RTCPeerConnection,
    RTCRtpCodecParameters,
    RTCRtpSender,
    RTCSessionDescription,
)
from aiortc import sdp as aiortc_sdp

from . import aiortc_shim, turn
from .control.access import Refused
from .encoding import CodecStream, FrameClock, ViewerTrack
from .settings import Settings
from .sfu import SfuPublisher, rtp_target, sfu_codec
from .uplink import FaceTrack, Uplink, UplinkRequest
from .worker import OutputFrame

log = logging.getLogger(__name__)

MAX_SDP_BYTES = 64 * 1024
#: A connected viewer whose browser sent no RTCP report for this long has gone (closed tab,
#: lost network): it is dropped, so that its encoder stops (ICE alone takes ~30 s to notice).
SILENT_VIEWER_S = 6.0
#: A viewer that does not connect within this time is dropped (the watchdog looks every
#: ``WATCH_S``: gone within 10 s). A browser on a LAN connects in well under a second.
CONNECT_TIMEOUT_S = 9.0
WATCH_S = 1.0
#: Offers one address may make in a burst (then ``offers_per_s``).
OFFER_BURST = 4.0
#: Addresses whose offer rate is remembered (the oldest forgotten first).
TRACKED_ADDRESSES = 4096


class OfferError(ValueError):
    """A malformed or unusable offer (answered with HTTP 400 and this reason)."""


class FrameHub:
    """The newest FDF frame, on the event loop: published from the feeder thread through
    ``loop.call_soon_threadsafe(hub.publish, frame)``."""

    def __init__(self) -> None:
        self.latest: OutputFrame | None = None
        self._event = asyncio.Event()

    def publish(self, frame: OutputFrame) -> None:
        self.latest = frame
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def next(self, after_seq: int) -> OutputFrame:
        """The newest frame with ``seq > after_seq`` (waits for one)."""
        while self.latest is None or self.latest.seq <= after_seq:
            await self._event.wait()
        return self.latest


def force_dtls_server(sdp: str) -> str:
    """The offer with ``a=setup:actpass`` read as ``a=setup:active``, so that our answer takes
    the DTLS server role (``passive``)."""
    return re.sub(r"(?m)^a=setup:actpass\r?$", "a=setup:active\r", sdp)


def check_offer(sdp: Any, kind: Any) -> str:
    """The offer's SDP if it is one we can answer; :class:`OfferError` naming why not."""
    if kind != "offer":
        raise OfferError(f"type must be 'offer', got {kind!r}")
    if not isinstance(sdp, str) or not sdp.strip():
        raise OfferError("sdp must be a non-empty string")
    if len(sdp) > MAX_SDP_BYTES:
        raise OfferError(f"sdp is over {MAX_SDP_BYTES} bytes")
    if not sdp.lstrip().startswith("v=0"):
        raise OfferError("sdp does not start with 'v=0': not a session description")
    if not re.search(r"(?m)^m=video ", sdp):
        raise OfferError("the offer has no video section: add a recvonly video transceiver")
    if not re.search(r"(?m)^a=fingerprint:", sdp):
        raise OfferError("the offer has no DTLS fingerprint")
    return sdp.replace("\r\n", "\n").replace("\n", "\r\n")


async def _last_report(pc: RTCPeerConnection) -> float:
    """When the browser last sent an RTCP receiver report (0 if never)."""
    last = 0.0
    for stats in (await pc.getStats()).values():
        if stats.type == "remote-inbound-rtp":
            last = max(last, stats.timestamp.timestamp())
    return last


def answered_codec(answer_sdp: str) -> RTCRtpCodecParameters:
    """The codec our answer sends the video in (the first of its video section)."""
    media = [m for m in aiortc_sdp.SessionDescription.parse(answer_sdp).media if m.kind == "video"]
    codecs = [c for c in media[0].rtp.codecs if c.mimeType.lower() != "video/rtx"] if media else []
    if not codecs:
        raise OfferError("no video codec in common with this offer")
    return codecs[0]


class Viewer:
    def __init__(self, pc: RTCPeerConnection, track: ViewerTrack, address: str) -> None:
        self.id = uuid.uuid4().hex[:8]
        self.pc = pc
        self.track = track
        self.address = address
        self.created = time.time()
        self.connected_at: float | None = None


class WebRTCServer:
    """Answers offers; keeps one peer connection per viewer."""

    def __init__(
        self, settings: Settings, hub: FrameHub, on_frame: Any = None, uplink: Uplink | None = None
    ) -> None:
        self.settings = settings
        self.hub = hub
        self.on_frame = on_frame
        self.uplink = uplink
        self.clock = FrameClock()
        self.streams: dict[str, CodecStream] = {}  # by codec (mime type, lower case)
        self.viewers: dict[str, Viewer] = {}
        self._offers: OrderedDict[str, tuple[float, float]] = OrderedDict()  # allowance, when
        self._watchdog: asyncio.Task | None = None
        self.sfu: SfuPublisher | None = None
        aiortc_shim.check()
        aiortc_shim.offer_host_addresses(settings.ice_host_addresses)
        aiortc_shim.configure_encoders(settings.bitrate, settings.max_bitrate, settings.h264_preset)
        aiortc_shim.pass_keyframe_requests()
        if settings.zero_playout_delay:
            aiortc_shim.answer_with_playout_delay()

    def start(self) -> None:
        self._watchdog = asyncio.get_running_loop().create_task(self._watch())
        s = self.settings
        if s.sfu_rtp is not None:  # one more viewer of the shared encoder: the SFU
            stream = self._stream(sfu_codec(s.sfu_codec, s.sfu_payload_type))
            self.sfu = SfuPublisher(stream, rtp_target(s.sfu_rtp), s.sfu_payload_type)
            self.sfu.start()

    async def _watch(self) -> None:
        while True:
            await asyncio.sleep(WATCH_S)
            now = time.time()
            for viewer in list(self.viewers.values()):
                try:
                    if viewer.connected_at is None:
                        if now - viewer.created > CONNECT_TIMEOUT_S:
                            log.info("viewer %s never connected: dropped", viewer.id)
                            await self._drop(viewer)
                        continue
                    last = max(viewer.connected_at, await _last_report(viewer.pc))
                    if now - last > SILENT_VIEWER_S:
                        log.info("viewer %s silent for %.0f s: dropped", viewer.id, now - last)
                        await self._drop(viewer)
                except Exception:  # never let one viewer stop the watchdog
                    log.exception("viewer watchdog")

    def _configuration(self) -> RTCConfiguration:
        """A peer connection's ICE servers, with TURN credentials minted for it (they expire),
        and the settings' ICE transport policy (relay: only through the TURN server)."""
        servers = [RTCIceServer(**s) for s in turn.ice_servers(self.settings, turn.ROBOT)]
        return RTCConfiguration(
            iceServers=servers or None,
            iceTransportPolicy=RTCIceTransportPolicy(self.settings.ice_transport_policy),
        )

    def _codecs(self) -> list:
        available = RTCRtpSender.getCapabilities("video").codecs
        chosen = []
        for name in self.settings.codecs:
            chosen += [c for c in available if c.mimeType.lower() == f"video/{name.lower()}"]
        return chosen + [c for c in available if c.mimeType.lower() == "video/rtx"]

    def _stream(self, codec: RTCRtpCodecParameters) -> CodecStream:
        """The shared encoder of ``codec``, started with its first viewer."""
        key = codec.mimeType.lower()
        if key not in self.streams:
            self.streams[key] = CodecStream(codec, self.hub.next, self.clock, self.on_frame)
            self.streams[key].start()
        return self.streams[key]

    def encoders(self) -> dict[str, int]:
        """The viewers of each codec's one encoder."""
        return {stream.name: stream.viewers for stream in self.streams.values()}

    @property
    def connected(self) -> int:
        return sum(1 for v in self.viewers.values() if v.pc.connectionState == "connected")

    def _admit(self, address: str) -> None:
        """:class:`Refused` (429) when ``address`` made too many offers: each one costs a peer
        connection's sockets, an encoder and event-loop time."""
        s = self.settings
        now = time.monotonic()
        allowance, then = self._offers.pop(address, (OFFER_BURST, now))
        allowance = min(OFFER_BURST, allowance + (now - then) * s.offers_per_s)
        if allowance < 1.0:
            self._offers[address] = (allowance, now)
            wait = (1.0 - allowance) / s.offers_per_s
            raise Refused(429, "rate", f"too many offers: try again in {wait:.1f} s", wait)
        self._offers[address] = (allowance - 1.0, now)
        while len(self._offers) > TRACKED_ADDRESSES:
            self._offers.popitem(last=False)

    def _check_room(self, address: str) -> None:
        """:class:`Refused` (503) when as many viewers as allowed are there, in all or from
        ``address`` (those still connecting count)."""
        s = self.settings
        per_address = Counter(v.address for v in self.viewers.values())
        if len(self.viewers) >= s.max_peers:
            raise Refused(503, "full", f"{s.max_peers} viewers are connected: no more", 5.0)
        if per_address[address] >= s.max_peers_per_address:
            why = f"{s.max_peers_per_address} viewers are connected from {address}: no more"
            raise Refused(503, "full", why, 5.0)

    async def answer(
        self, sdp: Any, kind: Any, address: str = "local", request: UplinkRequest | None = None
    ) -> dict[str, Any]:
        """The answer to a page's offer; ``request`` says what the page is (its control
        connection, its operator's name, what it shows: ``server.uplink``)."""
        request = request or UplinkRequest()
        face = request.show == "face" and self.uplink is not None
        sdp = force_dtls_server(check_offer(sdp, kind))
        # Only what costs counts: a malformed offer is refused as cheaply as it was checked.
        self._admit(address)
        self._check_room(address)  # and the viewer counted before the first await
        pc = RTCPeerConnection(self._configuration())
        track = ViewerTrack()
        viewer = Viewer(pc, track, address)
        self.viewers[viewer.id] = viewer

        @pc.on("connectionstatechange")
        async def _changed() -> None:
            log.info("viewer %s: %s", viewer.id, pc.connectionState)
            if pc.connectionState == "connected" and viewer.connected_at is None:
                viewer.connected_at = time.time()
            if pc.connectionState in ("failed", "closed"):
                await self._drop(viewer)

        try:
            # The transceiver exists before the offer is applied: aiortc settles the codecs
            # while applying it, from the transceiver's preferences.
            shown = FaceTrack(self.uplink.face) if face else track
            transceiver = pc.addTransceiver(shown, direction="sendonly")
            transceiver.setCodecPreferences(self._codecs())
            if self.settings.zero_playout_delay and not aiortc_shim.zero_playout_delay(
                transceiver.sender
            ):
                log.warning("this aiortc has no header extension map: zero playout delay is off")
            peer = self.uplink.prepare(pc, viewer.id, request, address) if self.uplink else None
            await pc.setRemoteDescription(RTCSessionDescription(sdp=sdp, type="offer"))
            if transceiver.mid is None:
                raise OfferError("the offer has no video section")
            sends = await self.uplink.settle(pc, peer) if self.uplink and peer else None
            answer = await pc.createAnswer()
            await pc.setLocalDescription(answer)
            if not face:
                codec = answered_codec(pc.localDescription.sdp)
                track.use(self._stream(codec), transceiver.sender)
        except OfferError:
            await self._drop(viewer)
            raise
        except Exception as exc:  # aiortc's parser and negotiation errors
            await self._drop(viewer)
            raise OfferError(f"cannot answer this offer: {type(exc).__name__}: {exc}") from None
        desc = pc.localDescription
        return {"sdp": desc.sdp, "type": desc.type, "viewer": viewer.id, "uplink": sends}

    async def _drop(self, viewer: Viewer) -> None:
        if self.viewers.pop(viewer.id, None) is None:
            return
        if self.uplink is not None:
            self.uplink.leave(viewer.id)
        with contextlib.suppress(Exception):
            viewer.track.stop()
        with contextlib.suppress(Exception):
            await viewer.pc.close()

    async def close(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
        if self.sfu is not None:
            self.sfu.close()
        await asyncio.gather(*(self._drop(v) for v in list(self.viewers.values())))
        for stream in self.streams.values():
            stream.close()

    def status(self) -> dict[str, Any]:
        return {
            "viewers": self.connected,
            "peers": {v.id: v.pc.connectionState for v in self.viewers.values()},
        }
