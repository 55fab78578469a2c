"""Beyond one machine (issue 16): the service publishes the FDF video once, as RTP, to a real
Janus on loopback (only its streaming plugin and HTTP transport, configured by the test in a
folder of its own), and a real Chromium page, the product's web/janus.html, plays it through
Janus with Janus's REST API. The page counts the frames it presents and reads the latency
probe stamped into them (it survives Janus: it is in the pixels).

The cameras are two looping clips of the real carpark pair, as a robot's are cameras: the
embedded demo's renderer would take a share of the two cores that no robot spends (with it,
the page saw 26.5 fps through Janus; with the clips 29.1-29.3, 2026-12-24)."""

from __future__ import annotations

import time

import pytest

from .harness import CHROMIUM, chromium, file_server, require, wait_for
from .netpeers import Janus

pytestmark = [pytest.mark.browser, pytest.mark.slow]

SECONDS = 6.0
WINDOW = """(since) => {
  const t = window.telestitch.stream.frameTimes.filter((x) => x >= since);
  const lat = window.telestitch.probe.all.filter((x) => x[0] >= since).map((x) => x[1]);
  lat.sort((a, b) => a - b);
  const pct = (p) => lat.length ? lat[Math.min(lat.length - 1, Math.floor(p * lat.length))] : null;
  return {frames: t.length, span: t.length > 1 ? (t.at(-1) - t[0]) / 1000 : 0,
          p50: pct(0.5), p95: pct(0.95), probed: lat.length};
}"""


@pytest.fixture
def janus(tmp_path):
    server = Janus(tmp_path / "janus")
    try:
        yield server
    finally:
        server.stop()


def test_a_page_plays_the_fdf_video_through_janus(tmp_path, janus, carpark_videos):
    require(CHROMIUM, "chromium")

    server = file_server(
        tmp_path,
        carpark_videos,
        sfu_rtp=f"127.0.0.1:{janus.video_port}",
        latency_probe=1,
    ).start()
    try:
        server.wait_healthy()
        # The demo's first alignment done: it would take the CPU the measurement needs.
        wait_for(lambda: server.status()["model"], 120, "the demo's initial alignment", 0.5)
        with chromium() as browser:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            asked_before = server.status()["sfu"]["keyframe_requests"]
            page.goto(f"{server.url}/janus.html?janus={janus.api}&id=1")
            wait_for(
                lambda: page.evaluate("window.telestitch.stream.frames") > 30,
                60,
                "frames through Janus",
            )
            asked = server.status()["sfu"]["keyframe_requests"] - asked_before
            time.sleep(2.0)  # warm-up
            since = page.evaluate("performance.timeOrigin + performance.now()")
            seq0, t0 = server.status()["output"]["seq"], time.monotonic()
            time.sleep(SECONDS)
            seen = page.evaluate(WINDOW, since)
            produced = (server.status()["output"]["seq"] - seq0) / (time.monotonic() - t0)
            size = page.evaluate(
                "[window.telestitch.video.videoWidth, window.telestitch.video.videoHeight]"
            )
            status = server.status()
    finally:
        server.stop()
        print(server.log_tail(20))
        print(janus.tail(15))
    fps = (seen["frames"] - 1) / seen["span"] if seen["span"] else 0.0
    print(
        f"through Janus: {fps:.1f} fps over {seen['span']:.1f} s, video {size}; "
        f"capture-to-display latency p50 {seen['p50']} ms, p95 {seen['p95']} ms "
        f"({seen['probed']} frames probed); the service stitched {produced:.1f} fps; Janus "
        f"asked for {asked} keyframes"
    )
    # The robot sends one stream (the SFU is its encoder's only viewer), Janus serves the page.
    assert status["encoders"] == {"VP8": 1} and status["peers"] == 0, status["encoders"]
    assert size == status["output"]["size"]
    # The video plays through Janus, not as a slideshow: at least half of what the service
    # stitched (what Janus was given). The frame rate itself is a figure, printed above: on
    # this 2-core host the service, Janus and Chromium share the cores, so a bound on it
    # would measure the host.
    assert fps >= 0.5 * produced, (seen, produced)
    # Janus asked the robot for a keyframe for its new viewer (RTCP PLI or FIR to the source
    # that sends it sender reports), rather than leaving it to wait for the periodic one.
    assert asked >= 1, status["sfu"]
    assert seen["probed"] > 0 and seen["p95"] > 0
