"""What ``telestitch bench serve`` prints of its figures: each bound beside its figure, PASS
or FAIL; with several camera sizes in one run, a table of them and the CPU each one costs
against the 1280x720 run's."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

TARGET_FPS = 30.0
#: "30 fps sustained": outside the realignment window, the mean presented rate is at least
#: 29.5 fps and no whole second shows fewer than 28 frames (1 s bins of a 30 fps stream
#: carry 29-31 frames as frames straddle the bin edges).
SUSTAINED_MEAN = 29.5
SUSTAINED_MIN_SECOND = 28
TARGET_P95_MS = 80.0
REALIGN_MIN_FPS = 25.0
REALIGN_MAX_S = 3.0
SOAK_MAX_GROWTH_MB = 20.0


#: The service's CPU at a larger camera size, at most this many times its 1280x720 figure in
#: the same run: the per-frame cost is set by the video, not the cameras.
CPU_RATIO_TO_720P = 1.3
REFERENCE_SIZE = (1280, 720)
#: The per-frame stages of /api/status, in the order a frame passes them.
STAGES = ("decode", "resample", "copy_in", "stitch", "output", "copy_out", "encode")


def report(r: dict[str, Any]) -> bool:
    """Print the figures, each bound beside its figure; whether every bound was met."""
    p = print
    missed: list[bool] = []

    def _verdict(ok: bool) -> str:
        if not ok:
            missed.append(True)
        return "PASS" if ok else "FAIL"

    n = r.get("viewer_count", 1)
    p(
        f"\nbench serve: {r['size'][0]}x{r['size'][1]} cameras at {r['fps_in']} fps, "
        f"{n} Chromium viewer{'s' if n > 1 else ''}, {r['cores']} cores, "
        f"{r['seconds']} s measured{_conditions(r)}"
    )
    p(f"  FDF video              {r['output_size'][0]}x{r['output_size'][1]} {r['codec']}")
    _report_cameras(r)
    out = r["fps_outside_realign"]
    mean_out = sum(out) / len(out) if out else 0.0
    ok = bool(out) and mean_out >= SUSTAINED_MEAN and min(out) >= SUSTAINED_MIN_SECOND
    p(
        f"  browser fps            mean {r['fps_mean']:.1f} (lowest second {r['fps_min']}); "
        f"outside the realignment mean {mean_out:.1f}, lowest second "
        f"{min(out) if out else '-'}  [{_verdict(ok)} {TARGET_FPS:.0f} fps sustained]"
    )
    p(f"  per second             {r['fps_per_second']}")
    bf = r.get("browser_frames")
    if bf:
        p(
            f"  browser per second     {bf['received']} received, {bf['decoded']} decoded, "
            f"{bf['dropped']} dropped before display (WebRTC inbound-rtp), "
            f"{bf.get('composited')} submitted for display (metadata.presentedFrames)"
        )
        p(
            f"  browser ms per frame   jitter buffer {bf['jitter_ms']}, decode {bf['decode_ms']}, "
            f"first packet to decoded {bf['processing_ms']}"
        )
    p(
        f"  service stitched fps   {r['server_fps']:.1f} (cameras {r['camera_fps']}), "
        f"worker ms p50 {r['stitch_ms_p50']} p95 {r['stitch_ms_p95']}"
    )
    l50, l95 = r["latency_p50_ms"], r["latency_p95_ms"]
    if l50 is not None:
        p(
            f"  capture-to-display     p50 {l50:.1f} ms, p95 {l95:.1f} ms over "
            f"{r['latency_samples']} frames  [{_verdict(l95 <= TARGET_P95_MS)} p95 <= "
            f"{TARGET_P95_MS:.0f} ms]"
        )
    outside = r.get("latency_p95_outside_realign_ms")
    if outside is not None:
        p(f"{'':25s}p95 {outside:.1f} ms outside the realignment's window")
    p(
        f"  capture-to-encoder     p50 {r['pipeline_ms_p50']} ms, p95 {r['pipeline_ms_p95']} ms "
        f"(of which the two cameras' capture skew p50 {r['pair_skew_ms_p50']} ms, "
        f"p95 {r['pair_skew_ms_p95']} ms)"
    )
    p(
        f"  received-to-display    p50 {r['received_to_display_p50_ms']} ms, "
        f"p95 {r['received_to_display_p95_ms']} ms (the frame's last packet to its display, "
        "in the browser)"
    )
    p(
        f"  CPU                    service {r['cpu_service_pct']}% + browser "
        f"{r['cpu_browser_pct']}% of one core = {r['cpu_share_pct']}% of the machine"
    )
    if "audio_packets_per_s" in r:
        p(
            f"  audio                  {r['audio_packets_per_s']} Opus packets/s to the viewer; "
            f"the microphone's thread {r['audio_threads_cpu_pct']}% of a core (its own clock)"
        )
    _report_stages(r.get("stages"))
    _report_viewers(r.get("viewers") or [], _verdict)
    ra = r.get("realign")
    if ra:
        in_use = ra.get("in_use_s")
        ok = in_use is not None and in_use <= REALIGN_MAX_S
        p(
            f"  realign                HTTP {ra['http']}, new model in use after "
            f"{'never' if in_use is None else f'{in_use:.2f} s'}  [{_verdict(ok)} <= "
            f"{REALIGN_MAX_S:.0f} s]{'  error: ' + ra['error'] if ra.get('error') else ''}"
        )
        align_s = ra.get("align_s")
        proc = ra.get("process") or {}
        how = ", ".join(
            f"{label} {proc[key]}"
            for key, label in (("policy", "policy"), ("nice", "nice"), ("threads", "threads"))
            if proc.get(key) is not None
        )
        cpu_s = ra.get("align_cpu_s")
        p(
            f"{'':25s}of which stitching.align "
            f"{'-' if align_s is None else f'{align_s:.2f} s'}"
            f"{'' if cpu_s is None else f' ({cpu_s:.2f} s of CPU)'} (in the alignment process"
            f"{': ' + how if how else ''})"
        )
        phases = ra.get("phases")
        if phases:
            steps = ", ".join(f"{name} {at:.2f}" for name, at in phases.items())
            p(f"{'':25s}the job's steps ended at (s after it started): {steps}")
        p(
            f"  fps during realign     lowest second {ra['fps_min_during']} {ra['fps_during']}  "
            f"[{_verdict(ra['fps_min_during'] >= REALIGN_MIN_FPS)} >= {REALIGN_MIN_FPS:.0f}]"
        )
    s = r.get("soak")
    if s:
        p(
            f"  soak {s['seconds']:.0f} s              RSS {s['rss_mb_start']} MB at start, "
            f"{s['rss_mb_after_warmup']} MB after {s['warmup_s']:.0f} s warm-up, "
            f"{s['rss_mb_end']} MB at the end: growth {s['rss_growth_mb']} MB  "
            f"[{_verdict(s['rss_growth_mb'] <= SOAK_MAX_GROWTH_MB)} <= {SOAK_MAX_GROWTH_MB:.0f}]"
        )
    return not missed


def _report_viewers(viewers: list[dict[str, Any]], verdict: Callable[[bool], str]) -> None:
    """Each page's figures, when there are several: every one is held to the bounds."""
    if len(viewers) < 2:
        return
    for i, v in enumerate(viewers, 1):
        p95 = v["latency_p95_ms"]
        fps_ok = v["fps_mean"] >= SUSTAINED_MEAN - 0.5
        p95_ok = p95 is not None and p95 <= TARGET_P95_MS
        print(
            f"  viewer {i:<2d}              fps mean {v['fps_mean']:.1f} (lowest second "
            f"{v['fps_min']}) [{verdict(fps_ok)} >= {SUSTAINED_MEAN - 0.5:g}], "
            f"capture-to-display p95 {'-' if p95 is None else f'{p95:.1f}'} ms "
            f"[{verdict(p95_ok)} <= {TARGET_P95_MS:.0f}]"
        )


