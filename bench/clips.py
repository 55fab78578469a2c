"""The camera clips ``bench serve`` and ``bench safety`` feed the service: the demo rig
rendered along a path, cached in the work directory; H.264 (an RTSP camera's or a
recording's codec) or MJPEG (what a USB webcam sends at 1080p)."""

from __future__ import annotations

import json
import math
from fractions import Fraction
from pathlib import Path

import numpy as np

#: The clips' path: (duration s, heading rad at the end) legs, still at first (where the
#: service aligns) and again where the realignment is asked for.
CLIP_LEGS = ((3.0, 0.0), (2.0, 0.3), (1.5, 0.3), (2.5, -0.1), (1.0, 0.0))
#: Per camera codec: the clip's file name extension, the FFmpeg encoder, its pixel format
#: (4:2:2 as webcams send MJPEG) and options.
CODECS = {
    "h264": ("mp4", "libx264", "yuv420p", {"preset": "veryfast", "crf": "20"}),
    "mjpeg": ("mkv", "mjpeg", "yuvj422p", {}),
}


def _heading(t: float) -> float:
    t %= sum(d for d, _ in CLIP_LEGS)
    h = 0.0
    for duration, h1 in CLIP_LEGS:
        if t <= duration:
            return h + (h1 - h) * (0.5 - 0.5 * math.cos(math.pi * t / duration))
        t -= duration
        h = h1
    return h


def _letterbox(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` scaled to fit ``size`` (keeping its aspect) on black."""
    import cv2

    w, h = size
    scale = min(w / image.shape[1], h / image.shape[0])
    iw, ih = int(round(image.shape[1] * scale)), int(round(image.shape[0] * scale))
    out = np.zeros((h, w, 3), np.uint8)
    x0, y0 = (w - iw) // 2, (h - ih) // 2
    out[y0 : y0 + ih, x0 : x0 + iw] = cv2.resize(image, (iw, ih), interpolation=cv2.INTER_LINEAR)
    return out


def make_clips(work: Path, size: tuple[int, int], fps: int, codec: str = "h264") -> dict[str, Path]:
    """The FF and DF clips (cached in ``work``)."""
    import av

    from stitching.scenes import RIGS, Pose, Renderer

    ext, encoder, pix_fmt, options = CODECS[codec]
    meta = {"size": list(size), "fps": fps, "legs": CLIP_LEGS, "rig": "pano_level", "v": 1}
    if codec != "h264":
        meta["codec"] = codec
    paths = {n: work / f"camera_{n}.{ext}" for n in ("ff", "df")}
    stamp = work / ("clips.json" if codec == "h264" else f"clips-{codec}.json")
    fresh = stamp.is_file() and all(p.is_file() for p in paths.values())
    if fresh and json.loads(stamp.read_text()) == json.loads(json.dumps(meta)):
        return paths
    print(
        f"bench serve: rendering two {size[0]}x{size[1]} {codec} clips of the demo rig...",
        flush=True,
    )
    renderer = Renderer(RIGS["pano_level"])
    n = int(round(sum(d for d, _ in CLIP_LEGS) * fps))
    outs, streams = {}, {}
    for name, path in paths.items():
        outs[name] = av.open(str(path), "w")
        s = outs[name].add_stream(encoder, rate=fps)
        s.width, s.height, s.pix_fmt = size[0], size[1], pix_fmt
        s.options = {**options, "g": str(fps)}
        s.time_base = Fraction(1, fps)
        streams[name] = s
    try:
        for i in range(n):
            views = renderer.render(Pose(heading=_heading(i / fps)))
            for name, image in zip(("ff", "df"), views, strict=True):
                frame = av.VideoFrame.from_ndarray(_letterbox(image, size), format="bgr24")
                frame.pts = i
                for packet in streams[name].encode(frame):
                    outs[name].mux(packet)
        for name in paths:
            for packet in streams[name].encode():
                outs[name].mux(packet)
    finally:
        for out in outs.values():
            out.close()
    stamp.write_text(json.dumps(meta))
    return paths
