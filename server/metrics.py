"""Prometheus metrics (``GET /metrics``): histograms fed as frames pass, gauges and counters
read from the service's status at scrape time. One registry per service."""

from __future__ import annotations

from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from .audio import audio_metrics

if TYPE_CHECKING:
    from .service import Service
    from .worker import OutputFrame

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class _StatusCollector:
    def __init__(self, service: Service) -> None:
        self.service = service

    def collect(self):
        s = self.service.status()
        up = GaugeMetricFamily(
            "telestitch_camera_up", "1 when the camera is live", labels=["camera"]
        )
        fps = GaugeMetricFamily("telestitch_camera_fps", "Camera frame rate", labels=["camera"])
        rec = CounterMetricFamily(
            "telestitch_camera_reconnects", "Times the camera dropped", labels=["camera"]
        )
        for name, cam in s["cameras"].items():
            up.add_metric([name], 1.0 if cam["state"] == "live" else 0.0)
            fps.add_metric([name], cam["fps"])
            rec.add_metric([name], cam["reconnects"])
        yield from (up, fps, rec)
        st = s["stitch"]
        yield GaugeMetricFamily("telestitch_stitch_fps", "Stitched frames per second", st["fps"])
        yield CounterMetricFamily("telestitch_frames", "Stitched frames", st["frames"])
        yield CounterMetricFamily(
            "telestitch_worker_restarts", "Stitching worker restarts", st["worker_restarts"]
        )
        yield GaugeMetricFamily(
            "telestitch_degraded",
            "1 when a camera is missing from the stream",
            1.0 if s["output"]["degraded"] else 0.0,
        )
        yield GaugeMetricFamily("telestitch_viewers", "Connected WebRTC viewers", s["viewers"])
        yield GaugeMetricFamily(
            "telestitch_peers", "WebRTC peer connections, connected or connecting", s["peers"]
        )
        c = s["control"]
        yield CounterMetricFamily(
            "telestitch_watchdog_stops",
            "Times the watchdog stopped the robot because the control loop stalled",
            c["watchdog_stops"],
        )
        yield GaugeMetricFamily(
            "telestitch_driving_refused",
            "1 while nobody may drive (stale video, robot base not connected)",
            0.0 if c["refused"] is None else 1.0,
        )
        yield GaugeMetricFamily(
            "telestitch_robot_link_up",
            "1 when commands reach the robot's base",
            1.0 if s["robot"]["link"]["connected"] else 0.0,
        )
        yield GaugeMetricFamily("telestitch_uptime_seconds", "Service uptime", s["uptime_s"])
        yield from audio_metrics(s["audio"])
        yield _stages(s["stages"])


def _stages(stages: dict) -> GaugeMetricFamily:
    """The per-stage ms of the status: the camera's or codec's as ``part``, "" for the
    stages that are one for both cameras."""
    family = GaugeMetricFamily(
        "telestitch_stage_milliseconds",
        "Recent ms per frame of one stage (decode, resample, copy_in, stitch, output, "
        "copy_out, encode): median (quantile 0.5) and 95th percentile",
        labels=["stage", "part", "quantile"],
    )
    for stage, value in stages.items():
        parts = {"": value} if "ms_p50" in value else value
        for part, ms in parts.items():
            for q, key in (("0.5", "ms_p50"), ("0.95", "ms_p95")):
                if ms[key] is not None:
                    family.add_metric([stage, part, q], ms[key])
    return family


class Metrics:
    def __init__(self, service: Service) -> None:
        self.registry = CollectorRegistry()
        self.stitch = Histogram(
            "telestitch_stitch_seconds",
            "Worker time per FDF frame (stitch, scale, convert)",
            buckets=(0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25),
            registry=self.registry,
        )
        self.pipeline = Histogram(
            "telestitch_pipeline_latency_seconds",
            "Camera capture to the frame handed to the video encoders",
            buckets=(0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0),
            registry=self.registry,
        )
        self.registry.register(_StatusCollector(service))

    def observe_stitch(self, frame: OutputFrame) -> None:
        self.stitch.observe(frame.stitch_ms / 1000.0)

    def render(self) -> bytes:
        return generate_latest(self.registry)
