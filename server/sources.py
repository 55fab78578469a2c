"""Camera sources: one reader thread per camera keeps only its newest frame and capture time.

V4L2 devices, RTSP streams and video files are read through PyAV (low-latency options for the
live ones; files paced in real time on one clock, so that recordings made together play in
step, and looping); ``demo`` renders the FF and DF views of a
ground-truth virtual rig (``stitching.scenes``) from a robot pose. A camera that drops is
reopened with exponential backoff; its state (live / reconnecting / failed: why) and fps are
published in :meth:`CameraFeed.status`. Every camera's frames are handed on at the working size
(``process_width``), decoded no larger than that needs (:mod:`server.decoding`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .camera_uri import CameraSpec
from .decoding import StreamDecoder, working_size
from .playback import PlaybackClock
from .settings import Settings
from .stats import Timings

log = logging.getLogger(__name__)

#: A camera that has been down this long (or never came up) is reported as failed.
FAILED_AFTER_S = 10.0


class CameraState(StrEnum):
    STARTING = "starting"
    LIVE = "live"
    RECONNECTING = "reconnecting"
    FAILED = "failed"
    STOPPED = "stopped"


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded camera frame: BGR uint8 (H, W, 3); ``captured`` is ``time.time()`` when the
    frame was captured (received, for network cameras); ``seq`` counts the camera's frames."""

    image: np.ndarray
    captured: float
    seq: int


class FrameBus:
    """Wakes the stitching feeder whenever any camera has a new frame."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._version = 0

    def notify(self) -> None:
        with self._cond:
            self._version += 1
            self._cond.notify_all()

    @property
    def version(self) -> int:
        return self._version

    def wait(self, seen: int, timeout: float) -> int:
        """Block until the version differs from ``seen`` (or timeout); the current version."""
        with self._cond:
            self._cond.wait_for(lambda: self._version != seen, timeout)
            return self._version


class RateMeter:
    """Events per second over a sliding window."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque()
        self._lock = threading.Lock()

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._times.append(now)
            while self._times and now - self._times[0] > self.window_s:
                self._times.popleft()

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        with self._lock:
            while self._times and now - self._times[0] > self.window_s:
                self._times.popleft()
            n = len(self._times)
            if n < 2:
                return 0.0
            span = max(now - self._times[0], self._times[-1] - self._times[0], 1e-6)
            return (n - 1) / span if now - self._times[-1] < 1.0 else n / self.window_s


class CameraFeed:
    """The newest frame of one camera and its state; written by its reader thread."""

    def __init__(
        self, name: str, spec: CameraSpec, bus: FrameBus | None = None, process_width: int = 0
    ) -> None:
        self.name = name
        self.spec = spec
        self.bus = bus
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._seq = 0
        self.state = CameraState.STARTING
        self.error: str | None = None
        self.reconnects = 0
        self.meter = RateMeter()
        self.state_since = time.monotonic()
        #: Frames are handed on at the working size (:func:`server.decoding.working_size`).
        self.process_width = process_width
        self.pushed_size: tuple[int, int] | None = None  # before the resize, if any
        self.decoder: StreamDecoder | None = None  # a PyAV source's, while it reads
        self.decode_ms = Timings()
        self.resample_ms = Timings()

    def push(self, image: np.ndarray, captured: float) -> None:
        """The camera's newest frame; ``image`` is resized to the working size unless it is
        at it already (a PyAV source's are: its decoder resampled them)."""
        h, w = image.shape[:2]
        self.pushed_size = (w, h)
        size = working_size((w, h), self.process_width)
        if size != (w, h):
            t0 = time.perf_counter()
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            self.resample_ms.add(1e3 * (time.perf_counter() - t0))
        with self._lock:
            self._seq += 1
            self._frame = Frame(image, captured, self._seq)
        self.meter.tick()
        if self.state is not CameraState.LIVE:
            self.set_state(CameraState.LIVE)
        if self.bus is not None:
            self.bus.notify()

    def set_state(self, state: CameraState, error: str | None = None) -> None:
        if error is not None:  # FFmpeg's reasons quote the URL, password and all
            error = self.spec.hide(error)
        if state is not self.state:
            shown = f": {error}" if error else ""
            log.info("camera %s (%s): %s%s", self.name, self.spec.shown, state, shown)
            self.state_since = time.monotonic()
        if state is CameraState.RECONNECTING and self.state is CameraState.LIVE:
            self.reconnects += 1
        self.state = state
        self.error = error if state is not CameraState.LIVE else None
        if self.bus is not None:
            self.bus.notify()

    def latest(self) -> Frame | None:
        with self._lock:
            return self._frame

    def fresh(self, max_age_s: float, now: float | None = None) -> Frame | None:
        """The newest frame if the camera is live and the frame younger than ``max_age_s``."""
        frame = self.latest()
        now = time.time() if now is None else now
        if frame is None or self.state is not CameraState.LIVE:
            return None
        return frame if now - frame.captured <= max_age_s else None

    def status(self) -> dict[str, Any]:
        frame = self.latest()
        decoder = self.decoder
        return {
            "uri": self.spec.shown,
            "kind": self.spec.kind,
            "state": str(self.state),
            "error": self.error,
            "fps": round(self.meter.rate(), 2),
            "frames": self._seq,
            "reconnects": self.reconnects,
            "size": _size(self.pushed_size if decoder is None else decoder.camera_size),
            # What the decoder made (MJPEG at 1/2**lowres) and what is handed on to stitch.
            "codec": None if decoder is None else decoder.codec,
            "decoder": None if decoder is None else decoder.library,
            "lowres": 0 if decoder is None else decoder.lowres,
            "decoded_size": None if decoder is None else _size(decoder.decoded_size),
            "frame_size": None if frame is None else [frame.image.shape[1], frame.image.shape[0]],
            "age_s": None if frame is None else round(time.time() - frame.captured, 3),
        }

    def stages(self) -> dict[str, dict[str, Any]]:
        """ms per frame of decoding and of resampling to the working size."""
        return {"decode": self.decode_ms.summary(), "resample": self.resample_ms.summary()}


