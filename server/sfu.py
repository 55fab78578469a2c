"""The FDF video published once to an SFU (``sfu_rtp``), for audiences larger than the robot's
uplink can serve: plain RTP to a Janus streaming mountpoint of type ``rtp`` (README, "Many
viewers: Janus"), which then serves every viewer itself.

The stream is the shared encoder's (``server.encoding``): the publisher is one more viewer of
its codec's :class:`~server.encoding.CodecStream`, so the robot encodes nothing extra for it,
and aiortc's own packetiser (the codec's ``pack``, as a sender packs an encoded packet) cuts
each frame into RTP payloads.

A new Janus viewer's picture starts at a keyframe. RTCP goes to the RTP port + 1 (RFC 3550's
pair; the mountpoint's ``videortcpport``): a sender report every ``REPORT_EVERY_S`` tells
Janus where its source is, and the PLI or FIR Janus sends back when a viewer joins or loses
the picture asks the shared encoder for a keyframe (which it grants at most about once a
second). A mountpoint without an RTCP port never asks, so the publisher also asks for one
every ``KEYFRAME_EVERY_S``.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time
from urllib.parse import urlsplit

from aiortc import RTCRtpCodecParameters
from aiortc.codecs import get_encoder
from aiortc.rtp import (
    RTCP_PSFB_FIR,
    RTCP_PSFB_PLI,
    RtcpPacket,
    RtcpPsfbPacket,
    RtcpSenderInfo,
    RtcpSrPacket,
    RtpPacket,
)

from .encoding import CodecStream, ViewerTrack

log = logging.getLogger(__name__)

#: How often the SFU stream carries a keyframe unasked (for a mountpoint without RTCP).
KEYFRAME_EVERY_S = 2.0
#: How often a sender report goes to the SFU's RTCP port (s).
REPORT_EVERY_S = 1.0
#: Seconds from the NTP epoch (1900) to the Unix epoch (1970).
NTP_UNIX_OFFSET_S = 2_208_988_800
#: The RTP parameters of each codec as a Janus mountpoint describes them (videofmtp).
CODECS = {
    "VP8": ("video/VP8", {}),
    "H264": ("video/H264", {"packetization-mode": "1", "profile-level-id": "42e01f"}),
}


def rtp_target(text: str) -> tuple[str, int]:
    """(host, port) of ``HOST:PORT`` (``[v6]:PORT`` for IPv6); ValueError naming the fault."""
    parts = urlsplit(f"//{text.strip()}")
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None or not 0 < port < 65536:
        raise ValueError(f"{text!r} is not HOST:PORT (the SFU's RTP video port)")
    return parts.hostname, port


def sfu_codec(name: str, payload_type: int) -> RTCRtpCodecParameters:
    mime, parameters = CODECS[name]
    return RTCRtpCodecParameters(
        mimeType=mime, clockRate=90000, payloadType=payload_type, parameters=dict(parameters)
    )


class _Feedback(asyncio.DatagramProtocol):
    """The SFU's RTCP: each PLI or FIR calls ``on_keyframe_request``; anything else (receiver
    reports, REMB, a malformed datagram) is ignored."""

    def __init__(self, on_keyframe_request) -> None:
        self.on_keyframe_request = on_keyframe_request

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        try:
            packets = RtcpPacket.parse(data)
        except ValueError:
            return
        if any(
            isinstance(p, RtcpPsfbPacket) and p.fmt in (RTCP_PSFB_PLI, RTCP_PSFB_FIR)
            for p in packets
        ):
            self.on_keyframe_request()

    def error_received(self, exc: Exception) -> None:
        pass  # no RTCP port there (ICMP port unreachable): the periodic keyframes serve


class SfuPublisher:
    """Sends ``stream``'s encoded frames as one RTP stream to ``target`` while it runs."""

    def __init__(self, stream: CodecStream, target: tuple[str, int], payload_type: int) -> None:
        self.stream = stream
        self.target = target
        self.payload_type = payload_type
        self.ssrc = random.getrandbits(32)
        self.packets = 0
        self.frames = 0
        self.octets = 0
        self.keyframe_requests = 0  # PLI and FIR from the SFU
        self._last_timestamp = 0
        self._sequence = random.getrandbits(16)
        self._timestamp_offset = random.getrandbits(32)
        self._packer = get_encoder(stream.codec)  # only its pack(): aiortc's packetiser
        self._track = ViewerTrack()
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    def _packets(self, payloads: list[bytes], timestamp: int) -> list[bytes]:
        out = []
        self._last_timestamp = (timestamp + self._timestamp_offset) & 0xFFFFFFFF
        for i, payload in enumerate(payloads):
            packet = RtpPacket(
                payload_type=self.payload_type,
                marker=int(i == len(payloads) - 1),  # the frame's last packet
                sequence_number=self._sequence,
                timestamp=self._last_timestamp,
                ssrc=self.ssrc,
                payload=payload,
            )
            self._sequence = (self._sequence + 1) & 0xFFFF
            out.append(packet.serialize())
            self.octets += len(payload)
        return out

    def _sender_report(self) -> bytes:
        """RFC 3550 sender report: now on the NTP clock, the last packet's RTP timestamp."""
        ntp = time.time() + NTP_UNIX_OFFSET_S
        info = RtcpSenderInfo(
            ntp_timestamp=(int(ntp) << 32) | int((ntp % 1.0) * (1 << 32)),
            rtp_timestamp=self._last_timestamp,
            packet_count=self.packets & 0xFFFFFFFF,
            octet_count=self.octets & 0xFFFFFFFF,
        )
        return bytes(RtcpSrPacket(ssrc=self.ssrc, sender_info=info))

    def _keyframe_requested(self) -> None:
        self.keyframe_requests += 1
        self.stream.request_keyframe()

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=self.target
        )
        host, port = self.target
        rtcp, _ = await loop.create_datagram_endpoint(
            lambda: _Feedback(self._keyframe_requested), remote_addr=(host, port + 1)
        )
        log.info("publishing the %s video to the SFU at %s:%d (RTP)", self.stream.name, host, port)
        self._track.use(self.stream)
        last_keyframe = last_report = 0.0
        try:
            while True:
                packet = await self._track.recv()
                now = time.monotonic()
                if now - last_keyframe >= KEYFRAME_EVERY_S:
                    self.stream.request_keyframe()
                    last_keyframe = now
                payloads, timestamp = self._packer.pack(packet)
                for data in self._packets(payloads, timestamp):
                    transport.sendto(data)
                    self.packets += 1
                self.frames += 1
                if now - last_report >= REPORT_EVERY_S:
                    rtcp.sendto(self._sender_report())
                    last_report = now
        finally:
            transport.close()
            rtcp.close()

    def status(self) -> dict[str, int]:
        """Frames and packets sent, and the keyframes the SFU asked for (PLI, FIR)."""
        return {
            "frames": self.frames,
            "packets": self.packets,
            "keyframe_requests": self.keyframe_requests,
        }

    def close(self) -> None:
        self._track.stop()
        if self._task is not None:
            self._task.cancel()
