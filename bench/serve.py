"""``telestitch bench serve``: the live service under load, measured end to end.

Two 30 fps camera clips (the demo rig rendered along a path at ``--size``, 1280x720 by
default, H.264 or, with ``--camera-codec mjpeg``, MJPEG as a webcam sends it; looping file
sources paced in real time) feed the service in its own process; one headless Chromium viewer
plays the FDF video over WebRTC with the latency probe on. Printed: the frame rate the browser
presents (per second, from requestVideoFrameCallback), capture-to-display latency p50 / p95,
the CPU share of the service and of the browser, and a ``POST /api/realign`` during the run
(fps throughout, time until the new model is in use). ``--soak 600`` then keeps streaming for
ten minutes and reports the service's memory (RSS) growth after a warm-up. ``--audio`` runs
each size twice, with the robot's microphone off (``mic=none``) and on (``mic=demo``, sent to
the viewer as Opus), without the realignment, and prints the CPU that audio adds.

Targets: 30 fps sustained (see SUSTAINED_MEAN),
latency p95 <= 80 ms on loopback, >= 25 fps throughout a realignment with the new model in use
within 3 s, RSS growth <= 20 MB over the soak.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from server.clients import CHROMIUM, CHROMIUM_FLAGS
from server.stats import percentiles
from stitching.commands import size_arg

from .clips import CODECS, make_clips
from .serve_report import REFERENCE_SIZE, compare_sizes, report, report_audio
from .service import ServiceUnderTest, cpu_seconds, process_tree, rss_mb


def add_command(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "serve",
        help="the live service end to end: fps, latency, CPU, realign, soak",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("--seconds", type=float, default=30.0, help="measured streaming time")
    p.add_argument("--realign-at", type=float, default=10.0, help="s into the run (<0: never)")
    p.add_argument("--soak", type=float, default=0.0, help="then stream this long (s) for RSS")
    p.add_argument(
        "--size",
        type=size_arg,
        action="append",
        help="camera size WxH (default 1280x720); repeatable: each size is run in turn, then "
        "a table of them with the CPU of each against the 1280x720 run",
    )
    p.add_argument(
        "--camera-codec",
        choices=tuple(CODECS),
        default="h264",
        help="the camera clips' codec (mjpeg: what a USB webcam sends at 1080p)",
    )
    p.add_argument(
        "--setting",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a setting of the service under test (e.g. align_nice=0), repeatable",
    )
    p.add_argument("--fps", type=int, default=30, help="camera frame rate")
    p.add_argument("--work-dir", default="out/bench-serve", help="clips, state, logs")
    p.add_argument("--chromium", default=CHROMIUM)
    p.add_argument(
        "--jitter-ms", type=float, default=0.0, help="the page's jitter buffer target (ms)"
    )
    p.add_argument(
        "--codec", choices=("VP8", "H264"), default="VP8", help="the one video codec offered"
    )
    p.add_argument(
        "--viewers",
        type=int,
        default=1,
        help="Chromium pages watching at once; each one's fps and capture-to-display p95 are "
        "printed (the first one's figures are those above them)",
    )
    p.add_argument(
        "--audio",
        action="store_true",
        help="run each size with mic=none, then mic=demo (no realignment), and print the CPU "
        "the audio adds to the service and the browser",
    )
    p.add_argument("--json", help="also write the results to this JSON file")
    p.set_defaults(func=run)
    return p


# --------------------------------------------------------------------------- measuring


def per_second_fps(times_ms: list[float], t0: float, t1: float) -> list[int]:
    """Frames presented in each whole second of [t0, t1) (wall-clock ms)."""
    arr = np.asarray(times_ms)
    edges = np.arange(t0, t1 + 1, 1000.0)
    if len(edges) < 2:
        return []
    return np.histogram(arr, bins=edges)[0].astype(int).tolist()


def _realign_window_end_ms(realign: dict[str, Any]) -> float:
    """The end (wall-clock ms) of a realignment's window: 2 s after the new model is in use
    (or after the POST, had it failed), and at least 3 s after the POST."""
    posted = realign["posted_ms"]
    done = posted + 1000 * (realign.get("in_use_s") or 0)
    return max(done, posted + 1000) + 2000


def run(args: argparse.Namespace) -> int:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("bench serve needs playwright (pip install 'telestitch[test]')", file=sys.stderr)
        return 2
    if not Path(args.chromium).exists():
        print(f"bench serve needs Chromium at {args.chromium} (apt-get install chromium)")
        return 2
    settings = dict(item.split("=", 1) for item in args.setting)
    # With --audio, each size twice: the microphone off, then on (the realignment's CPU,
    # seconds of it, would drown the difference).
    mics = ("none", "demo") if args.audio else (None,)
    if args.audio:
        args.realign_at = -1.0
    runs, passed = [], True
    for size in args.size or [REFERENCE_SIZE]:
        for mic in mics:
            chosen = settings if mic is None else {**settings, "mic": mic}
            try:
                runs.append(_run_size(args, size, chosen, sync_playwright))
            except RuntimeError as exc:  # this size's service never got going: on to the next
                print(f"bench serve: {size[0]}x{size[1]}: {exc} [FAIL]", file=sys.stderr)
                passed = False
    passed &= all([report(results) for results in runs])
    if len({tuple(r["size"]) for r in runs}) > 1:
        passed &= compare_sizes([r for r in runs if r["settings"].get("mic") != "none"])
    if args.audio:
        report_audio(runs)
    if args.json:
        Path(args.json).write_text(json.dumps(runs[0] if len(runs) == 1 else runs, indent=1))
    if not passed:
        print("bench serve: a bound was missed (FAIL above)", file=sys.stderr)
    return 0 if passed else 1


def _run_size(args, size: tuple[int, int], settings: dict, sync_playwright) -> dict[str, Any]:
    """One service on clips of ``size``, measured with Chromium viewers: its figures."""
    w, h = size
    work = Path(args.work_dir) / f"{w}x{h}-{args.camera_codec}"
    work.mkdir(parents=True, exist_ok=True)
    clips = make_clips(work, (w, h), args.fps, args.camera_codec)
    service = ServiceUnderTest(
        work, clips, args.fps, args.codec, max_viewers=args.viewers, settings=settings
    )
    results: dict[str, Any] = {
        "size": [w, h],
        "fps_in": args.fps,
        "codec": args.codec,
        "camera_codec": args.camera_codec,
        "settings": settings,
        "cores": os.cpu_count(),
        "viewer_count": args.viewers,
        "load_before": round(os.getloadavg()[0], 2),
    }
    try:
        service.wait(lambda: service.http.get("/api/health").status_code == 200, 120, "health")
        service.wait(lambda: service.get("/api/status")["model"], 120, "the initial alignment")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=args.chromium, headless=True, args=CHROMIUM_FLAGS
            )
            try:
                results.update(_measure(args, service, browser))
            finally:
                browser.close()
    finally:
        service.stop()
    results["load_after"] = round(os.getloadavg()[0], 2)
    return results


#: The browser's own counters for the received video (WebRTC inbound-rtp statistics): frames,
#: and the seconds summed over them that frames spent in the jitter buffer, in the decoder,
#: and from their first packet's arrival to decoded ("processing").
INBOUND_STATS_JS = """async () => {
  const stream = window.telestitch.stream;
  if (!stream.pc) return null;
  for (const s of (await stream.pc.getStats()).values()) {
    if (s.type === "inbound-rtp" && s.kind === "video") {
      return {received: s.framesReceived, decoded: s.framesDecoded, dropped: s.framesDropped,
              composited: stream.presentedFrames, emitted: s.jitterBufferEmittedCount,
              jitter_s: s.jitterBufferDelay, decode_s: s.totalDecodeTime,
              processing_s: s.totalProcessingDelay};
    }
  }
  return null;
}"""


def _open_viewers(args, service: ServiceUnderTest, browser) -> list[Any]:
    """``args.viewers`` pages, each playing the video with the latency probe on."""
    pages = []
    for _ in range(args.viewers):
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(service.url + f"/?probe=1&jitter={args.jitter_ms:g}")
        pages.append(page)
    for page in pages:
        service.wait(
            lambda page=page: page.evaluate(
                "window.telestitch && window.telestitch.stream.frames > 30"
            ),
            60,
            "the video in the browser",
        )
    return pages


def _viewer_figures(page, t0: float, t1: float) -> dict[str, Any]:
    """One page's presented frame rate and capture-to-display latency over [t0, t1)."""
    frames = page.evaluate("window.telestitch.stream.frameTimes")
    lat = page.evaluate("window.telestitch.probe.all")
    fps = per_second_fps(frames, t0, t1)
    lat_ms = [ms for shown, ms, _ in lat if t0 <= shown <= t1]
    p50, p95 = percentiles(lat_ms, (0.5, 0.95), 1)
    return {
        "fps_mean": round(len([t for t in frames if t0 <= t < t1]) / ((t1 - t0) / 1000), 2),
        "fps_min": min(fps) if fps else 0,
        "latency_p50_ms": p50,
        "latency_p95_ms": p95,
        "latency_samples": len(lat_ms),
    }