def _size(size: tuple[int, int] | None) -> list[int] | None:
    return None if size is None else list(size)


class SourceStopped(Exception):
    pass


class Source(threading.Thread):
    """A reader thread for one or more feeds: opens the camera, reads, and on any error reopens
    it with exponential backoff (``reconnect_min_s`` doubling up to ``reconnect_max_s``)."""

    def __init__(self, feeds: list[CameraFeed], settings: Settings) -> None:
        super().__init__(name=f"camera-{'+'.join(f.name for f in feeds)}", daemon=True)
        self.feeds = feeds
        self.settings = settings
        self._stop_event = threading.Event()
        self.attempts = 0

    def stop(self) -> None:
        self._stop_event.set()

    @property
    def stopping(self) -> bool:
        return self._stop_event.is_set()

    def frames(self) -> Iterator[None]:
        """Open the camera and push frames to the feeds, yielding after each; raise on error."""
        raise NotImplementedError

    def run(self) -> None:
        delay = self.settings.reconnect_min_s
        down_since = time.monotonic()
        ever_live = False
        while not self.stopping:
            self.attempts += 1
            got = False
            try:
                for _ in self.frames():
                    if not got:
                        got = ever_live = True
                        delay = self.settings.reconnect_min_s
                    if self.stopping:
                        break
                if self.stopping:
                    break
                error = "the stream ended"
            except SourceStopped:
                break
            except Exception as exc:  # any camera error: report it and reopen
                error = describe_error(exc)
                if self.stopping:
                    break
            now = time.monotonic()
            if got:
                down_since = now
            failed = not ever_live or now - down_since > FAILED_AFTER_S
            for feed in self.feeds:
                feed.set_state(CameraState.FAILED if failed else CameraState.RECONNECTING, error)
            self._stop_event.wait(delay)
            delay = min(delay * 2, self.settings.reconnect_max_s)
        for feed in self.feeds:
            feed.set_state(CameraState.STOPPED)


def describe_error(exc: BaseException) -> str:
    """A short human reason for a camera error."""
    text = str(exc).strip() or type(exc).__name__
    name = type(exc).__name__
    if name not in text and not isinstance(exc, OSError | RuntimeError):
        text = f"{name}: {text}"
    return text


