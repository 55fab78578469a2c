"""The camera clips ``bench serve`` and ``bench safety`` feed the service: the demo rig
rendered along a path (H.264), cached in the work directory."""

from __future__ import annotations

import json
import math
from fractions import Fraction
from pathlib import Path

import numpy as np

#: The clips' path: (duration s, heading rad at the end) legs, still at first (where the
#: service aligns) and again where the realignment is asked for.
CLIP_LEGS = ((3.0, 0.0), (2.0, 0.3), (1.5, 0.3), (2.5, -0.1), (1.0, 0.0))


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


def make_clips(work: Path, size: tuple[int, int], fps: int) -> dict[str, Path]:
    """The FF and DF clips (cached in ``work``)."""
    import av

    from stitching.scenes import RIGS, Pose, Renderer

    meta = {"size": list(size), "fps": fps, "legs": CLIP_LEGS, "rig": "pano_level", "v": 1}
    paths = {n: work / f"camera_{n}.mp4" for n in ("ff", "df")}
    stamp = work / "clips.json"
    fresh = stamp.is_file() and all(p.is_file() for p in paths.values())
    if fresh and json.loads(stamp.read_text()) == json.loads(json.dumps(meta)):
        return paths
    print(f"bench serve: rendering two {size[0]}x{size[1]} clips of the demo rig...", flush=True)
    renderer = Renderer(RIGS["pano_level"])
    n = int(round(sum(d for d, _ in CLIP_LEGS) * fps))
    outs, streams = {}, {}
    for name, path in paths.items():
        outs[name] = av.open(str(path), "w")
        s = outs[name].add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = size[0], size[1], "yuv420p"
        s.options = {"preset": "veryfast", "crf": "20", "g": str(fps)}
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