def _measure(args, service: ServiceUnderTest, browser) -> dict[str, Any]:
    pages = _open_viewers(args, service, browser)
    page = pages[0]
    time.sleep(3.0)  # warm-up
    server_pids = process_tree(service.proc.pid)
    browser_pids = [
        p for p in process_tree(os.getpid()) if p != os.getpid() and p not in server_pids
    ]
    cpu0 = cpu_seconds(server_pids + browser_pids)
    status0 = service.get("/api/status")
    inbound0 = page.evaluate(INBOUND_STATS_JS)
    t0 = time.time() * 1000
    realign: dict[str, Any] = {}
    job = None
    end = time.monotonic() + args.seconds
    start = time.monotonic()

    def watch_realign() -> None:
        """The realignment's progress from its job alone (GET /api/realign/{id}, a small
        answer): /api/status 20 times a second took ~3 ms of the service's event loop each,
        in the very window being measured."""
        if job is None or "in_use_s" in realign:
            return
        state = service.get(job["url"]) if "url" in job else {"state": "failed"}
        phases = state.get("phases") or {}
        if "in_use" in phases:
            # When the worker swapped the new model in, on the service's clock (this machine's).
            posted_s = realign["posted_ms"] / 1000
            realign["in_use_s"] = state["started"] + phases["in_use"] - posted_s
            stats = state.get("stats") or {}
            realign["align_s"] = stats.get("seconds")  # stitching.align
            realign["align_cpu_s"] = stats.get("cpu_seconds")
            realign["phases"] = phases
        elif state.get("state") == "failed":
            realign["in_use_s"] = None
            realign["error"] = state.get("error") or f"HTTP {realign['http']}: {job}"

    while time.monotonic() < end:
        now = time.monotonic() - start
        if job is None and 0 <= args.realign_at <= now:
            posted = time.time()
            r = service.http.post("/api/realign")
            job = r.json()
            realign.update(id=job.get("id"), posted_ms=posted * 1000, http=r.status_code)
        watch_realign()
        time.sleep(0.05)
    t1 = time.time() * 1000
    cpu1 = cpu_seconds(server_pids + browser_pids)
    status1 = service.get("/api/status")
    inbound1 = page.evaluate(INBOUND_STATS_JS)
    deadline = time.monotonic() + 30
    while job is not None and "in_use_s" not in realign and time.monotonic() < deadline:
        watch_realign()  # a realignment still running at the end of the window
        time.sleep(0.05)
    _check_in_use(service, realign)
    if realign:
        # Every second of the realignment's window must have been shown before it is counted
        # (else its last second is only the part of it before the frames were read).
        time.sleep(max(0.0, _realign_window_end_ms(realign) / 1000 - time.time()))
    wall = (t1 - t0) / 1000
    frames = page.evaluate("window.telestitch.stream.frameTimes")
    lat = page.evaluate("window.telestitch.probe.all")
    probe_path = page.evaluate(
        "window.telestitch.probe.webcodecs === false ? 'canvas' : 'webcodecs'"
    )
    fps = per_second_fps(frames, t0, t1)
    lat_ms = [ms for shown, ms, _ in lat if t0 <= shown <= t1]
    # Each frame's last packet to its display, in the browser (rVFC receiveTime).
    received_ms = [late for shown, _, late in lat if t0 <= shown <= t1 and late is not None]
    latency_p50, latency_p95 = percentiles(lat_ms, (0.5, 0.95), 1)
    received_p50, received_p95 = percentiles(received_ms, (0.5, 0.95), 1)
    used = {p: cpu1.get(p, cpu0[p]) - cpu0[p] for p in cpu0}
    ncpu = os.cpu_count() or 1
    out: dict[str, Any] = {
        "seconds": round(wall, 1),
        "fps_per_second": fps,
        "fps_mean": round(len([t for t in frames if t0 <= t < t1]) / wall, 2),
        "fps_min": min(fps) if fps else 0,
        "latency_p50_ms": latency_p50,
        "latency_p95_ms": latency_p95,
        "latency_samples": len(lat_ms),
        "received_to_display_p50_ms": received_p50,
        "received_to_display_p95_ms": received_p95,
        "latency_read_by": probe_path,
        "server_fps": round((status1["stitch"]["frames"] - status0["stitch"]["frames"]) / wall, 2),
        "stitch_ms_p50": status1["stitch"]["ms_p50"],
        "stitch_ms_p95": status1["stitch"]["ms_p95"],
        "pipeline_ms_p50": status1["latency"]["pipeline_ms_p50"],
        "pipeline_ms_p95": status1["latency"]["pipeline_ms_p95"],
        "pair_skew_ms_p50": status1["latency"]["pair_skew_ms_p50"],
        "pair_skew_ms_p95": status1["latency"]["pair_skew_ms_p95"],
        "cpu_service_pct": round(sum(used[p] for p in server_pids if p in used) / wall * 100, 1),
        "cpu_browser_pct": round(sum(used[p] for p in browser_pids if p in used) / wall * 100, 1),
        "output_size": status1["output"]["size"],
        "audio_packets_per_s": round(
            (status1["audio"]["packets_out"] - status0["audio"]["packets_out"]) / wall, 1
        ),
        # The microphone's and speaker's threads, by their own CPU clocks.
        "audio_threads_cpu_pct": round(
            sum(
                status1["audio"][d]["cpu_s"] - status0["audio"][d]["cpu_s"]
                for d in ("mic", "speaker")
            )
            / wall
            * 100,
            2,
        ),
        "browser_frames": _browser_frames(inbound0, inbound1, wall),
        "camera_fps": {n: c["fps"] for n, c in status1["cameras"].items()},
        "camera_decoding": {
            n: {k: c.get(k) for k in ("codec", "decoder", "lowres", "decoded_size", "frame_size")}
            for n, c in status1["cameras"].items()
        },
        "stages": status1.get("stages"),
    }
    out["cpu_share_pct"] = round((out["cpu_service_pct"] + out["cpu_browser_pct"]) / ncpu, 1)
    out["fps_outside_realign"] = fps
    if realign:
        realign.setdefault("in_use_s", None)
        posted = realign["posted_ms"]
        w_end = _realign_window_end_ms(realign)
        window = per_second_fps(frames, posted, w_end)
        # Whole seconds before the realignment and after its window, for "sustained".
        before = per_second_fps(frames, t0, t0 + 1000 * int((posted - t0) // 1000))
        after = per_second_fps(frames, w_end, w_end + 1000 * int((t1 - w_end) // 1000))
        out["fps_outside_realign"] = before + after
        # Capture-to-display of the frames shown outside the realignment's window.
        outside = [ms for shown, ms, _ in lat if t0 <= shown <= t1 and not posted <= shown < w_end]
        out["latency_p95_outside_realign_ms"] = percentiles(outside, (0.95,), 1)[0]
        realign["fps_min_during"] = min(window) if window else 0
        realign["fps_during"] = window
        realign.pop("posted_ms")
        out["realign"] = realign
    out["viewers"] = [_viewer_figures(each, t0, t1) for each in pages]
    if args.soak > 0:
        out["soak"] = _soak(args.soak, service, page, server_pids)
    return out


def _check_in_use(service: ServiceUnderTest, realign: dict[str, Any]) -> None:
    """After the realignment: a model its job says is in use must be the one the worker
    stitches with; and how the alignment process ran (its policy, nice, threads)."""
    if realign.get("in_use_s") is None:
        return
    status = service.get("/api/status")
    realign["process"] = status["alignment"]["process"]
    model_id = status["stitch"]["model_id"]
    if model_id != realign["id"]:
        realign["in_use_s"] = None
        realign["error"] = f"the job said its model was in use, the worker stitches {model_id}"


def _browser_frames(before, after, wall: float) -> dict[str, float] | None:
    """Frames per second by the browser's counters, and ms per frame in its pipeline."""
    if not before or not after:
        return None
    delta = {k: (after[k] or 0) - (before[k] or 0) for k in after}
    out = {k: round(delta[k] / wall, 2) for k in ("received", "decoded", "dropped", "composited")}
    per_frame = {"jitter": "emitted", "decode": "decoded", "processing": "decoded"}
    for k, count in per_frame.items():
        n = delta[count]
        out[f"{k}_ms"] = round(1e3 * delta[f"{k}_s"] / n, 2) if n else None
    return out


def _soak(seconds: float, service: ServiceUnderTest, page, pids: list[int]) -> dict[str, Any]:
    warmup = min(120.0, max(30.0, seconds * 0.1))
    samples: list[tuple[float, float]] = []
    start = time.monotonic()
    print(f"bench serve: soak for {seconds:.0f} s (warm-up {warmup:.0f} s)...", flush=True)
    while (t := time.monotonic() - start) < seconds:
        pids = process_tree(service.proc.pid)
        samples.append((t, rss_mb(pids)))
        time.sleep(5.0)
    frames = page.evaluate("window.telestitch.stream.frames")
    after = [m for t, m in samples if t >= warmup]
    base = float(np.median(after[: max(1, len(after) // 10)])) if after else 0.0
    tail = float(np.median(after[-max(1, len(after) // 10) :])) if after else 0.0
    return {
        "seconds": seconds,
        "warmup_s": warmup,
        "rss_mb_start": round(samples[0][1], 1) if samples else None,
        "rss_mb_after_warmup": round(base, 1),
        "rss_mb_end": round(tail, 1),
        "rss_growth_mb": round(tail - base, 1),
        "rss_mb_max": round(max(m for _, m in samples), 1) if samples else None,
        "browser_frames": frames,
        "stitch_fps_end": service.get("/api/status")["stitch"]["fps"],
    }
