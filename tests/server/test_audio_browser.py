"""Real browser, two-way audio and the operator's face on the robot (issue 17): headless
Chromium (Debian's, through Playwright) with its fake media devices
(``--use-fake-device-for-media-stream``, ``--use-file-for-fake-audio-capture=`` a WAV this
file writes), over real WebRTC, against the service in its own process (file cameras, the
robot's microphone a WAV, its speaker a WAV), with a token set.

What each test measures, and prints:
- operator to robot: the speaker WAV holds the signal the page's microphone sent (normalised
  cross-correlation peak >= 0.5), and the delay from the page's recording of its own
  microphone track (Web Audio, after Chromium's echo cancellation and noise suppression) to
  the speaker's timeline is <= 250 ms;
- robot to operator: the page receives audio whose strongest frequency is the mic file's;
- lip sync: a flash-and-beep clip fed to the camera and the microphone; the skew between the
  beep heard (Web Audio) and the flash shown (requestVideoFrameCallback) is printed;
- the kiosk: /robot decodes the driver's camera frames, and names the driver;
- refusals: a page without the token, and one with it that does not drive, send audio
  anyway (bypassing the page's buttons): the server answers the first "sendonly" and drops
  the second's packets; the view-only page has no sending transceiver at all.

Times compared are epoch ms on this one machine. Only the issue's bounds are asserted.
"""

from __future__ import annotations

import shutil
import time
import wave
from pathlib import Path

import numpy as np
import pytest

from server.audio import SAMPLE_RATE

from .conftest import write_video
from .harness import CHROMIUM, CHROMIUM_FLAGS, ServerProcess, require, wait_for
from .test_audio import dominant_hz, tone, write_wav

pytestmark = [pytest.mark.browser, pytest.mark.slow]

TOKEN = "audio-test-token"
MIC_HZ = 1500.0  # the robot's microphone file
#: The operator's fake microphone: 1 s of silence, six tone "syllables", silence; looped by
#: Chromium every LOOP_S.
SYLLABLES = ((523.0, 0.22), (784.0, 0.18), (659.0, 0.26), (988.0, 0.2), (587.0, 0.3), (880.0, 0.2))
LOOP_S = 6.0
MAX_DELAY_MS = 250.0
MIN_CORRELATION = 0.5
LIP_SYNC_TARGET_MS = 80.0

#: Records an audio track in the page (Web Audio, 48 kHz): the robot's microphone as received
#: ("received") or the page's own microphone track ("mic"). Each 128-sample block's arrival
#: time is kept: the earliest-arrival envelope dates the first sample (epoch ms).
RECORD_JS = """async (source) => {
  const ctx = new AudioContext({ sampleRate: 48000 });
  await ctx.resume();
  const code = "class Rec extends AudioWorkletProcessor { process(inputs) {" +
    " const ch = inputs[0] && inputs[0][0];" +
    " this.port.postMessage(ch ? ch.slice() : new Float32Array(128)); return true; } }" +
    " registerProcessor('rec', Rec);";
  await ctx.audioWorklet.addModule(URL.createObjectURL(new Blob([code],
    { type: "application/javascript" })));
  const app = window.telestitch;
  const track = source === "mic" ? app.talk.mic : app.video.srcObject.getAudioTracks()[0];
  const node = new AudioWorkletNode(ctx, "rec");
  const mute = ctx.createGain();
  mute.gain.value = 0;
  ctx.createMediaStreamSource(new MediaStream([track])).connect(node).connect(mute)
    .connect(ctx.destination);
  const rec = { blocks: [], arrivals: [], ctx };
  node.port.onmessage = (ev) => {
    rec.blocks.push(ev.data);
    rec.arrivals.push(performance.timeOrigin + performance.now());
  };
  (window.__rec = window.__rec || {})[source] = rec;
}"""
TAKE_JS = """(source) => {
  const rec = window.__rec[source];
  const n = rec.blocks.length;
  const pcm = new Int16Array(n * 128);
  rec.blocks.forEach((b, i) => b.forEach((x, j) => {
    pcm[i * 128 + j] = Math.max(-32768, Math.min(32767, Math.round(x * 32767)));
  }));
  let t0 = Infinity;
  rec.arrivals.forEach((a, i) => { t0 = Math.min(t0, a - ((i + 1) * 128 * 1000) / 48000); });
  return { pcm: Array.from(pcm), t0_ms: t0, rate: rec.ctx.sampleRate };
}"""
#: Every shown frame's time (epoch ms) and the mean brightness of the video's top-left
#: quarter (the flash), read from the displayed frame.
FLASH_JS = """() => {
  const video = window.telestitch.video;
  const canvas = document.createElement("canvas");
  canvas.width = 64; canvas.height = 36;
  const g = canvas.getContext("2d", { willReadFrequently: true });
  window.__flashes = [];
  const cb = (now) => {
    g.drawImage(video, 0, 0, 64, 36);
    const px = g.getImageData(0, 0, 16, 9).data;
    let sum = 0;
    for (let i = 0; i < px.length; i += 4) sum += px[i] + px[i + 1] + px[i + 2];
    window.__flashes.push([performance.timeOrigin + now, sum / (px.length / 4) / 3]);
    video.requestVideoFrameCallback(cb);
  };
  video.requestVideoFrameCallback(cb);
}"""


