"""The demo cameras' renderer, in a process of its own (it costs most of a core at 30 fps, and
must not hold the service's GIL): it renders the FF and DF views of a ``stitching.scenes`` rig
from the pose it is sent, into shared memory."""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from . import child
from .child import Channel, ChildFailed, ChildProcess, Failed, SharedBlock

DEFAULT_RIG = "pano_level"
START_TIMEOUT_S = 120.0
RENDER_TIMEOUT_S = 10.0


def rig_names() -> list[str]:
    from stitching.scenes import RIGS

    return list(RIGS)


@dataclass(frozen=True)
class Render:
    """service -> renderer: the pose to render the two views from."""

    x: float
    y: float
    heading: float


@dataclass(frozen=True)
class Rendered:
    """renderer -> service: both views are in shared memory."""

    ms: float


def _views(buf: memoryview, size: tuple[int, int]) -> list[np.ndarray]:
    w, h = size
    return [child.array(buf, i * w * h * 3, (h, w, 3)) for i in range(2)]


def _render_main(channel: Channel, shm_name: str, rig: str, size: tuple[int, int]) -> None:
    shm = child.attach(shm_name)
    try:
        from stitching.scenes import RIGS, Pose, Renderer

        if rig not in RIGS:
            raise ValueError(f"unknown demo rig {rig!r}: choose one of {', '.join(RIGS)}")
        renderer = Renderer(RIGS[rig])
    except Exception as exc:
        channel.send(Failed(child.reason(exc)))
        return
    w, h = size
    views = _views(shm.buf, size)

    def render(message: Render) -> Rendered:
        t0 = time.perf_counter()
        images = renderer.render(Pose(x=message.x, y=message.y, heading=message.heading))
        for view, image in zip(views, images, strict=True):
            if image.shape[:2] != (h, w):
                image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
            np.copyto(view, image)
        return Rendered((time.perf_counter() - t0) * 1000.0)

    channel.ready()
    try:
        child.serve(channel, render)
    finally:
        child.detach(shm)  # the process ends next: the views need not go first


class DemoRenderer:
    """Client of the render process: ``render(pose)`` -> (ff, df) BGR arrays of ``size``."""

    def __init__(self, rig: str = DEFAULT_RIG, size: tuple[int, int] = (640, 480)) -> None:
        self.rig = rig or DEFAULT_RIG
        self.size = size
        self.last_ms = 0.0
        self._shm = SharedBlock(2 * size[0] * size[1] * 3)
        self._child = ChildProcess(_render_main, "telestitch-demo")
        try:
            self._child.start(self._shm.name, self.rig, size, timeout=START_TIMEOUT_S)
        except BaseException:
            self._shm.close()
            raise

    def render(self, pose: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
        x, y, heading = (float(v) for v in pose)
        try:
            rendered = self._child.call(Render(x, y, heading), RENDER_TIMEOUT_S)
        except ChildFailed as exc:
            raise RuntimeError(f"the demo renderer: {exc}") from None
        self.last_ms = rendered.ms
        ff, df = (view.copy() for view in _views(self._shm.buf, self.size))
        return ff, df

    def close(self) -> None:
        self._child.stop()
        self._shm.close()
