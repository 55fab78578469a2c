"""Audio without a browser (issue 17): the settings, the demo sound, levels and ducking, the
microphone (real threads, real Opus, a real WAV on disk), a dead microphone, and the file
speaker's timeline. The browser tests are in test_audio_browser.py."""

from __future__ import annotations

import time
import wave
from pathlib import Path

import av
import numpy as np
import pytest

from server.audio import (
    DUCK_HOLD_S,
    FRAME_SAMPLES,
    SAMPLE_RATE,
    SILENCE_DBFS,
    Audio,
    AudioSpec,
    Ducker,
    Microphone,
    Speaker,
    apply_gain,
    dbfs,
    demo_chime,
    parse_audio_uri,
)
from server.control.drivers import SimDriver
from server.control.hub import ControlHub
from server.playback import PlaybackClock
from server.settings import SettingsError, load_settings
from server.uplink import Peer, Uplink, UplinkRequest


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    import os

    for key in list(os.environ):
        if key.startswith("TELESTITCH_"):
            monkeypatch.delenv(key)


def dominant_hz(samples: np.ndarray, rate: int = SAMPLE_RATE) -> float:
    """The strongest frequency of ``samples`` (Hz), from a Hann-windowed FFT."""
    x = samples.astype(np.float64) * np.hanning(samples.size)
    spectrum = np.abs(np.fft.rfft(x))
    spectrum[0] = 0.0
    return float(np.argmax(spectrum) * rate / samples.size)


def play_in_real_time(speaker, voice: np.ndarray) -> None:
    """``voice`` (mono int16) to ``speaker`` frame by frame, each when it is due on one
    clock: a sleep after each frame would fall behind by the loop's own time, and a real-time
    sink (PulseAudio's) would then play gaps."""
    start = time.monotonic()
    for k, i in enumerate(range(0, voice.size, FRAME_SAMPLES)):
        time.sleep(max(0.0, start + k * FRAME_SAMPLES / SAMPLE_RATE - time.monotonic()))
        speaker.play(stereo_frame(voice[i : i + FRAME_SAMPLES]))


def tone(hz: float, seconds: float, amplitude: float = 0.3, rate: int = SAMPLE_RATE) -> np.ndarray:
    t = np.arange(int(seconds * rate)) / rate
    return (amplitude * 32767 * np.sin(2 * np.pi * hz * t)).astype(np.int16)


def decoded(packets) -> np.ndarray:
    """The microphone's Opus packets decoded to 48 kHz mono samples (float)."""
    decoder = av.CodecContext.create("libopus", "r")
    mono = av.AudioResampler(format="s16", layout="mono", rate=SAMPLE_RATE)
    frames = [m for p in packets for f in decoder.decode(p.packet()) for m in mono.resample(f)]
    return np.concatenate([f.to_ndarray().reshape(-1) for f in frames]).astype(np.float64)


def write_wav(path: Path, samples: np.ndarray, rate: int = SAMPLE_RATE) -> Path:
    with wave.open(str(path), "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(rate)
        out.writeframes(samples.astype(np.int16).tobytes())
    return path


# --------------------------------------------------------------------------- settings


@pytest.mark.parametrize(
    ("value", "role", "spec"),
    [
        ("none", "mic", AudioSpec("none")),
        ("demo", "mic", AudioSpec("demo")),
        ("alsa:hw:1,0", "mic", AudioSpec("alsa", "hw:1,0")),
        ("pulse:alsa_input.usb", "mic", AudioSpec("pulse", "alsa_input.usb")),
        ("file:/tmp/a.wav", "speaker", AudioSpec("file", "/tmp/a.wav")),
        ("NONE", "speaker", AudioSpec("none")),
    ],
)
def test_audio_uris(value, role, spec):
    assert parse_audio_uri(value, role) == spec


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"mic": "usb"}, ["mic", "TELESTITCH_MIC", "unknown mic", "alsa:DEVICE"]),
        ({"mic": "alsa:"}, ["TELESTITCH_MIC", "names no device"]),
        ({"speaker": "demo"}, ["TELESTITCH_SPEAKER", "unknown speaker", "pulse:SINK"]),
        ({"speaker": "file:"}, ["TELESTITCH_SPEAKER", "names no file"]),
        ({"duck_db": -3}, ["duck_db", "TELESTITCH_DUCK_DB"]),
        ({"duck_threshold_dbfs": 5}, ["TELESTITCH_DUCK_THRESHOLD_DBFS"]),
    ],
)
def test_wrong_audio_settings_name_the_setting(kwargs, words):
    with pytest.raises(SettingsError) as info:
        load_settings(**kwargs)
    for word in words:
        assert word in str(info.value)