def _conditions(r: dict[str, Any]) -> str:
    """The clips' codec, the settings given and the load average, where the run says them."""
    parts = [f"{r['camera_codec']} clips"] if "camera_codec" in r else []
    parts += [f"{k}={v}" for k, v in (r.get("settings") or {}).items()]
    if "load_before" in r:
        parts.append(f"load average {r['load_before']} before, {r.get('load_after')} after")
    return f" ({', '.join(parts)})" if parts else ""


def _report_cameras(r: dict[str, Any]) -> None:
    """How each camera was decoded: its codec, by which library, lowres and sizes."""
    for name, c in (r.get("camera_decoding") or {}).items():
        library = f" ({c['decoder']})" if c.get("decoder") else ""
        print(
            f"  {name.upper()} decoding            {c['codec']}{library}, lowres {c['lowres']}: "
            f"decoded {_wxh(c['decoded_size'])}, handed on at {_wxh(c['frame_size'])}"
        )


def _wxh(size: list[int] | None) -> str:
    return "-" if not size else f"{size[0]}x{size[1]}"


def _ms(value: dict[str, Any]) -> str:
    return f"{value['ms_p50']}/{value['ms_p95']}"


def _report_stages(stages: dict[str, Any] | None) -> None:
    """ms per frame of each stage, p50/p95 (a camera's or codec's after its name)."""
    if not stages:
        return
    parts = []
    for stage in STAGES:
        value = stages.get(stage) or {}
        if "ms_p50" in value:
            parts.append(f"{stage} {_ms(value)}")
        else:
            parts += [f"{stage} {part} {_ms(v)}" for part, v in value.items()]
    print(f"  stages ms p50/p95      {', '.join(parts)}")


