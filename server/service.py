"""The live service: cameras -> pairing -> stitching worker -> newest frame -> WebRTC viewers,
with alignment at start and on request. Owned by the FastAPI app's lifespan."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections import deque
from typing import Any

from .alignment import AlignmentManager
from .audio import Audio, parse_audio_uri
from .control.teleop import Teleop
from .demo import DEFAULT_RIG
from .pairing import Pairer
from .playback import PlaybackClock
from .settings import Settings
from .sources import CameraFeed, FrameBus, PoseProvider, PyAVSource, Source, make_sources
from .stats import percentiles
from .uplink import Uplink
from .webrtc import FrameHub, WebRTCServer
from .worker import OutputFrame, WorkerClient

log = logging.getLogger(__name__)

#: /api/health fails when no frame was produced for this long.
HEALTH_MAX_FRAME_AGE_S = 5.0


def demo_rig(settings: Settings) -> str | None:
    """The demo rig when both cameras are the same demo rig (its ground plane is known)."""
    rigs = {spec.target or DEFAULT_RIG for spec in settings.cameras.values() if spec.kind == "demo"}
    all_demo = all(spec.kind == "demo" for spec in settings.cameras.values())
    return rigs.pop() if all_demo and len(rigs) == 1 else None


class Service:
    def __init__(self, settings: Settings, pose: PoseProvider | None = None) -> None:
        self.settings = settings
        self.started = time.time()
        self.bus = FrameBus()
        self.teleop = Teleop(settings, lambda: self.alignment.current, demo_rig(settings))
        self.feeds: dict[str, CameraFeed]
        self.sources: list[Source]
        # The demo cameras render from the robot driver's pose: driving moves the view.
        self.feeds, self.sources = make_sources(settings, self.bus, pose or self.teleop.driver.pose)
        self.pairer = Pairer(self.feeds, settings.stale_after_s)
        self.hub = FrameHub()
        self.shown_at: float | None = None  # epoch s of the newest frame showing a camera
        self.teleop.hub.frame_age = self._frame_age
        self.worker = WorkerClient(
            self.pairer,
            self.bus,
            self._from_worker,
            output_max=settings.output_max,
            process_width=settings.process_width,
            latency_probe=settings.latency_probe,
            notice=lambda: self.alignment.notice if self.alignment.current is None else None,
            pair_window_s=1.2 / settings.fps,
        )
        self.alignment = AlignmentManager(
            settings.state_dir,
            self.pairer,
            self.worker,
            nice=settings.align_nice,
            threads=settings.align_threads,
            idle=settings.align_idle,
            idle_timeout_s=settings.align_idle_timeout_s,
        )
        # The microphone plays a file or the demo on the file cameras' clock: in step with them.
        clock = next((s.clock for s in self.sources if isinstance(s, PyAVSource)), PlaybackClock())
        self.audio = Audio(
            parse_audio_uri(settings.mic, "mic"),
            parse_audio_uri(settings.speaker, "speaker"),
            clock,
            settings.duck_db,
            settings.duck_threshold_dbfs,
        )
        self.uplink = Uplink(self.audio, self.teleop.hub)
        self.webrtc = WebRTCServer(settings, self.hub, on_frame=self._sent, uplink=self.uplink)
        self.pipeline_ms: deque[float] = deque(maxlen=600)
        self.metrics: Any = None  # set by the app (server.metrics.Metrics)
        self.snapshots: Any = None  # set by the app (server.routes.status.Snapshots)
        self.loop: asyncio.AbstractEventLoop | None = None
        self._pub_lock = threading.Lock()
        self._pending: OutputFrame | None = None
        self._scheduled = False

    # -- frames from the feeder thread to the event loop (newest wins)
    def _from_worker(self, frame: OutputFrame) -> None:
        if frame.mode != "blank":
            # Taken here, in the feeder thread, not when the loop delivers it: a loop that
            # stalls is the watchdog's to catch. A blank frame, all the worker draws without
            # cameras, leaves the operator as blind as no frame.
            self.shown_at = frame.published
        if self.metrics is not None:
            self.metrics.observe_stitch(frame)
        loop = self.loop
        if loop is None:
            return
        with self._pub_lock:
            self._pending = frame
            if self._scheduled:
                return
            self._scheduled = True
        with contextlib.suppress(RuntimeError):  # the loop is closed
            loop.call_soon_threadsafe(self._deliver)

    def _deliver(self) -> None:
        with self._pub_lock:
            frame, self._pending, self._scheduled = self._pending, None, False
        if frame is not None:
            self.hub.publish(frame)

    def _frame_age(self) -> float | None:
        shown = self.shown_at
        return None if shown is None else time.time() - shown

    def _sent(self, frame: OutputFrame) -> None:
        if frame.captured is not None:
            ms = (time.time() - frame.captured) * 1000.0
            self.pipeline_ms.append(ms)
            if self.metrics is not None:
                self.metrics.pipeline.observe(ms / 1000.0)

    # -- life
    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        self.settings.state_dir.mkdir(parents=True, exist_ok=True)
        for source in self.sources:
            source.start()
        self.worker.start()
        self.audio.start(self.loop)
        self.webrtc.start()
        await self.alignment.start()
        await self.teleop.start()
        cams = self.settings.cameras
        log.info("telestitch: cameras ff=%s df=%s", cams["ff"].shown, cams["df"].shown)

    async def stop(self) -> None:
        await self.teleop.stop()
        await self.webrtc.close()
        await self.audio.stop()
        await self.alignment.close()
        for source in self.sources:
            source.stop()
        await asyncio.to_thread(self._join)

    def _join(self) -> None:
        self.worker.stop()
        for source in self.sources:
            source.join(timeout=5)

    # -- state
    def health(self) -> tuple[bool, list[str]]:
        problems = []
        w = self.worker.status()
        if not w["alive"]:
            problems.append("the stitching worker is not running")
        latest = self.hub.latest
        age = None if latest is None else time.time() - latest.published
        if age is None and time.time() - self.started > 30:
            problems.append("no frame was stitched yet")
        elif age is not None and age > HEALTH_MAX_FRAME_AGE_S:
            problems.append(f"no frame for {age:.1f} s")
        return not problems, problems

    def stages(self) -> dict[str, Any]:
        """ms per frame of each stage from camera to encoder (median, 95th percentile): each
        camera's decoding and resampling to the working size, the worker's stages and the
        copies around it, each codec's encoder."""
        cams = {n: f.stages() for n, f in self.feeds.items()}
        return {
            "decode": {n: c["decode"] for n, c in cams.items()},
            "resample": {n: c["resample"] for n, c in cams.items()},
            **self.worker.stages(),
            "encode": {s.name: s.encode_ms.summary() for s in self.webrtc.streams.values()},
        }

    def status(self) -> dict[str, Any]:
        w = self.worker.status()
        latest = self.hub.latest
        pipeline_p50, pipeline_p95 = percentiles(self.pipeline_ms, (0.5, 0.95), 1)
        a = self.alignment.status()
        return {
            "uptime_s": round(time.time() - self.started, 1),
            "cameras": {n: f.status() for n, f in self.feeds.items()},
            "stitch": {
                "fps": w["fps"],
                "ms_p50": w["ms_p50"],
                "ms_p95": w["ms_p95"],
                "frames": w["frames"],
                "errors": w["errors"],
                "mode": w["mode"],
                "model_id": w["model_id"],
                "worker_pid": w["pid"],
                "worker_alive": w["alive"],
                "worker_restarts": w["restarts"],
                "last_error": w["last_error"],
            },
            "stages": self.stages(),
            "output": {
                "size": None if latest is None else list(latest.size),
                "mode": None if latest is None else latest.mode,
                "degraded": latest is not None and latest.mode != "stitched",
                "seq": None if latest is None else latest.seq,
                "age_s": None if latest is None else round(time.time() - latest.published, 3),
            },
            "viewers": self.webrtc.connected,
            "peers": len(self.webrtc.viewers),  # connected or still connecting
            "encoders": self.webrtc.encoders(),  # viewers per codec, each codec encoded once
            "sfu": None if self.webrtc.sfu is None else self.webrtc.sfu.status(),
            "robot": self.teleop.hub.robot_status(),
            "control": {**self.teleop.hub.status(), "ground_error": self.teleop.ground_error},
            "model": a["model"],
            "alignment": {"notice": a["notice"], "job": a["job"], "process": a["process"]},
            "audio": self.uplink.status(),
            "latency": {
                "probe": self.settings.latency_probe,
                "pipeline_ms_p50": pipeline_p50,
                "pipeline_ms_p95": pipeline_p95,
                "pair_skew_ms_p50": w["pair_skew_ms_p50"],
                "pair_skew_ms_p95": w["pair_skew_ms_p95"],
            },
        }
