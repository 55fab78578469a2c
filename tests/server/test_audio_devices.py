"""The microphone and the speaker on real sound devices: ALSA PCMs (``alsa:DEVICE``) and a
PulseAudio server (``pulse:NAME``).

This machine has no sound card. The ALSA PCMs are ALSA's own userspace plugins: a ``file``
PCM over a ``null`` PCM, defined in an ALSA configuration the test writes
(``ALSA_CONFIG_PATH``). The PulseAudio test starts Debian's ``pulseaudio`` with a null sink,
plays the speaker into it and captures its monitor with the microphone. libasound (PyAV's and
the system's plugins), PulseAudio, PyAV's ALSA device and the product's capture and playback
code are the real ones. What a card would add, its driver and its sample clock, is not
tested: the null ALSA PCM has no clock, so capture there runs faster than real time."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from server.audio import FRAME_SAMPLES, SAMPLE_RATE, AudioSpec, Ducker, Microphone, Speaker
from server.playback import PlaybackClock

from .harness import require, wait_for
from .netpeers import Daemon
from .test_audio import decoded, dominant_hz, play_in_real_time, tone

PULSEAUDIO = "/usr/bin/pulseaudio"


@pytest.fixture
def alsa_pcms(tmp_path, monkeypatch):
    """(capture file, playback file): what the PCM ``telestitch_mic`` captures (raw s16 mono
    48 kHz) and where ``telestitch_speaker`` writes what it plays (the same format)."""
    captured, played = tmp_path / "mic.raw", tmp_path / "speaker.raw"
    config = tmp_path / "asound.conf"
    config.write_text(
        f"""
pcm.telestitch_mic {{
    type file
    slave.pcm {{ type null }}
    file "/dev/null"
    infile "{captured}"
    format "raw"
}}
pcm.telestitch_speaker {{
    type file
    slave.pcm {{ type null }}
    file "{played}"
    format "raw"
}}
"""
    )
    monkeypatch.setenv("ALSA_CONFIG_PATH", str(config))
    return captured, played


def test_the_microphone_captures_an_alsa_device(alsa_pcms):
    """A 1234 Hz tone on the ALSA capture PCM: the microphone's Opus packets decode to it, at
    its level, stamped 20 ms apart."""
    captured, _ = alsa_pcms
    tone(1234, 1.0).astype("<i2").tofile(captured)
    got = []
    mic = Microphone(
        AudioSpec("alsa", "telestitch_mic"), PlaybackClock(), Ducker(15, -45), got.append
    )
    mic.start()
    deadline = time.monotonic() + 10
    while len(got) < 40 and time.monotonic() < deadline:
        time.sleep(0.01)
    mic.stop()
    mic.join(5)
    assert mic.device.error is None, mic.device.status()
    packets = got[:40]  # 0.8 s, within the 1 s the PCM's file holds
    assert len(packets) == 40
    assert np.all(np.diff([p.pts for p in packets]) == FRAME_SAMPLES)
    pcm = decoded(packets)
    assert dominant_hz(pcm[SAMPLE_RATE // 10 :]) == pytest.approx(1234, abs=15)
    rms = np.sqrt(np.mean(pcm[SAMPLE_RATE // 10 :] ** 2)) / 32767
    assert 20 * np.log10(rms) == pytest.approx(-13.5, abs=2.0)  # 0.3 of full scale


def test_the_speaker_plays_to_an_alsa_device(alsa_pcms):
    """Frames of a 700 Hz voice, as aiortc decodes the operator's Opus, played on the ALSA
    playback PCM: the samples it received are the voice's, in order."""
    _, played = alsa_pcms
    speaker = Speaker(AudioSpec("alsa", "telestitch_speaker"), Ducker(15, -45))
    speaker.start()
    voice = tone(700, 0.4)
    play_in_real_time(speaker, voice)
    deadline = time.monotonic() + 5
    while speaker.device.packets < voice.size // FRAME_SAMPLES and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)  # the last frame through the muxer
    speaker.stop()
    speaker.join(5)
    assert speaker.device.error is None, speaker.device.status()
    pcm = np.fromfile(played, "<i2")
    assert pcm.size >= voice.size - FRAME_SAMPLES
    assert dominant_hz(pcm) == pytest.approx(700, abs=15)
    n = min(pcm.size, voice.size)
    correlation = np.corrcoef(pcm[:n].astype(np.float64), voice[:n].astype(np.float64))[0, 1]
    assert correlation > 0.99


class PulseAudio(Daemon):
    """Debian's pulseaudio, as the user's daemon of a directory of its own (its HOME and
    runtime directory), serving a unix socket without authentication, with one null sink
    ``telestitch`` (48 kHz mono) whose monitor is a source."""

    def __init__(self, directory: Path) -> None:
        require(PULSEAUDIO, "pulseaudio")
        directory.mkdir(parents=True, exist_ok=True)
        self.socket = directory / "native"
        argv = [
            PULSEAUDIO,
            "-n",  # no configuration file: everything is here
            "--daemonize=no",
            "--exit-idle-time=-1",
            "--use-pid-file=no",
            f"--load=module-native-protocol-unix socket={self.socket} auth-anonymous=1",
            "--load=module-null-sink sink_name=telestitch rate=48000 channels=1",
        ]
        env = {**os.environ, "HOME": str(directory), "XDG_RUNTIME_DIR": str(directory)}
        super().__init__(argv, directory / "pulseaudio.log", directory, env)
        wait_for(self.socket.exists, 20, f"pulseaudio's socket {self.socket}")


@pytest.fixture
def pulseaudio(tmp_path, monkeypatch):
    server = PulseAudio(tmp_path / "pulse")
    monkeypatch.setenv("PULSE_SERVER", f"unix:{server.socket}")
    yield server
    server.stop()


def test_the_speaker_and_the_microphone_through_pulseaudio(pulseaudio):
    """The speaker plays a 700 Hz voice into PulseAudio's null sink (``pulse:telestitch``)
    while the microphone captures that sink's monitor (``pulse:telestitch.monitor``): the
    microphone's Opus decodes to the voice, at about its level."""
    got = []
    mic = Microphone(
        AudioSpec("pulse", "telestitch.monitor"), PlaybackClock(), Ducker(15, -200), got.append
    )
    speaker = Speaker(AudioSpec("pulse", "telestitch"), Ducker(15, -45))
    mic.start()
    speaker.start()
    wait_for(lambda: mic.device.state == "live", 10, "the microphone to go live")
    wait_for(lambda: speaker.device.state == "live", 10, "the speaker to go live")
    voice = tone(700, 0.6)
    play_in_real_time(speaker, voice)
    time.sleep(0.5)  # the sink's latency and the monitor's
    speaker.stop()
    mic.stop()
    speaker.join(5)
    mic.join(5)
    assert speaker.device.error is None and mic.device.error is None, pulseaudio.tail()
    pcm = decoded(got)
    loud = np.flatnonzero(np.abs(pcm) > 3000)
    assert loud.size > SAMPLE_RATE // 4, "the voice did not reach the microphone"
    heard = pcm[loud[0] : loud[0] + SAMPLE_RATE // 2]
    # Per 100 ms, the median: a frame the loaded host delivered late is a gap in a real-time
    # sink, and a gap's phase jump would move one window's peak, not the median's.
    assert np.median([dominant_hz(w) for w in np.array_split(heard, 5)]) == pytest.approx(
        700, abs=15
    )
    level = 20 * np.log10(np.sqrt(np.mean(heard**2)) / 32767)
    assert level == pytest.approx(-13.5, abs=3.0)  # sent at 0.3 of full scale