def report_audio(runs: list[dict[str, Any]]) -> None:
    """``--audio``: each size's run with the microphone off beside its run with it on, and
    the CPU (% of one core) that the audio adds to the service and to the browser."""
    for quiet in (r for r in runs if r["settings"].get("mic") == "none"):
        loud = next(
            (r for r in runs if r["size"] == quiet["size"] and r["settings"].get("mic") == "demo"),
            None,
        )
        if loud is None:
            continue
        service = loud["cpu_service_pct"] - quiet["cpu_service_pct"]
        browser = loud["cpu_browser_pct"] - quiet["cpu_browser_pct"]
        print(
            f"\nbench serve: audio at {quiet['size'][0]}x{quiet['size'][1]}: service "
            f"{quiet['cpu_service_pct']}% -> {loud['cpu_service_pct']}% of a core "
            f"({service:+.1f}), browser {quiet['cpu_browser_pct']}% -> "
            f"{loud['cpu_browser_pct']}% ({browser:+.1f}): the robot's microphone adds "
            f"{service + browser:+.1f}% of a core, sending {loud['audio_packets_per_s']} Opus "
            f"packets/s (mic=none: {quiet['audio_packets_per_s']}); one run each, so the "
            "difference carries the runs' noise"
        )
        print(
            f"{'':25s}of which the microphone's thread (capture, ducking, Opus encoding), by "
            f"its own CPU clock: {loud['audio_threads_cpu_pct']}% of a core (mic=none: "
            f"{quiet['audio_threads_cpu_pct']}%); the rest (RTP, SRTP, the browser's "
            "decoding) is in the difference above"
        )


def compare_sizes(runs: list[dict[str, Any]]) -> bool:
    """The runs of one invocation side by side, and each larger camera size's service CPU
    against the 1280x720 run's (PASS within :data:`CPU_RATIO_TO_720P`); whether all pass."""
    ref = next((r for r in runs if tuple(r["size"]) == REFERENCE_SIZE), None)
    print(
        "\n| cameras | browser fps mean (lowest second) | capture-to-display p50 / p95 ms | "
        "worker ms p50 / p95 | service CPU % of a core | realign: in use after s "
        "(lowest second) |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    ok = True
    for r in runs:
        ra = r.get("realign") or {}
        ratio = ""
        if ref is not None and r["size"][0] * r["size"][1] > REFERENCE_SIZE[0] * REFERENCE_SIZE[1]:
            x = r["cpu_service_pct"] / max(ref["cpu_service_pct"], 1e-9)
            passed = x <= CPU_RATIO_TO_720P
            ok &= passed
            verdict = "PASS" if passed else "FAIL"
            ratio = f" = {x:.2f}x 1280x720 [{verdict} <= {CPU_RATIO_TO_720P:g}x]"
        in_use = ra.get("in_use_s")
        print(
            f"| {r['size'][0]}x{r['size'][1]} | {r['fps_mean']:.1f} ({r['fps_min']}) | "
            f"{r['latency_p50_ms']} / {r['latency_p95_ms']} | {r['stitch_ms_p50']} / "
            f"{r['stitch_ms_p95']} | {r['cpu_service_pct']}{ratio} | "
            f"{'-' if in_use is None else f'{in_use:.2f}'} ({ra.get('fps_min_during', '-')}) |"
        )
    return ok
