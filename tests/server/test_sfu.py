"""The SFU stream (server/sfu.py) without the SFU: the RTP that the publisher sends to a UDP
socket is one stream (one SSRC, the settings' payload type, consecutive sequence numbers, a
marker on each frame's last packet, timestamps on the capture clock) whose VP8 payloads,
depayloaded as any receiver would, decode from the first one on. test_janus.py plays it
through a real Janus."""

from __future__ import annotations

import asyncio
import itertools
import socket

import av
import pytest
from aiortc.codecs import vpx
from aiortc.rtp import RtpPacket

from server.encoding import CodecStream, FrameClock
from server.settings import SettingsError, load_settings
from server.sfu import SfuPublisher, rtp_target, sfu_codec
from server.webrtc import FrameHub

from .test_encoding import _frames, _publish


async def _sent(frames, payload_type: int) -> list[RtpPacket]:
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    receiver.bind(("127.0.0.1", 0))
    receiver.setblocking(False)
    hub = FrameHub()
    stream = CodecStream(sfu_codec("VP8", payload_type), hub.next, FrameClock())
    stream.start()
    publisher = SfuPublisher(stream, receiver.getsockname(), payload_type)
    publisher.start()
    await asyncio.sleep(0.05)  # its socket open and subscribed
    await _publish(hub, frames)
    await asyncio.sleep(0.3)
    publisher.close()
    stream.close()
    packets = []
    while True:
        try:
            packets.append(RtpPacket.parse(receiver.recv(65536)))
        except BlockingIOError:
            break
    receiver.close()
    assert len(packets) == publisher.packets
    return packets


def test_the_publisher_sends_one_decodable_rtp_stream(carpark):
    frames = _frames(carpark[0], 45)
    for frame in frames:
        frame.captured = 1_700_000_000.0 + frame.seq / 30.0
    packets = asyncio.run(_sent(frames, 111))
    assert len({p.ssrc for p in packets}) == 1 and {p.payload_type for p in packets} == {111}
    assert all(
        (b.sequence_number - a.sequence_number) % 65536 == 1 for a, b in itertools.pairwise(packets)
    )
    by_frame = [list(g) for _, g in itertools.groupby(packets, key=lambda p: p.timestamp)]
    assert len(by_frame) >= 40
    assert all(g[-1].marker and not any(p.marker for p in g[:-1]) for g in by_frame)
    # A whole number of frame periods (a busy encoder skips to the newest frame), to a tick.
    steps = [(b[0].timestamp - a[0].timestamp) % 2**32 for a, b in itertools.pairwise(by_frame)]
    assert all(s >= 2999 and abs(s - 3000 * round(s / 3000)) <= 1 for s in steps), steps
    decoder = av.CodecContext.create("vp8", "r")
    decoded = 0
    for group in by_frame:
        data = b"".join(vpx.vp8_depayload(p.payload) for p in group)
        decoded += len(decoder.decode(av.Packet(data)))
    assert decoded == len(by_frame)


@pytest.mark.parametrize("bad", ["janus.example.org", "janus.example.org:0", ":5004", "h:x"])
def test_a_malformed_sfu_address_is_refused(bad):
    with pytest.raises(ValueError, match="is not HOST:PORT"):
        rtp_target(bad)
    with pytest.raises(SettingsError, match="sfu_rtp"):
        load_settings(sfu_rtp=bad)


def test_sfu_addresses():
    assert rtp_target("janus.example.org:5004") == ("janus.example.org", 5004)
    assert rtp_target("[::1]:5004") == ("::1", 5004)
