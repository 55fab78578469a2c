"""The stitching worker's driver in the service process: :class:`WorkerClient` runs the worker
(``server.worker.process``) and feeds it the newest pairs from a thread of its own.

Both sides are double-buffered: the client fills one input slot while the worker reads the
other, and copies one output slot out while the worker writes the other. Newest wins: the
client only ever hands the worker the newest pair when it is free; frames in between are
dropped, never queued. A worker that dies (or hangs) is restarted with the current model.
"""

from __future__ import annotations

import concurrent.futures
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..child import ChildFailed, ChildProcess, SharedBlock, reason
from ..pairing import NAMES, Pair, Pairer, PairGate
from ..sources import FrameBus, RateMeter
from ..stats import Timings, percentiles
from .process import worker_main
from .protocol import (
    IN_CAPACITY,
    Crash,
    Job,
    Layout,
    Load,
    ModelRef,
    ModelReport,
    Stitched,
    StitchFailed,
)

log = logging.getLogger(__name__)

#: A job taking longer than this means the worker hangs: it is killed and restarted.
JOB_TIMEOUT_S = 10.0
#: Without camera frames the worker still renders the notice this often (frames per second).
IDLE_FPS = 4.0


@dataclass
class OutputFrame:
    """One FDF frame for the viewers: I420 pixels (H * 3 / 2, W) and where it came from."""

    i420: np.ndarray
    size: tuple[int, int]
    seq: int
    captured: float | None
    published: float
    mode: str
    model_id: str | None
    stitch_ms: float
    video_frame: Any = None  # av.VideoFrame made from i420 (once, for every viewer)

    def bgr(self) -> np.ndarray:
        from ..compose import i420_to_bgr

        return i420_to_bgr(self.i420)


@dataclass
class WorkerStats:
    frames: int = 0
    errors: int = 0
    restarts: int = 0
    last_error: str | None = None
    mode: str = "starting"
    ms: deque = field(default_factory=lambda: deque(maxlen=300))
    #: Capture-time difference of the two frames of each stitched pair (ms): unsynchronised
    #: cameras add it to the latency (the pair is as old as its older frame).
    skew_ms: deque = field(default_factory=lambda: deque(maxlen=300))
    meter: RateMeter = field(default_factory=RateMeter)
    #: Per frame: the pair copied into shared memory, the worker's composition and output
    #: (scaling, banner, I420), the FDF frame copied out of shared memory.
    copy_in: Timings = field(default_factory=Timings)
    stitch: Timings = field(default_factory=Timings)
    output: Timings = field(default_factory=Timings)
    copy_out: Timings = field(default_factory=Timings)


@dataclass
class _InFlight:
    job: Job
    sent: float  # monotonic


class _Feed:
    """The feeder's state between two worker (re)starts: which slot is next, what the worker
    is stitching, when a pair was last handed over."""

    def __init__(self, pair_window_s: float) -> None:
        self.gate = PairGate(pair_window_s)
        self.slot = 0
        self.last_sent = 0.0
        self.in_flight: _InFlight | None = None

    def due(self, pair: Pair, now: float) -> tuple[bool, float]:
        """Whether to hand ``pair`` over now (new enough, or the idle notice is due), else
        how long to wait at most."""
        ready, wait = self.gate.ready(pair, now)
        idle = not any(pair.key) and now - self.last_sent >= 1.0 / IDLE_FPS
        return ready or idle, wait


