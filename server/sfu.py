"""The FDF video published once to an SFU (``sfu_rtp``), for audiences larger than the robot's
uplink can serve: plain RTP to a Janus streaming mountpoint of type ``rtp`` (README, "Many
viewers: Janus"), which then serves every viewer itself.

The stream is the shared encoder's (``server.encoding``): the publisher is one more viewer of
its codec's :class:`~server.encoding.CodecStream`, so the robot encodes nothing extra for it,
and aiortc's own packetiser (the codec's ``pack``, as a sender packs an encoded packet) cuts
each frame into RTP payloads. An RTP mountpoint cannot ask its source for a keyframe, so the
publisher asks the shared encoder for one every ``KEYFRAME_EVERY_S``: a new Janus viewer's
picture starts within that.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time
from urllib.parse import urlsplit

from aiortc import RTCRtpCodecParameters
from aiortc.codecs import get_encoder
from aiortc.rtp import RtpPacket

from .encoding import CodecStream, ViewerTrack

log = logging.getLogger(__name__)

#: How often the SFU stream carries a keyframe (a new Janus viewer waits for the next one).
KEYFRAME_EVERY_S = 2.0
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


class SfuPublisher:
    """Sends ``stream``'s encoded frames as one RTP stream to ``target`` while it runs."""

    def __init__(self, stream: CodecStream, target: tuple[str, int], payload_type: int) -> None:
        self.stream = stream
        self.target = target
        self.payload_type = payload_type
        self.ssrc = random.getrandbits(32)
        self.packets = 0
        self.frames = 0
        self._sequence = random.getrandbits(16)
        self._timestamp_offset = random.getrandbits(32)
        self._packer = get_encoder(stream.codec)  # only its pack(): aiortc's packetiser
        self._track = ViewerTrack()
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    def _packets(self, payloads: list[bytes], timestamp: int) -> list[bytes]:
        out = []
        for i, payload in enumerate(payloads):
            packet = RtpPacket(
                payload_type=self.payload_type,
                marker=int(i == len(payloads) - 1),  # the frame's last packet
                sequence_number=self._sequence,
                timestamp=(timestamp + self._timestamp_offset) & 0xFFFFFFFF,
                ssrc=self.ssrc,
                payload=payload,
            )
            self._sequence = (self._sequence + 1) & 0xFFFF
            out.append(packet.serialize())
        return out

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=self.target
        )
        host, port = self.target
        log.info("publishing the %s video to the SFU at %s:%d (RTP)", self.stream.name, host, port)
        self._track.use(self.stream)
        last_keyframe = time.monotonic()
        try:
            while True:
                packet = await self._track.recv()
                if time.monotonic() - last_keyframe >= KEYFRAME_EVERY_S:
                    self.stream.request_keyframe()
                    last_keyframe = time.monotonic()
                payloads, timestamp = self._packer.pack(packet)
                for data in self._packets(payloads, timestamp):
                    transport.sendto(data)
                    self.packets += 1
                self.frames += 1
        finally:
            transport.close()

    def close(self) -> None:
        self._track.stop()
        if self._task is not None:
            self._task.cancel()