def test_audio_defaults(tmp_path):
    s = load_settings(state_dir=tmp_path)
    assert (s.mic, s.speaker) == ("demo", "none")
    assert s.duck_db > 0 and s.duck_threshold_dbfs < 0


# --------------------------------------------------------------------------- signals


def test_levels_in_dbfs():
    assert dbfs(np.zeros(960, np.int16)) == SILENCE_DBFS
    assert dbfs(tone(1000, 0.1, 1.0)) == pytest.approx(-3.01, abs=0.05)  # a full-scale sine
    assert dbfs(tone(1000, 0.1, 0.1)) == pytest.approx(-23.01, abs=0.05)


def test_demo_chime_is_short_tone_bursts():
    sound = demo_chime()
    assert sound.size == 2 * SAMPLE_RATE
    first, second = sound[: int(0.15 * SAMPLE_RATE)], sound[int(0.2 * SAMPLE_RATE) :][:7200]
    assert dominant_hz(first) == pytest.approx(660, abs=10)
    assert dominant_hz(second) == pytest.approx(880, abs=10)
    assert -24 < dbfs(first) < -15
    assert dbfs(sound[int(0.4 * SAMPLE_RATE) :]) == SILENCE_DBFS  # the rest is silent


def test_ducking_holds_then_comes_back():
    d = Ducker(duck_db=20.0, threshold_dbfs=-40.0)
    assert d.gain(now=10.0) == 1.0
    d.heard(-60.0, now=10.0)  # below the threshold: the room stays up
    assert d.gain(now=10.0) == 1.0
    d.heard(-30.0, now=10.0)
    assert d.gain(now=10.0 + DUCK_HOLD_S / 2) == pytest.approx(0.1)
    assert d.gain(now=10.0 + DUCK_HOLD_S + 0.01) == 1.0
    ramp = apply_gain(np.full(960, 10000, np.int16), 1.0, 0.1)
    assert ramp[0] == 10000 and ramp[-1] < 1100 and np.all(np.diff(ramp) <= 0)


# --------------------------------------------------------------------------- microphone


def collect(mic: Microphone, seconds: float) -> list:
    got: list = []
    mic.publish = got.append
    mic.start()
    time.sleep(seconds)
    mic.stop()
    mic.join(5)
    return got