class PyAVSource(Source):
    """V4L2, RTSP or a video file through PyAV (FFmpeg)."""

    def __init__(
        self, feed: CameraFeed, settings: Settings, clock: PlaybackClock | None = None
    ) -> None:
        super().__init__([feed], settings)
        self.spec = feed.spec
        self.clock = clock or PlaybackClock()

    def open(self) -> Any:
        import av

        s = self.settings
        kind, target = self.spec.kind, self.spec.target
        timeout = (max(s.read_timeout_s, 2.0), s.read_timeout_s)
        if kind == "v4l2":
            if not Path(target).exists():
                raise FileNotFoundError(f"cannot open {target}: no such device")
            options = {"video_size": f"{s.width}x{s.height}", "framerate": str(s.fps)}
            if s.v4l2_format:
                options["input_format"] = s.v4l2_format
            return av.open(target, format="v4l2", options=options, timeout=timeout)
        if kind == "rtsp":
            options = {
                "rtsp_transport": "tcp",
                "fflags": "nobuffer",
                "flags": "low_delay",
                "max_delay": "200000",
                "analyzeduration": "100000",
                "probesize": "32768",
            }
            return av.open(target, options=options, timeout=timeout)
        if kind == "file":
            if not Path(target).is_file():
                raise FileNotFoundError(f"cannot open {target}: no such file")
            return av.open(target)
        raise ValueError(f"PyAVSource cannot read {self.spec.uri}")

    def frames(self) -> Iterator[None]:
        feed = self.feeds[0]
        container = self.open()
        try:
            stream = container.streams.video[0]
            live = self.spec.kind != "file"
            decoder = StreamDecoder(
                stream, self.settings.process_width, live, feed.decode_ms, feed.resample_ms
            )
            feed.decoder = decoder
            if live:
                for frame in decoder.frames(container):
                    captured = time.time()
                    feed.push(decoder.image(frame), captured)
                    yield
                    if self.stopping:
                        return
                return
            yield from self._play_file(container, decoder, feed)
        finally:
            container.close()

    def _play_file(
        self, container: Any, decoder: StreamDecoder, feed: CameraFeed
    ) -> Iterator[None]:
        """A file in real time on the service's playback clock, looping without a gap: at its
        end it seeks back to the start and its clock runs on by the clip's length."""
        stream = decoder.stream
        period = 1.0 / float(stream.average_rate or stream.guessed_rate or self.settings.fps)
        offset = self.clock.join(period)  # timeline seconds before this playback's first frame
        while not self.stopping:
            first: float | None = None
            last = 0.0
            count = 0
            for frame in decoder.frames(container):
                t = frame.time if frame.time is not None else count * period
                if first is None:
                    first = t
                last = t - first
                count += 1
                image = decoder.image(frame)
                now = time.monotonic()
                due = self.clock.origin() + offset + last
                if due > now:
                    if self._stop_event.wait(min(due - now, 1.0)):
                        return
                elif now - due > PlaybackClock.MAX_LAG_S:  # too slow to keep up
                    self.clock.hold(now - due)
                # Stamped with the time the frame is due, not the moment this thread got to
                # it: the frames of both clips due together carry one capture time.
                feed.push(image, self.clock.wall_time(due))
                yield
                if self.stopping:
                    return
            if not count:
                raise RuntimeError(f"{self.spec.target}: no video frames")
            offset += last + period
            container.seek(0)


PoseProvider = Callable[[], tuple[float, float, float]]


class DemoSource(Source):
    """Renders the demo rig's FF and DF views at ``fps`` from the robot pose ``pose()`` gives
    (the robot driver's, so driving moves the view; the origin without one), in a render
    process of its own (see :mod:`server.demo`)."""

    def __init__(
        self,
        feeds: dict[str, CameraFeed],
        settings: Settings,
        rig: str = "",
        pose: PoseProvider | None = None,
    ) -> None:
        super().__init__(list(feeds.values()), settings)
        self.named = feeds
        self.rig = rig
        self.pose = pose or (lambda: (0.0, 0.0, 0.0))
        self.last_render_ms = 0.0

    def frames(self) -> Iterator[None]:
        from .demo import DemoRenderer

        renderer = DemoRenderer(self.rig, tuple(self.settings.demo_size))
        try:
            period = 1.0 / self.settings.fps
            due = time.monotonic()
            last: tuple | None = None
            views: dict[str, np.ndarray] = {}
            while not self.stopping:
                captured = time.time()
                pose = tuple(round(float(v), 6) for v in self.pose())
                if pose != last:  # a still robot's cameras see the same picture
                    ff, df = renderer.render(pose)
                    self.last_render_ms = renderer.last_ms
                    views, last = {"ff": ff, "df": df}, pose
                for name, feed in self.named.items():
                    feed.push(views[name], captured)
                yield
                due += period
                wait = due - time.monotonic()
                if wait > 0:
                    if self._stop_event.wait(wait):
                        return
                elif wait < -period:
                    due = time.monotonic()  # slower than fps: do not try to catch up
        finally:
            renderer.close()


def make_sources(
    settings: Settings, bus: FrameBus, pose: PoseProvider | None = None
) -> tuple[dict[str, CameraFeed], list[Source]]:
    """The two feeds ("ff", "df") and the reader threads (not started) that fill them."""
    specs = settings.cameras
    feeds = {
        name: CameraFeed(name, spec, bus, settings.process_width) for name, spec in specs.items()
    }
    sources: list[Source] = []
    demo: dict[str, dict[str, CameraFeed]] = {}
    clock = PlaybackClock()  # files play in step
    for name, spec in specs.items():
        if spec.kind == "demo":
            demo.setdefault(spec.target, {})[name] = feeds[name]
        else:
            sources.append(PyAVSource(feeds[name], settings, clock))
    for rig, named in demo.items():
        sources.append(DemoSource(named, settings, rig=rig, pose=pose))
    return feeds, sources
