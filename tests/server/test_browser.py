"""Real browser: headless Chromium (Debian's /usr/bin/chromium through Playwright) opens `/`
of the service running the demo and keeps decoding its video for 10 s, with a second page
playing at the same time, both from one encoder. The frames are counted in the page with
requestVideoFrameCallback (web/js/stream.js). How fast is `telestitch bench serve`'s to
measure, not this test's."""

from __future__ import annotations

import time

import pytest

from .harness import (
    CHROMIUM,
    CHROMIUM_FLAGS,
    ServerProcess,
    file_server,
    playing_page,
    require,
    wait_for,
)

pytestmark = pytest.mark.browser

SECONDS = 10.0


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    server = ServerProcess(d / "state", d / "server.log", latency_probe=1).start()
    try:
        server.wait_healthy()
        # First start: no saved model, so the service aligns on its first good demo pair.
        wait_for(
            lambda: server.status()["model"],
            120,
            "the initial alignment of the demo (see status.alignment.notice)",
            interval=0.5,
        )
        yield server
    finally:
        server.stop()
        print(server.log_tail(20))


def _frames(page) -> int:
    return page.evaluate("window.telestitch.stream.frames")


def test_demo_plays_in_two_pages(demo_server):
    require(CHROMIUM, "chromium")
    from playwright.sync_api import sync_playwright

    url = demo_server.url + "/"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS)
        try:
            pages = [browser.new_page(viewport={"width": 1280, "height": 800}) for _ in range(2)]
            for page in pages:
                page.goto(url)
            for i, page in enumerate(pages):
                wait_for(
                    lambda page=page: page.evaluate(
                        "window.telestitch && window.telestitch.stream.state === 'connected'"
                    ),
                    60,
                    f"page {i} to connect",
                )
                wait_for(lambda page=page: _frames(page) > 10, 30, f"page {i}'s first frames")
            # The server answered as DTLS server (docs/design.md pitfalls): its answer is passive.
            answer = pages[0].evaluate("window.telestitch.stream.pc.remoteDescription.sdp")
            assert "a=setup:passive" in answer
            time.sleep(2.0)  # warm-up
            start = [_frames(p) for p in pages]
            t0 = time.monotonic()
            status_during = []
            while time.monotonic() - t0 < SECONDS:
                time.sleep(1.0)
                status_during.append(demo_server.status())
            end = [_frames(p) for p in pages]
            elapsed = time.monotonic() - t0
            fps = [(e - s) / elapsed for s, e in zip(start, end, strict=True)]
            size = pages[0].evaluate(
                "[document.getElementById('video').videoWidth,"
                " document.getElementById('video').videoHeight]"
            )
            probe = pages[0].evaluate(
                "({n: window.telestitch.probe.decoded,"
                " p50: window.telestitch.probe.percentile(0.5),"
                " p95: window.telestitch.probe.percentile(0.95)})"
            )
            print(f"browser fps over {elapsed:.1f} s: {fps}; video {size}; latency {probe}")
        finally:
            browser.close()
    assert all(s["viewers"] == 2 for s in status_during[1:]), [s["viewers"] for s in status_during]
    # Both pages are fed by one VP8 encoder (issue 16).
    assert all(s["encoders"] == {"VP8": 2} for s in status_during), status_during[-1]["encoders"]
    assert all(s["output"]["mode"] == "stitched" for s in status_during)
    assert size == status_during[-1]["output"]["size"]
    # Liveness, not speed: each page went on decoding new frames through the whole run.
    for i, (s, e) in enumerate(zip(start, end, strict=True)):
        assert e - s >= SECONDS, f"page {i} decoded {e - s} frames in {elapsed:.1f} s: {fps}"
    # The latency probe is read back from the displayed frames, and capture precedes display.
    assert probe["n"] > 0 and probe["p50"] > 0


def test_h264_plays_too(tmp_path, carpark_videos):
    """With H.264 as the only codec offered, Chromium negotiates and decodes it."""
    with playing_page(file_server(tmp_path, carpark_videos, codecs='["H264"]'), 30) as page:
        codec = page.evaluate(
            """async () => {
                const stats = await window.telestitch.stream.pc.getStats();
                // The received video's codec (the page may send audio and a camera too).
                let codecId = null;
                stats.forEach((r) => {
                    if (r.type === 'inbound-rtp' && r.kind === 'video') codecId = r.codecId;
                });
                return codecId === null ? null : stats.get(codecId).mimeType;
            }"""
        )
    assert codec == "video/H264"
