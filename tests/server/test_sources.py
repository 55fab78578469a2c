"""Camera sources: files paced and looping, the demo, reconnection with backoff, and cameras
that never open reported as such (naming the device)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import numpy as np
import pytest

from server.camera_uri import parse_camera_uri
from server.settings import load_settings
from server.sources import (
    CameraFeed,
    CameraState,
    DemoSource,
    FrameBus,
    PlaybackClock,
    PyAVSource,
    Source,
    make_sources,
)

from .harness import free_port, wait_for


@pytest.fixture
def settings(tmp_path):
    return load_settings(state_dir=tmp_path, reconnect_min_s=0.05, reconnect_max_s=0.2)


def _run(source: Source, until, timeout: float, what: str):
    source.start()
    try:
        return wait_for(until, timeout, what)
    finally:
        source.stop()
        source.join(timeout=10)


@pytest.mark.slow
def test_file_source_is_paced_and_loops(settings, carpark_videos):
    settings = settings.model_copy(update={"ff": f"file:{carpark_videos['ff']}"})
    feeds, sources = make_sources(settings, FrameBus())
    feed = feeds["ff"]
    source = next(s for s in sources if isinstance(s, PyAVSource))
    # A 30-frame, one-second clip: past 45 frames it has looped.
    _run(source, lambda: feed.status()["frames"] >= 45, 30, "the clip to loop")
    st = feed.status()
    elapsed = time.monotonic() - feed.state_since
    assert st["size"] == [640, 480] and feed.reconnects == 0
    # Paced in real time: unpaced, a 640x480 clip decodes hundreds of frames per second.
    assert st["frames"] <= 45 + 30 * (elapsed + 1)


def _push_times(feed: CameraFeed) -> list[float]:
    """The capture time of every frame ``feed`` gets from now on."""
    times: list[float] = []
    push = feed.push

    def recording(image, captured):
        times.append(captured)
        push(image, captured)

    feed.push = recording
    return times


@pytest.mark.slow
@pytest.mark.parametrize("df_later_s", [0.05, 0.75])
def test_file_sources_play_in_step(settings, carpark_videos, df_later_s):
    """FF and DF clips play on one timeline: DF starts 1.5 and 22.5 frame periods after FF
    here. Started soon after FF, DF catches up with it; started later, it joins on FF's next
    frame tick. Either way each DF frame is due (and stamped) at the very time of an FF frame,
    where without the shared clock they would be a fraction of a period apart."""
    settings = settings.model_copy(
        update={"ff": f"file:{carpark_videos['ff']}", "df": f"file:{carpark_videos['df']}"}
    )
    feeds, sources = make_sources(settings, FrameBus())
    times = {n: _push_times(feeds[n]) for n in ("ff", "df")}
    ff_source, df_source = sources
    ff_source.start()
    try:
        wait_for(lambda: len(times["ff"]) >= 2, 30, "FF frames")
        time.sleep(df_later_s)
        _run(df_source, lambda: len(times["df"]) >= 40, 30, "DF frames")
    finally:
        ff_source.stop()
        ff_source.join(timeout=10)
    ff = np.array(times["ff"])
    df = np.array(times["df"][5:])  # after catching up
    skew_ms = 1000 * np.abs(df[:, None] - ff[None, :]).min(axis=1)
    assert skew_ms.max() < 1e-3, f"DF frames up to {skew_ms.max():.3f} ms off FF's timeline"


def test_the_playback_clock_waits_for_a_slow_source():
    clock = PlaybackClock()
    origin = clock.origin()
    assert clock.join(1 / 30) == 0.0 and clock.origin() == origin
    clock.hold(0.8)  # a source 0.8 s behind: the timeline starts 0.8 s later for every source
    assert clock.origin() == pytest.approx(origin + 0.8)
    late = PlaybackClock()
    late._origin = time.monotonic() - 1.01  # a file reopened 1.01 s after the start
    assert late.join(0.1) == pytest.approx(1.1)


@pytest.mark.slow
def test_demo_source_renders_both_cameras(settings):
    bus = FrameBus()
    feeds, sources = make_sources(settings, bus)
    (source,) = sources
    assert isinstance(source, DemoSource) and set(source.named) == {"ff", "df"}
    _run(source, lambda: min(f.status()["frames"] for f in feeds.values()) >= 5, 60, "demo frames")
    ff, df = feeds["ff"].latest(), feeds["df"].latest()
    assert ff.image.shape == df.image.shape == (480, 640, 3)
    assert ff.captured == df.captured  # one rig, one shutter
    assert ff.image.std() > 10 and df.image.std() > 10


@pytest.mark.parametrize(
    ("uri", "words"),
    [
        ("v4l2:/dev/video97", ["/dev/video97", "no such device"]),
        ("file:/nonexistent/clip.mp4", ["/nonexistent/clip.mp4", "no such file"]),
        ("rtsp://127.0.0.1:{port}/cam", ["refused"]),
    ],
)
def test_a_camera_that_never_opens_is_failed_naming_it(settings, uri, words):
    settings = settings.model_copy(update={"df": uri.format(port=free_port())})
    feeds, sources = make_sources(settings, FrameBus())
    source = next(s for s in sources if isinstance(s, PyAVSource))
    feed = feeds["df"]
    error = _run(
        source,
        lambda: feed.state is CameraState.FAILED and source.attempts >= 2 and feed.error,
        30,
        "the camera to be reported failed",
    )
    assert feed.latest() is None
    for word in words:
        assert word.lower() in error.lower(), error


class _Flaky(Source):
    """Fails ``fails`` times, then delivers ``frames`` frames, then fails again."""

    def __init__(self, feed, settings, fails: int, frames: int):
        super().__init__([feed], settings)
        self.fails, self.frames_left = fails, frames
        self.delays: list[float] = []
        self.states: list[str] = []
        self._stop_event.wait = self._fake_wait  # no real waiting in this test

    def _fake_wait(self, timeout=None):
        self.delays.append(timeout)
        self.states.append(str(self.feeds[0].state))
        if len(self.delays) > 12:
            self.stop()
        return self.stopping

    def frames(self) -> Iterator[None]:
        if self.fails > 0 or not self.frames_left:
            self.fails -= 1
            raise ConnectionRefusedError(111, "Connection refused")
        for _ in range(self.frames_left):
            self.feeds[0].push(np.zeros((8, 8, 3), np.uint8), time.time())
            yield
        self.frames_left = 0  # then it drops for good


def test_reconnects_with_exponential_backoff(settings):
    feed = CameraFeed("ff", settings.cameras["ff"])
    src = _Flaky(feed, settings, fails=4, frames=3)
    src.run()  # in this thread
    # Never live yet: failed; the delays double from 0.05 up to the 0.2 cap.
    assert src.states[:4] == ["failed"] * 4
    assert src.delays[:4] == pytest.approx([0.05, 0.1, 0.2, 0.2])
    # After it was live, a drop is "reconnecting" and the backoff starts again from the minimum.
    assert src.states[4:6] == ["reconnecting"] * 2
    assert src.delays[4:7] == pytest.approx([0.05, 0.1, 0.2])
    assert feed.reconnects == 1 and feed.status()["frames"] == 3
    assert feed.state is CameraState.STOPPED


def test_an_rtsp_password_never_shows_in_status_or_errors():
    from server.sources import CameraFeed, CameraState

    spec = parse_camera_uri("rtsp://admin:hunter2@10.0.0.5:554/stream1")
    feed = CameraFeed("ff", spec)
    feed.set_state(CameraState.RECONNECTING, f"{spec.uri}: Connection refused")
    st = feed.status()
    assert "hunter2" not in json.dumps(st)
    assert st["uri"] == "rtsp://admin:***@10.0.0.5:554/stream1"
    assert st["error"] == "rtsp://admin:***@10.0.0.5:554/stream1: Connection refused"