def test_file_microphone_is_encoded_once_in_real_time(tmp_path):
    """A WAV at 44.1 kHz played as the microphone: 20 ms Opus packets at 50 a second, stamped
    20 ms apart on the capture clock, whose sound (decoded here) has the file's frequency."""
    path = write_wav(tmp_path / "tone.wav", tone(1234, 1.0)[::1], rate=SAMPLE_RATE)
    mic = Microphone(AudioSpec("file", str(path)), PlaybackClock(), Ducker(15, -45), print)
    t0 = time.time()
    packets = collect(mic, 1.0)
    assert mic.device.state == "stopped" and mic.device.error is None
    assert 40 <= len(packets) <= 60, len(packets)  # real time: not a burst of the whole file
    assert np.all(np.diff([p.pts for p in packets]) == FRAME_SAMPLES)
    gaps = np.diff([p.captured for p in packets])
    assert gaps == pytest.approx(np.full(gaps.size, FRAME_SAMPLES / SAMPLE_RATE), abs=1e-6)
    assert abs(packets[0].captured - t0) < 0.2
    pcm = decoded(packets)
    assert dominant_hz(pcm[SAMPLE_RATE // 10 :]) == pytest.approx(1234, abs=15)
    assert -15 < mic.device.level_dbfs < -10  # 0.3 of full scale: -13.5 dBFS
    assert 0 < mic.device.cpu_s < 1.0  # its thread's own CPU time over the second


def test_ducked_microphone_is_quieter(tmp_path):
    path = write_wav(tmp_path / "tone.wav", tone(500, 0.5))
    ducker = Ducker(duck_db=20.0, threshold_dbfs=-40.0)
    mic = Microphone(AudioSpec("file", str(path)), PlaybackClock(), ducker, print)
    got: list = []

    def publish(packet):
        got.append(packet)
        ducker.heard(-10.0)  # the driver speaks all the while

    mic.publish = publish
    mic.start()
    time.sleep(0.4)
    mic.stop()
    mic.join(5)
    assert mic.ducked
    assert mic.device.level_dbfs == pytest.approx(-13.5 - 20.0, abs=1.0)


def failed_status(spec: AudioSpec) -> dict:
    """The status of a microphone on ``spec`` once it has failed (or after 5 s)."""
    mic = Microphone(spec, PlaybackClock(), Ducker(15, -45), print)
    mic.start()
    deadline = time.monotonic() + 5
    while mic.device.state != "failed" and time.monotonic() < deadline:
        time.sleep(0.05)
    status = mic.device.status()
    mic.stop()
    mic.join(5)
    return status


def test_a_dead_microphone_says_so(tmp_path):
    """A sound card that does not exist, and a missing file: each one's status says failed
    and why (the service goes on; the thread tries again)."""
    status = failed_status(AudioSpec("alsa", "nosuchcard"))
    assert status["state"] == "failed", status
    assert status["error"].startswith("microphone: ") and status["uri"] == "alsa:nosuchcard"
    status = failed_status(AudioSpec("file", str(tmp_path / "no.wav")))
    assert status["state"] == "failed" and "no such file" in status["error"], status


# --------------------------------------------------------------------------- speaker


def stereo_frame(samples: np.ndarray) -> av.AudioFrame:
    """A frame as aiortc's Opus decoder gives it: s16, packed stereo, 48 kHz."""
    both = np.repeat(samples, 2).reshape(1, -1)
    frame = av.AudioFrame.from_ndarray(both, format="s16", layout="stereo")
    frame.sample_rate = SAMPLE_RATE
    return frame


def test_file_speaker_is_a_timeline(tmp_path):
    """Two bursts of voice 0.5 s apart: the WAV (48 kHz mono) holds them that far apart, with
    silence between, and each frame's level reaches the ducker."""
    path = tmp_path / "out" / "speaker.wav"
    ducker = Ducker(15, -45)
    speaker = Speaker(AudioSpec("file", str(path)), ducker)
    speaker.start()
    voice = tone(700, 0.2)
    for burst in range(2):
        play_in_real_time(speaker, voice)
        if burst == 0:
            time.sleep(0.5)
    assert ducker.ducked()  # the voice, just heard, ducks the microphone
    time.sleep(0.3)
    speaker.stop()
    speaker.join(5)
    assert speaker.device.packets == 20 and speaker.started_at is not None
    with wave.open(str(path)) as w:
        assert (w.getframerate(), w.getnchannels(), w.getsampwidth()) == (SAMPLE_RATE, 1, 2)
        pcm = np.frombuffer(w.readframes(w.getnframes()), np.int16)
    loud = np.flatnonzero(np.abs(pcm) > 1000)
    starts = [loud[0], loud[np.flatnonzero(np.diff(loud) > SAMPLE_RATE // 10)[0] + 1]]
    gap_s = (starts[1] - starts[0]) / SAMPLE_RATE
    assert gap_s == pytest.approx(0.7, abs=0.06)  # 0.2 s of voice, then 0.5 s of silence
    assert dominant_hz(pcm[loud[0] : loud[0] + 4800]) == pytest.approx(700, abs=15)


# --------------------------------------------------------------------------- who may send


def uplink_with(tmp_path, **settings) -> tuple[Uplink, ControlHub]:
    """An uplink over a real control hub (no peer connection: its rules alone)."""
    hub = ControlHub(load_settings(**settings), SimDriver())
    audio = Audio(
        AudioSpec("none"), AudioSpec("file", str(tmp_path / "s.wav")), PlaybackClock(), 15, -45
    )
    return Uplink(audio, hub), hub


def test_only_the_control_connection_named_from_its_address_with_the_token_may_send(tmp_path):
    up, hub = uplink_with(tmp_path, token="s3cret")
    page = hub.connect("s3cret", "10.0.0.5")
    ok = up._binding(UplinkRequest(client=page.id, token="s3cret"), "10.0.0.5")
    assert ok == (page.id, None)
    for request, address, words in [
        (UplinkRequest(client=page.id), "10.0.0.5", "needs the robot's token"),
        (UplinkRequest(client=page.id, token="guess"), "10.0.0.5", "wrong token"),
        (UplinkRequest(client=page.id, token="s3cret"), "10.0.0.9", "no control connection"),
        (UplinkRequest(client="c999", token="s3cret"), "10.0.0.5", "no control connection"),
        (UplinkRequest(token="s3cret"), "10.0.0.5", "named no control connection"),
    ]:
        client, why = up._binding(request, address)
        assert client is None and words in why, (request, why)


def test_only_the_driver_is_heard_while_connected(tmp_path):
    up, hub = uplink_with(tmp_path)
    a, b = hub.connect(None), hub.connect(None)
    pa = Peer("p1", a.id, "Ana", None)
    pb = Peer("p2", b.id, "Bo", None)
    refused = Peer("p3", None, "X", "the page named no control connection")
    up.peers.update({p.id: p for p in (pa, pb, refused)})
    assert not any(up.may_send(p) for p in (pa, pb, refused)) and up.driver() is None
    hub.handle(a, '{"type": "take"}')
    assert up.may_send(pa) and not up.may_send(pb) and not up.may_send(refused)
    assert up.face_status()["driver"] == "Ana"
    hub.handle(a, '{"type": "release"}')
    hub.handle(b, '{"type": "take"}')
    assert up.may_send(pb) and not up.may_send(pa) and up.driver()["name"] == "Bo"


def test_bench_prints_the_cpu_audio_adds(capsys):
    from bench.serve_report import report_audio

    base = {"size": [1280, 720], "cpu_browser_pct": 40.0}
    runs = [
        {
            **base,
            "settings": {"mic": "none"},
            "cpu_service_pct": 80.0,
            "audio_packets_per_s": 0,
            "audio_threads_cpu_pct": 0.0,
        },
        {
            **base,
            "settings": {"mic": "demo"},
            "cpu_service_pct": 83.5,
            "audio_packets_per_s": 50,
            "audio_threads_cpu_pct": 1.25,
        },
    ]
    report_audio(runs)
    out = capsys.readouterr().out
    assert "80.0% -> 83.5%" in out and "(+3.5)" in out and "adds +3.5% of a core" in out
    assert "own CPU clock: 1.25% of a core" in out


def directions(sdp: str) -> list[tuple[str, str]]:
    """(kind, direction) of each m= section of ``sdp``."""
    out = []
    for section in sdp.split("\nm=")[1:]:
        kind = section.split(" ", 1)[0]
        found = [d for d in ("sendrecv", "sendonly", "recvonly", "inactive") if f"a={d}" in section]
        out.append((kind, found[0] if found else "sendrecv"))
    return out


async def page_offer(audio: str | None, camera: bool, extra: bool = False) -> str:
    """A browser-like offer made by aiortc: the FDF video, audio ``audio`` (None: no audio
    section), a camera; with ``extra``, one more audio and video section offered to send (a
    hostile page's)."""
    from aiortc import RTCPeerConnection

    pc = RTCPeerConnection()
    pc.addTransceiver("video", direction="recvonly")
    if audio is not None:
        pc.addTransceiver("audio", direction=audio)
    if camera:
        pc.addTransceiver("video", direction="sendonly")
    if extra:
        pc.addTransceiver("audio", direction="sendonly")
        pc.addTransceiver("video", direction="sendonly")
    await pc.setLocalDescription(await pc.createOffer())
    sdp = pc.localDescription.sdp
    await pc.close()
    return sdp


EXTRA = [("audio", "inactive"), ("video", "inactive")]


@pytest.mark.parametrize(
    ("mic", "speaker", "token", "audio", "camera", "answered"),
    [
        # More sections than a page has: the extra ones are refused, with the token or not.
        (
            "demo",
            "file",
            "s3cret",
            "sendrecv",
            True,
            [("audio", "sendrecv"), ("video", "recvonly"), *EXTRA],
        ),
        (
            "demo",
            "file",
            None,
            "sendrecv",
            True,
            [("audio", "sendonly"), ("video", "inactive"), *EXTRA],
        ),
        # A page with the token, naming its control connection: its voice and camera taken.
        (
            "demo",
            "file",
            "s3cret",
            "sendrecv",
            True,
            [("audio", "sendrecv"), ("video", "recvonly")],
        ),
        # Without the token: it gets the microphone, and sends nothing.
        ("demo", "file", None, "sendrecv", True, [("audio", "sendonly"), ("video", "inactive")]),
        ("none", "file", None, "sendrecv", True, [("audio", "inactive"), ("video", "inactive")]),
        # No speaker: no voice from anyone; the camera still goes to the robot's screen.
        (
            "demo",
            "none",
            "s3cret",
            "sendrecv",
            True,
            [("audio", "sendonly"), ("video", "recvonly")],
        ),
        # A view-only page offers to receive only.
        ("demo", "file", None, "recvonly", False, [("audio", "sendonly")]),
        # A client that offers video only (no audio section) still gets the video.
        ("demo", "file", "s3cret", None, False, []),
    ],
)
def test_the_answer_says_what_the_server_takes(
    tmp_path, mic, speaker, token, audio, camera, answered
):
    """The real signalling path (WebRTCServer.answer with aiortc, offers made by aiortc as a
    browser would): the server's answer refuses the page's media by its directions."""
    import asyncio

    from server.webrtc import FrameHub, WebRTCServer

    async def run() -> tuple[str, dict]:
        settings = load_settings(token="s3cret", state_dir=tmp_path)
        hub = ControlHub(settings, SimDriver())
        out = AudioSpec("file", str(tmp_path / "s.wav")) if speaker == "file" else AudioSpec("none")
        sound = Audio(parse_audio_uri(mic, "mic"), out, PlaybackClock(), 15, -45)
        server = WebRTCServer(settings, FrameHub(), uplink=Uplink(sound, hub))
        page = hub.connect("s3cret", "127.0.0.1")
        request = UplinkRequest(client=page.id, token=token)
        try:
            offer = await page_offer(audio, camera, extra=len(answered) > 2)
            answer = await server.answer(offer, "offer", "127.0.0.1", request)
        finally:
            await server.close()
        return answer["sdp"], answer["uplink"]

    sdp, uplink = asyncio.run(run())
    assert directions(sdp)[0] == ("video", "sendonly")
    assert directions(sdp)[1:] == answered
    assert uplink["talk"] == (bool(answered) and answered[0][1] == "sendrecv")
    if token is None:
        assert "token" in uplink["why"]


@pytest.mark.slow
def test_a_dead_microphone_is_a_state_and_the_video_goes_on(tmp_path, carpark_videos):
    """The service on a sound card that does not exist: /api/status and /metrics say the
    microphone failed and why, and the service stays healthy, stitching frames."""
    from .harness import file_server, wait_for

    server = file_server(tmp_path, carpark_videos, mic="alsa:nosuchcard").start()
    try:
        server.wait_healthy()
        mic = wait_for(
            lambda: (m := server.status()["audio"]["mic"])["state"] == "failed" and m,
            20,
            "the microphone to fail",
        )
        frames = wait_for(lambda: server.status()["stitch"]["frames"], 30, "frames")
        wait_for(lambda: server.status()["stitch"]["frames"] > frames + 10, 10, "more frames")
        assert server.client.get("/api/health").status_code == 200
        metrics = server.client.get("/metrics").text
    finally:
        server.stop()
    assert mic["uri"] == "alsa:nosuchcard" and mic["error"].startswith("microphone: "), mic
    assert 'telestitch_audio_up{device="mic"} 0.0' in metrics
    assert 'telestitch_audio_packets_total{direction="out"}' in metrics


def test_sender_reports_are_dated_from_capture():
    """The attribute re-dated is the one aiortc's sender reports extrapolate from: an SR made
    after it maps the last frame's RTP time to its capture time (s), not to its sending."""
    import asyncio
    import inspect

    from aiortc import RTCPeerConnection, rtcrtpsender

    from server import aiortc_shim

    async def run() -> float:
        pc = RTCPeerConnection()
        sender = pc.addTransceiver("audio", direction="sendonly").sender
        captured = time.time() - 0.080  # 80 ms before now
        aiortc_shim.report_capture_time(sender, captured)
        since = time.monotonic() - getattr(sender, aiortc_shim.SENDER_RTP_TIME)
        await pc.close()
        return since

    assert asyncio.run(run()) == pytest.approx(0.080, abs=0.01)
    report = inspect.getsource(rtcrtpsender.RTCRtpSender._run_rtcp)
    assert "elapsed = time.monotonic() - self.__rtp_time" in report


def test_a_microphone_nobody_gets_is_not_encoded(tmp_path):
    """Without a page to send to, the microphone is still captured (its level is shown) but
    nothing is encoded."""
    path = write_wav(tmp_path / "tone.wav", tone(500, 0.5))
    mic = Microphone(AudioSpec("file", str(path)), PlaybackClock(), Ducker(15, -45), print)
    mic.listened = False
    assert collect(mic, 0.3) == []
    assert mic.device.packets >= 10 and mic.device.level_dbfs > -20
