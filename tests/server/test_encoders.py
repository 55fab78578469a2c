"""The encoders aiortc's senders use (server/aiortc_shim.py): H.264 at the configured x264 preset
(aiortc alone leaves x264 at "medium"), VP8 as aiortc makes it but faster. Real libx264 and
libvpx through PyAV: x264 writes the settings it encodes with into the stream (an SEI
message), which is what these tests read; libvpx does not, so the VP8 test reads the options
its context was opened with and decodes what it made."""

from __future__ import annotations

import fractions
import re

import av
import cv2
import numpy as np
import pytest
from aiortc import rtcrtpsender
from aiortc.codecs import h264, vpx
from aiortc.rtcrtpparameters import RTCRtpCodecParameters

from bench.encode import sent
from server import aiortc_shim
from server.settings import Settings

H264 = RTCRtpCodecParameters(mimeType="video/H264", clockRate=90000, payloadType=102)
VP8 = RTCRtpCodecParameters(mimeType="video/VP8", clockRate=90000, payloadType=96)


@pytest.fixture
def configure():
    yield aiortc_shim.configure_encoders
    s = Settings()
    aiortc_shim.configure_encoders(s.bitrate, s.max_bitrate, s.h264_preset)


def _x264_settings(encoder, image, frames: int = 3) -> dict[str, str]:
    """x264's own record of its settings, from the SEI of the stream ``encoder`` makes."""
    stream = b""
    for i in range(frames):
        frame = av.VideoFrame.from_ndarray(image, format="bgr24")
        frame.pts, frame.time_base = i * 3000, fractions.Fraction(1, 90000)
        payloads, _ = encoder.encode(frame)
        stream += b"".join(payloads)
    found = re.search(rb"options: ([ -~]+)", stream)
    assert found, "no x264 settings in the stream"
    return dict(kv.split("=", 1) for kv in found.group(1).decode().split() if "=" in kv)


@pytest.mark.parametrize(
    ("preset", "me", "subme"), [("superfast", "dia", "1"), ("medium", "hex", "7")]
)
def test_h264_is_encoded_at_the_configured_preset(configure, carpark, preset, me, subme):
    configure(2_000_000, 4_000_000, preset)
    encoder = rtcrtpsender.get_encoder(H264)
    assert isinstance(encoder, aiortc_shim.PresetH264Encoder)
    settings = _x264_settings(encoder, carpark[0][:480, :640])
    assert (settings["me"], settings["subme"]) == (me, subme)
    # aiortc's own options are still there: real-time, no B-frames (Baseline).
    assert settings["bframes"] == "0" and settings["sliced_threads"] == "1"


def test_bitrates_are_aiortc_s_and_configured_once(configure):
    configure(1_500_000, 3_000_000, "veryfast")
    assert (h264.DEFAULT_BITRATE, h264.MAX_BITRATE) == (1_500_000, 3_000_000)
    assert (vpx.DEFAULT_BITRATE, vpx.MAX_BITRATE) == (1_500_000, 3_000_000)
    assert type(rtcrtpsender.get_encoder(VP8)) is aiortc_shim.FastVp8Encoder
    # Configuring twice wraps aiortc's function once, not the wrapper.
    configure(1_500_000, 3_000_000, "ultrafast")
    assert rtcrtpsender.get_encoder.__wrapped__.__module__ == "aiortc.codecs"


def _vp8_stream(encoder, image, frames: int = 6) -> tuple[list[bytes], list[av.VideoFrame]]:
    """The encoded frames ``encoder`` makes of 640x480 views of ``image`` panning right by 2 px
    a frame (depayloaded; ``bench encode``'s sender loop), and libvpx's decoding of them."""
    decoder = av.CodecContext.create("libvpx", "r")
    wide = cv2.resize(image, (640 + 2 * frames, 480))
    views = [np.ascontiguousarray(wide[:, 2 * i : 2 * i + 640]) for i in range(frames)]
    encoded = [data for data, _ in sent(encoder, views)]
    decoded = [f for data in encoded for f in decoder.decode(av.Packet(data))]
    return encoded, decoded


def test_vp8_is_encoded_without_the_denoiser_one_speed_step_faster(configure, carpark):
    configure(2_000_000, 4_000_000, "superfast")
    encoder = rtcrtpsender.get_encoder(VP8)
    ours, decoded = _vp8_stream(encoder, carpark[0])
    assert [(f.width, f.height) for f in decoded] == [(640, 480)] * 6
    # PyAV keeps only the options the codec did not take: libvpx took ours...
    assert not {"cpu-used", "noise-sensitivity"} & set(encoder.codec.options)
    # ... and encodes otherwise than with aiortc's own (cpu-used -6, noise-sensitivity 4).
    stock, _ = _vp8_stream(vpx.Vp8Encoder(), carpark[0])
    assert ours != stock
    assert aiortc_shim.VP8_OPTIONS == {"cpu-used": "-8", "noise-sensitivity": "0"}


def test_bench_encode_prints_both_encoders(configure, capsys):
    """``telestitch bench encode`` on a short run: a row per encoder, each stream decodable
    to a PSNR in the range of a 2.5 Mbit/s stream (speed is the benchmark's, not checked)."""
    from server.cli import main

    assert main(["bench", "encode", "--frames", "36", "--runs", "1", "--noise", "3"]) == 0
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()]
    rows = {r[1].strip(): r for r in rows if len(r) == 5 and r[0].strip() == "3"}
    assert set(rows) == {"telestitch", "aiortc"}
    for row in rows.values():
        ms, mbps, psnr = (float(x) for x in row[2:])
        assert ms > 0 and 1.0 < mbps < 4.0 and 25.0 < psnr < 50.0, row