# --------------------------------------------------------------------------- signals


def operator_signal() -> np.ndarray:
    """One loop of the operator's fake microphone (int16, 48 kHz)."""
    out = np.zeros(int(LOOP_S * SAMPLE_RATE), np.int16)
    at = 1.0
    for hz, seconds in SYLLABLES:
        burst = tone(hz, seconds, 0.4).astype(np.float64) * np.hanning(int(seconds * SAMPLE_RATE))
        i = int(at * SAMPLE_RATE)
        out[i : i + burst.size] = burst.astype(np.int16)
        at += seconds + 0.12
    return out


def correlation(ref: np.ndarray, signal: np.ndarray) -> tuple[float, int]:
    """(peak, lag): the largest normalised cross-correlation of ``ref`` against every window
    of ``signal`` (1: the same shape at any gain), and the sample where that window starts."""
    ref = ref.astype(np.float64) - ref.mean()
    sig = signal.astype(np.float64)
    n = ref.size
    if sig.size < n:
        return 0.0, 0
    size = 1 << int(np.ceil(np.log2(sig.size + n)))
    num = np.fft.irfft(np.fft.rfft(sig, size) * np.conj(np.fft.rfft(ref, size)), size)
    num = num[: sig.size - n + 1]
    c1 = np.concatenate([[0.0], np.cumsum(sig)])
    c2 = np.concatenate([[0.0], np.cumsum(sig * sig)])
    window_sum, window_sq = c1[n:] - c1[:-n], c2[n:] - c2[:-n]
    energy = np.maximum(window_sq - window_sum**2 / n, 1e-9)
    c = num / (np.linalg.norm(ref) * np.sqrt(energy))
    lag = int(np.argmax(c))
    return float(c[lag]), lag


def read_pcm(path: Path) -> np.ndarray:
    with wave.open(str(path)) as w:
        assert (w.getframerate(), w.getnchannels(), w.getsampwidth()) == (SAMPLE_RATE, 1, 2)
        return np.frombuffer(w.readframes(w.getnframes()), np.int16)


def onsets(times: np.ndarray, values: np.ndarray, threshold: float, gap_s: float) -> list[float]:
    """The times where ``values`` rise above ``threshold`` after at least ``gap_s`` below it."""
    out: list[float] = []
    for t, v in zip(times, values, strict=True):
        if v >= threshold and (not out or t - out[-1] > gap_s * 1000):
            out.append(float(t))
    return out


# --------------------------------------------------------------------------- fixtures


def browser_with_fake_media(pw, wav: Path):
    args = [
        *CHROMIUM_FLAGS,
        "--use-fake-device-for-media-stream",
        "--use-fake-ui-for-media-stream",
        f"--use-file-for-fake-audio-capture={wav}",
    ]
    return pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=args)