class WorkerClient:
    """Runs the worker process and feeds it the newest pairs from a thread of its own.

    ``on_frame(OutputFrame)`` is called from that thread for every stitched frame;
    ``notice()`` may add a line to the banner (e.g. that the cameras are being aligned).
    """

    def __init__(
        self,
        pairer: Pairer,
        bus: FrameBus,
        on_frame: Callable[[OutputFrame], None],
        *,
        output_max: tuple[int, int] = (1280, 1280),
        process_width: int = 640,
        latency_probe: bool = False,
        notice: Callable[[], str | None] | None = None,
        make_video_frame: bool = True,
        pair_window_s: float = 0.04,
    ) -> None:
        self.pairer = pairer
        self.bus = bus
        self.on_frame = on_frame
        self.notice = notice or (lambda: None)
        self.make_video_frame = make_video_frame
        self.pair_window_s = pair_window_s
        out_capacity = output_max[0] * output_max[1] * 3 // 2
        self._in_shm = SharedBlock(4 * IN_CAPACITY)
        self._out_shm = SharedBlock(2 * out_capacity)
        self.layout = Layout(
            self._in_shm.name,
            self._out_shm.name,
            IN_CAPACITY,
            out_capacity,
            output_max,
            process_width,
            latency_probe,
        )
        self.stats = WorkerStats()
        self.model: ModelRef | None = None  # the model in use (reloaded after a restart)
        self._loading: dict[str, tuple[ModelRef, concurrent.futures.Future]] = {}
        self._cancelled: set[str] = set()  # loads given up on (the worker may still swap)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._child = ChildProcess(worker_main, "telestitch-worker")
        self._up = False  # the worker said it is ready, and has not died since
        self._seq = 0

    @property
    def pid(self) -> int | None:
        return self._child.pid

    # -- public
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="stitch-feeder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.bus.notify()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._kill()
        self._in_shm.close()
        self._out_shm.close()

    def load_model(self, model_id: str, path: str) -> concurrent.futures.Future:
        """Have the worker load, check and swap in the model at ``path``; the future resolves
        to the worker's :class:`ModelReport` once the swap happened or was refused. A worker
        that is down (or dies meanwhile) is asked again when it is back."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        ref = ModelRef(model_id, path)
        with self._lock:
            self._loading[model_id] = (ref, fut)
            if self._up:
                self._send(Load(ref))
        return fut

    def cancel_load(self, model_id: str) -> None:
        """Give up on a load: should the worker swap that model in all the same, it is asked
        for the model in use again."""
        with self._lock:
            if self._loading.pop(model_id, None) is not None:
                self._cancelled.add(model_id)

    def set_model_path(self, model_id: str, path: str) -> None:
        """Where the model in use now lives (it is reloaded from there after a restart)."""
        with self._lock:
            if self.model is not None and self.model.id == model_id:
                self.model = ModelRef(model_id, path)

    def crash_for_test(self) -> None:
        with self._lock:
            if self._up:
                self._send(Crash())

    def stages(self) -> dict[str, dict[str, Any]]:
        """ms per frame of each of the worker's stages and of the copies around it."""
        s = self.stats
        return {
            "copy_in": s.copy_in.summary(),
            "stitch": s.stitch.summary(),
            "output": s.output.summary(),
            "copy_out": s.copy_out.summary(),
        }

    def status(self) -> dict[str, Any]:
        ms_p50, ms_p95 = percentiles(self.stats.ms, (0.5, 0.95), 2)
        skew_p50, skew_p95 = percentiles(self.stats.skew_ms, (0.5, 0.95), 1)
        return {
            "pid": self.pid,
            # Its feeder thread too: a worker nobody feeds produces nothing.
            "alive": self._child.alive and self._thread is not None and self._thread.is_alive(),
            "restarts": self.stats.restarts,
            "frames": self.stats.frames,
            "errors": self.stats.errors,
            "last_error": self.stats.last_error,
            "mode": self.stats.mode,
            "fps": round(self.stats.meter.rate(), 2),
            "ms_p50": ms_p50,
            "ms_p95": ms_p95,
            "pair_skew_ms_p50": skew_p50,
            "pair_skew_ms_p95": skew_p95,
            "model_id": None if self.model is None else self.model.id,
        }

    # -- process management
    def _send(self, message: Load | Crash | Job) -> None:
        """To a worker that may have just died: the feeder notices and restarts it."""
        try:
            self._child.send(message)
        except (OSError, ChildFailed) as exc:
            log.debug("the worker did not take %s: %s", type(message).__name__, exc)

    def _spawn(self) -> bool:
        with self._lock:
            model = self.model
        try:
            self._child.start(
                self.layout, model, on_message=self._on_message, cancelled=self._stop.is_set
            )
        except ChildFailed as exc:
            log.warning("the stitching worker did not start: %s", exc)
            return False
        with self._lock:
            self._up = True
            # Loads asked for while the worker was down or starting.
            for ref, _ in self._loading.values():
                self._send(Load(ref))
        log.info("stitching worker %s ready", self.pid)
        return True

    def _kill(self) -> None:
        with self._lock:
            self._up = False
        self._child.stop()

    def _worker_died(self, why: str) -> None:
        self.stats.restarts += 1
        self.stats.last_error = why
        log.error("stitching worker: %s; restarting it", why)
        self._kill()

    def _on_model(self, report: ModelReport) -> None:
        with self._lock:
            cancelled = report.id in self._cancelled
            self._cancelled.discard(report.id)
            if report.ok and not cancelled:
                self.model = ModelRef(report.id, report.path or "")
            entry = self._loading.pop(report.id, None)
            current = self.model
        if cancelled:
            if report.ok and current is not None:
                log.warning("model %s came after it was given up: back to %s", report.id, current)
                self.load_model(current.id, current.path)
            return
        if report.ok:
            log.info("stitching with model %s", report.id)
        else:
            log.warning("model %s refused: %s", report.id, report.error)
        if entry is not None and not entry[1].done():
            entry[1].set_result(report)

    # -- the feeder loop
    def _submit(self, feed: _Feed, pair: Pair) -> None:
        t0 = time.perf_counter()
        shapes = []
        for cam, n in enumerate(NAMES):
            frame = getattr(pair, n)
            if frame is None:
                shapes.append(None)
                continue
            view = self.layout.camera(self._in_shm.buf, feed.slot, cam, frame.image.shape)
            np.copyto(view, frame.image)
            shapes.append(frame.image.shape)
        self.stats.copy_in.add((time.perf_counter() - t0) * 1000.0)
        notice = "\n".join(line for line in (pair.notice, self.notice()) if line) or None
        if pair.complete:
            self.stats.skew_ms.append(abs(pair.ff.captured - pair.df.captured) * 1000.0)
        self._seq += 1
        job = Job(self._seq, feed.slot, (shapes[0], shapes[1]), pair.captured, notice)
        # The pixels are copied outside the lock; only the pipe is shared.
        self._child.send(job)
        feed.gate.sent(pair)
        feed.last_sent = time.monotonic()
        feed.in_flight = _InFlight(job, feed.last_sent)
        feed.slot ^= 1

    def _publish(self, done: Stitched) -> None:
        t0 = time.perf_counter()
        i420 = self.layout.output(self._out_shm.buf, done.slot, done.size).copy()
        frame = OutputFrame(
            i420=i420,
            size=done.size,
            seq=done.seq,
            captured=done.captured,
            published=time.time(),
            mode=done.mode,
            model_id=done.model_id,
            stitch_ms=done.ms,
        )
        if self.make_video_frame:
            import av

            frame.video_frame = av.VideoFrame.from_ndarray(i420, format="yuv420p")
        self.stats.copy_out.add((time.perf_counter() - t0) * 1000.0)
        self.stats.stitch.add(done.stitch_ms)
        self.stats.output.add(done.ms - done.stitch_ms)
        self.stats.frames += 1
        self.stats.mode = done.mode
        self.stats.ms.append(done.ms)
        self.stats.meter.tick()
        self.on_frame(frame)

    def _on_message(self, message: Any) -> None:
        """A message that is not the answer to the job in flight."""
        if isinstance(message, ModelReport):
            self._on_model(message)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._feed()
            except Exception as exc:  # this thread is the only feeder: it must go on
                log.exception("stitch feeder")
                if not self._stop.is_set():
                    self._worker_died(f"the feeder failed: {reason(exc)}")
                    self._stop.wait(0.2)

    def _feed(self) -> None:
        feed = _Feed(self.pair_window_s)
        while not self._stop.is_set():
            if not (self._up and self._child.alive):
                if self._up:
                    self._worker_died(f"the worker process exited (code {self._child.exitcode})")
                feed = _Feed(self.pair_window_s)
                if not self._spawn():
                    self._stop.wait(1.0)
                continue
            try:
                if feed.in_flight is None:
                    self._offer(feed)
                else:
                    self._collect(feed)
            except (ChildFailed, OSError) as exc:
                if not self._stop.is_set():
                    self._worker_died(f"lost the worker: {exc or type(exc).__name__}")
                feed.in_flight = None

    def _offer(self, feed: _Feed) -> None:
        """Hand the worker the newest pair when it is due; else wait a little for one,
        reading what the worker says meanwhile."""
        seen = self.bus.version
        pair = self.pairer.newest()
        due, wait = feed.due(pair, time.monotonic())
        if due:
            self._submit(feed, pair)
            return
        self.bus.wait(seen, timeout=min(wait, 0.05))
        while self._child.poll(0):
            self._on_message(self._child.recv())

    def _collect(self, feed: _Feed) -> None:
        """The worker's answer to the job in flight (restarting a worker that takes too long)."""
        in_flight = feed.in_flight
        assert in_flight is not None
        if not self._child.poll(0.1):
            if time.monotonic() - in_flight.sent > JOB_TIMEOUT_S:
                self._worker_died(f"a frame took over {JOB_TIMEOUT_S:.0f} s")
                feed.in_flight = None
            return
        message = self._child.recv()
        if not isinstance(message, Stitched | StitchFailed):
            self._on_message(message)
            return
        feed.in_flight = None
        # Double buffering: hand the worker the next pair (the other slots) before copying
        # this frame out.
        pair = self.pairer.newest()
        if feed.gate.ready(pair, time.monotonic())[0]:
            self._submit(feed, pair)
        if isinstance(message, StitchFailed):
            self.stats.errors += 1
            self.stats.last_error = message.error
            log.warning("stitching failed: %s", message.error)
            return
        self._publish(message)