@pytest.fixture(scope="module")
def media(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("audio-media")
    return {
        "operator": write_wav(d / "operator.wav", operator_signal()),
        "mic": write_wav(d / "mic.wav", tone(MIC_HZ, 1.0, 0.3)),
        "speaker": d / "speaker.wav",
        "dir": d,
    }


def aligned_server(directory: Path, model: Path, **settings) -> ServerProcess:
    """The service in ``directory`` with ``model`` saved in its state: no alignment to wait
    for."""
    state = directory / "state"
    state.mkdir()
    shutil.copyfile(model, state / "model.npz")
    return ServerProcess(state, directory / "server.log", **settings)


@pytest.fixture(scope="module")
def server(media, carpark_videos, carpark_model_file):
    srv = aligned_server(
        media["dir"],
        carpark_model_file,
        ff=f"file:{carpark_videos['ff']}",
        df=f"file:{carpark_videos['df']}",
        token=TOKEN,
        mic=f"file:{media['mic']}",
        speaker=f"file:{media['speaker']}",
    ).start()
    try:
        srv.wait_healthy()
        wait_for(lambda: srv.status()["audio"]["mic"]["state"] == "live", 20, "the microphone")
        yield srv
    finally:
        srv.stop()
        print(srv.log_tail(20))


@pytest.fixture(scope="module")
def browser(media):
    require(CHROMIUM, "chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = browser_with_fake_media(pw, media["operator"])
        try:
            yield b
        finally:
            b.close()


class Page:
    """One page in a browser context of its own (its own localStorage, so its own token)."""

    def __init__(self, browser, server, path: str, token: bool, wait_video: bool = True):
        self.context = browser.new_context(viewport={"width": 1280, "height": 800})
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.goto(server.url + path + (f"#token={TOKEN}" if token else ""))
        if wait_video:
            wait_for(lambda: self.js("window.telestitch.stream.frames > 3"), 60, f"{path}: video")

    def js(self, expr: str, arg=None):
        return self.page.evaluate(expr, arg)

    def close(self) -> None:
        self.context.close()
        assert not self.errors, self.errors


@pytest.fixture
def opened(browser, server):
    pages: list[Page] = []

    def open_(path: str, token: bool = True, **kw) -> Page:
        p = Page(browser, server, path, token, **kw)
        pages.append(p)
        return p

    yield open_
    for p in pages:
        p.close()
    wait_for(lambda: server.status()["control"]["holder"] is None, 5, "control to be free")


def driving(p: Page) -> None:
    """Wait until ``p`` drives and its answer said the server takes its voice."""
    wait_for(lambda: p.js("window.telestitch.control.isDriver"), 15, "the page to drive")
    wait_for(
        lambda: p.js(
            "Boolean(window.telestitch.talk.uplink && window.telestitch.talk.uplink.talk)"
        ),
        15,
        "the answer to take this page's voice",
    )


def audio(server) -> dict:
    return server.status()["audio"]


# --------------------------------------------------------------------------- tests


def test_operator_voice_reaches_the_speaker(server, opened, media):
    """Hold Talk for 10 s (a loop of the signal and more): the speaker WAV holds the page's
    microphone signal, the delay from the page's microphone track to the speaker is measured,
    and the robot's microphone is ducked while the operator speaks."""
    p = opened("/?name=Ana")
    driving(p)
    talk = p.page.get_by_role("button", name="Talk")
    assert talk.is_enabled()
    before = audio(server)["speaker"]["packets_in"]
    box = talk.bounding_box()
    p.page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    p.page.mouse.down()
    wait_for(lambda: p.js("Boolean(window.telestitch.talk.mic)"), 10, "the page's microphone")
    p.js(RECORD_JS, "mic")
    ducked = wait_for(lambda: audio(server)["ducked"], 8, "the microphone to be ducked")
    time.sleep(10.0)
    assert p.js("window.telestitch.talk.talking") and talk.get_attribute("aria-pressed") == "true"
    p.page.mouse.up()  # held: push-to-talk ends
    tap = p.js(TAKE_JS, "mic")
    wait_for(lambda: not p.js("window.telestitch.talk.talking"), 5, "talking to stop")
    time.sleep(0.5)
    status = audio(server)
    assert status["speaker"]["packets_in"] - before > 400  # 10 s of 20 ms frames: about 500
    assert status["speaker"]["state"] == "live" and ducked

    received = read_pcm(media["speaker"]).astype(np.float64)
    sent = operator_signal()[int(0.9 * SAMPLE_RATE) : int(3.4 * SAMPLE_RATE)]  # the syllables
    peak, at = correlation(sent, received)
    mic_pcm = np.asarray(tap["pcm"], np.float64)
    tap_peak, tap_at = correlation(sent, mic_pcm)
    # The same syllables, by the page's clock (its tap) and by the speaker's: a whole loop
    # apart or not, the delay is what is left over a whole number of loops.
    heard_ms = status["speaker"]["started_at"] * 1000 + at * 1000 / SAMPLE_RATE
    taken_ms = tap["t0_ms"] + tap_at * 1000 / SAMPLE_RATE
    delay_ms = (heard_ms - taken_ms) % (LOOP_S * 1000)
    print(
        f"\noperator to robot: correlation peak {peak:.3f} with the sent signal "
        f"(the page's own microphone track: {tap_peak:.3f}); delay from the page's microphone "
        f"track to the speaker {delay_ms:.0f} ms; {status['speaker']['packets_in'] - before} "
        f"packets in ({status['speaker']['dropped']} dropped; the speaker's queue "
        f"{status['speaker']['queued_ms']} ms at the end), microphone ducked by "
        f"{status['duck_db']} dB while the operator spoke"
    )
    assert peak >= MIN_CORRELATION
    assert delay_ms <= MAX_DELAY_MS


def test_robot_microphone_reaches_every_page(server, opened):
    """A driver's page and a view-only page both receive the robot's microphone: the
    strongest frequency of what they get is the mic file's. Both start muted."""
    for path in ("/", "/gui?view=1"):
        p = opened(path, token=path == "/")
        unmute = p.page.get_by_role("button", name="Unmute")
        assert p.js("window.telestitch.video.muted")
        unmute.click()
        assert not p.js("window.telestitch.video.muted")
        assert p.page.get_by_role("button", name="Mute").get_attribute("aria-pressed") == "true"
        p.js(RECORD_JS, "received")
        time.sleep(2.0)
        got = p.js(TAKE_JS, "received")
        pcm = np.asarray(got["pcm"], np.float64)[SAMPLE_RATE // 2 :]
        hz = dominant_hz(pcm)
        level = 20 * np.log10(max(np.sqrt(np.mean(pcm**2)) / 32768, 1e-9))
        print(
            f"\nrobot to operator ({path}): strongest frequency {hz:.1f} Hz (the mic file: "
            f"{MIC_HZ:.0f} Hz), level {level:.1f} dBFS over {pcm.size / SAMPLE_RATE:.1f} s"
        )
        assert hz == pytest.approx(MIC_HZ, abs=20)
    status = audio(server)
    assert status["packets_out"] > 0 and status["mic"]["level_dbfs"] > -20


def test_view_only_page_sends_nothing_and_has_no_talk(server, opened):
    p = opened("/?view=1", token=False)
    directions = p.js(
        "window.telestitch.stream.pc.getTransceivers()"
        ".map(t => [t.receiver.track.kind, t.direction])"
    )
    assert sorted(directions) == [["audio", "recvonly"], ["video", "recvonly"]], directions
    assert p.page.get_by_role("button", name="Talk").count() == 0
    assert p.page.get_by_role("button", name="Camera").count() == 0


#: A page that sends its microphone whatever its buttons say: its own peer connection, the
#: offer naming its control connection; with the token in the header only if ``token``.
ROGUE_JS = """async ({ token, url }) => {
  const media = await navigator.mediaDevices.getUserMedia({ audio: true });
  const pc = new RTCPeerConnection();
  pc.addTransceiver("video", { direction: "recvonly" });
  const audio = pc.addTransceiver(media.getAudioTracks()[0], { direction: "sendrecv" });
  await pc.setLocalDescription(await pc.createOffer());
  await new Promise((r) => { if (pc.iceGatheringState === "complete") r();
    pc.onicegatheringstatechange = () => pc.iceGatheringState === "complete" && r(); });
  const headers = { "Content-Type": "application/json" };
  if (token) headers["X-Telestitch-Token"] = token;
  const res = await fetch(url, { method: "POST", headers, body: JSON.stringify({
    sdp: pc.localDescription.sdp, type: "offer", client: window.telestitch.control.you }) });
  const answer = await res.json();
  await pc.setRemoteDescription({ sdp: answer.sdp, type: "answer" });
  window.__rogue = { pc, audio };
  const m = answer.sdp.split("m=audio")[1];
  return { uplink: answer.uplink,
           direction: (m.match(/a=(sendrecv|sendonly|recvonly|inactive)/) || [])[1] };
}"""
SENT_JS = """async () => {
  let sent = 0;
  (await window.__rogue.pc.getStats()).forEach((s) => {
    if (s.type === "outbound-rtp" && s.kind === "audio") sent = s.packetsSent; });
  return sent;
}"""


def test_the_server_refuses_audio_from_pages_that_may_not_talk(server, opened, media):
    """With a driver connected: (1) a page without the token offers its microphone: the
    server answers its audio "sendonly" (the browser sends nothing) and says why; (2) a page
    with the token that does not drive forces its microphone onto its audio sender: its
    packets arrive and the server drops them; the speaker gets none of either."""
    driver = opened("/?name=Ana")
    driving(driver)
    outsider = opened("/", token=False)
    before = audio(server)
    answer = outsider.js(ROGUE_JS, {"token": None, "url": server.url + "/api/webrtc/offer"})
    assert answer["direction"] == "sendonly", answer
    assert not answer["uplink"]["talk"] and "token" in answer["uplink"]["why"], answer
    time.sleep(2.0)
    assert outsider.js(SENT_JS) == 0

    bystander = opened("/")
    wait_for(lambda: bystander.js("window.telestitch.control.role") == "viewer", 10, "view only")
    assert bystander.page.get_by_role("button", name="Talk").is_disabled()
    bystander.js(
        """async () => {
          const t = window.telestitch.talk;
          const m = await navigator.mediaDevices.getUserMedia({ audio: true });
          await t.audioTx.sender.replaceTrack(m.getAudioTracks()[0]);
        }"""
    )
    wait_for(
        lambda: audio(server)["packets_refused"] - before["packets_refused"] > 50,
        10,
        "the bystander's packets to be refused",
    )
    after = audio(server)
    refused = after["packets_refused"] - before["packets_refused"]
    print(
        f"\nrefusals: the page without the token was answered {answer['direction']} "
        f"({answer['uplink']['why']}); the bystander's {refused} packets were dropped, the "
        f"speaker got {after['speaker']['packets_in'] - before['speaker']['packets_in']}"
    )
    assert after["speaker"]["packets_in"] == before["speaker"]["packets_in"]
    assert after["refused_offers"] > before["refused_offers"]


def test_the_robot_screen_shows_the_driver(server, opened):
    """/robot says nobody drives, then shows the driver's name, and decodes their camera
    (Chromium's fake camera: bright colours) once they turn it on; black again when off."""
    kiosk = opened("/robot", token=False)
    wait_for(
        lambda: kiosk.page.locator("#name").inner_text() == "nobody is driving",
        10,
        "nobody is driving",
    )
    driver = opened("/?name=Ana")
    driving(driver)
    wait_for(
        lambda: kiosk.page.locator("#name").inner_text() == "Ana is driving",
        10,
        "the driver's name",
    )
    camera = driver.page.get_by_role("button", name="Camera")
    camera.click()
    wait_for(lambda: audio(server)["face"]["camera"], 15, "the driver's camera on the server")
    f0 = kiosk.js("window.telestitch.stream.frames")
    time.sleep(3.0)
    frames = kiosk.js("window.telestitch.stream.frames") - f0
    bright = kiosk.js(
        """() => { const v = window.telestitch.video; const c = document.createElement('canvas');
          c.width = 64; c.height = 48; const g = c.getContext('2d');
          g.drawImage(v, 0, 0, 64, 48); const d = g.getImageData(0, 0, 64, 48).data;
          let s = 0; for (let i = 0; i < d.length; i += 4) s += d[i] + d[i+1] + d[i+2];
          return [s / (d.length / 4) / 3, v.videoWidth, v.videoHeight]; }"""
    )
    print(
        f"\nkiosk: {frames} frames of the driver's camera decoded in 3 s "
        f"({bright[1]}x{bright[2]}, mean brightness {bright[0]:.0f}/255); "
        f"{audio(server)['face']['frames_in']} received by the server"
    )
    assert frames >= 15 and bright[0] > 20
    assert kiosk.page.locator("#idle").is_hidden()
    camera.click()  # off
    wait_for(lambda: not audio(server)["face"]["camera"], 5, "the camera to be off")


def test_talk_toggles_and_space_stops(server, opened):
    """A tap (a click) on Talk toggles it, as Enter does; space, even on the focused Talk
    button, sends STOP and leaves Talk as it was."""
    p = opened("/")
    driving(p)
    talk = p.page.get_by_role("button", name="Talk")
    talk.click()  # a tap: talking until the next one
    wait_for(lambda: p.js("window.telestitch.talk.talking"), 5, "a tap to turn Talk on")
    time.sleep(0.6)  # longer than a push-to-talk hold: still on
    assert p.js("window.telestitch.talk.talking") and talk.get_attribute("aria-pressed") == "true"
    talk.click()
    wait_for(lambda: not p.js("window.telestitch.talk.talking"), 5, "a tap to turn Talk off")
    talk.focus()
    stops = p.js("window.telestitch.control.sent.stop || 0")
    p.page.keyboard.press("Space")
    assert p.js("window.telestitch.control.sent.stop || 0") == stops + 1
    assert not p.js("window.telestitch.talk.talking")
    p.page.keyboard.press("Enter")  # the keyboard's way to toggle
    wait_for(lambda: p.js("window.telestitch.talk.talking"), 5, "Enter to toggle Talk on")
    p.page.keyboard.press("Enter")
    wait_for(lambda: not p.js("window.telestitch.talk.talking"), 5, "Enter to toggle Talk off")


# --------------------------------------------------------------------------- lip sync

FLASH_AT_S = 0.5  # in each 2 s loop of the clip: the flash and the beep
CLIP_S = 2.0


def flash_clip(path: Path, image: np.ndarray, fps: int = 30) -> Path:
    """``image`` for CLIP_S s, its top-left quarter white for 100 ms from FLASH_AT_S and dark
    otherwise (so that the flash stands out)."""
    h, w = image.shape[:2]

    def flash(i: int, frame: np.ndarray) -> None:
        lit = FLASH_AT_S <= i / fps < FLASH_AT_S + 0.1
        frame[: h // 2, : w // 2] = 255 if lit else frame[: h // 2, : w // 2] // 4

    return write_video(path, image, int(CLIP_S * fps), fps, flash)


def beep_clip(path: Path) -> Path:
    out = np.zeros(int(CLIP_S * SAMPLE_RATE), np.int16)
    i = int(FLASH_AT_S * SAMPLE_RATE)
    beep = tone(1000.0, 0.1, 0.5)
    out[i : i + beep.size] = beep
    return write_wav(path, out)


def test_lip_sync_skew_is_measured(tmp_path, carpark, carpark_model_file, browser):
    """The flash and the beep are at the same instant of their clips, played on one clock:
    the page's beep (heard, Web Audio) minus its flash (shown) is the skew, printed."""
    ff, df = carpark
    srv = aligned_server(
        tmp_path,
        carpark_model_file,
        ff=f"file:{flash_clip(tmp_path / 'ff.mp4', ff)}",
        df=f"file:{write_video(tmp_path / 'df.mp4', df, frames=60)}",
        mic=f"file:{beep_clip(tmp_path / 'beep.wav')}",
    ).start()
    try:
        srv.wait_healthy()
        wait_for(lambda: srv.status()["output"]["mode"] == "stitched", 60, "stitched video")
        context = browser.new_context(viewport={"width": 1280, "height": 800})
        try:
            page = context.new_page()
            page.goto(srv.url + "/?view=1")
            wait_for(lambda: page.evaluate("window.telestitch.stream.frames > 30"), 60, "video")
            page.evaluate(RECORD_JS, "received")
            page.evaluate(FLASH_JS)
            time.sleep(12.0)
            heard = page.evaluate(TAKE_JS, "received")
            shown = np.asarray(page.evaluate("window.__flashes"))
        finally:
            context.close()
    finally:
        srv.stop()
        print(srv.log_tail(10))
    pcm = np.abs(np.asarray(heard["pcm"], np.float64))
    block = SAMPLE_RATE // 200  # 5 ms envelope
    env = pcm[: pcm.size // block * block].reshape(-1, block).max(axis=1)
    env_t = heard["t0_ms"] + np.arange(env.size) * 5.0
    beeps = onsets(env_t, env, 0.25 * env.max(), 1.0)
    lo, hi = np.percentile(shown[:, 1], [5, 99])
    flashes = onsets(shown[:, 0], shown[:, 1], (lo + hi) / 2, 1.0)
    skews = []
    for f in flashes:
        near = [b - f for b in beeps if abs(b - f) < CLIP_S * 500]
        if near:
            skews.append(min(near, key=abs))
    worst = max((abs(s) for s in skews), default=float("nan"))
    print(
        f"\nlip sync: {len(skews)} flash/beep pairs, audio minus video skew ms "
        f"{[round(s) for s in skews]}; median {np.median(skews) if skews else float('nan'):.0f} "
        f"ms, largest {worst:.0f} ms (target <= {LIP_SYNC_TARGET_MS:.0f} ms; positive: the "
        "sound is late)"
    )
    assert len(skews) >= 3, (flashes, beeps)
