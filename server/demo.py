"""The demo cameras' renderer, in a process of its own (it costs most of a core at 30 fps, and
must not hold the service's GIL): it renders the FF and DF views of a ``stitching.scenes`` rig
from the pose it is sent, into shared memory."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
import time
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory

import cv2
import numpy as np

DEFAULT_RIG = "pano_level"


def rig_names() -> list[str]:
    from stitching.scenes import RIGS

    return list(RIGS)


def _serve(conn: Connection, shm_name: str, rig: str, size: tuple[int, int]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C is the service's to handle
    shm = SharedMemory(name=shm_name)  # owned by the service process (shared tracker)
    try:
        from stitching.scenes import RIGS, Pose, Renderer

        if rig not in RIGS:
            raise ValueError(f"unknown demo rig {rig!r}: choose one of {', '.join(RIGS)}")
        renderer = Renderer(RIGS[rig])
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    w, h = size
    n = w * h * 3
    views = [np.frombuffer(shm.buf, np.uint8, n, i * n).reshape(h, w, 3) for i in range(2)]
    conn.send(("ready", None))
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return
            if msg is None:
                return
            x, y, heading = msg
            t0 = time.perf_counter()
            images = renderer.render(Pose(x=x, y=y, heading=heading))
            for view, image in zip(views, images, strict=True):
                if image.shape[:2] != (h, w):
                    image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
                np.copyto(view, image)
            conn.send(("frame", (time.perf_counter() - t0) * 1000.0))
    finally:
        del views
        with contextlib.suppress(BufferError, OSError):
            shm.close()


class DemoRenderer:
    """Client of the render process: ``render(pose)`` -> (ff, df) BGR arrays of ``size``."""

    def __init__(self, rig: str = DEFAULT_RIG, size: tuple[int, int] = (640, 480)) -> None:
        self.rig = rig or DEFAULT_RIG
        self.size = size
        self.last_ms = 0.0
        ctx = mp.get_context("spawn")
        self._shm = SharedMemory(create=True, size=2 * size[0] * size[1] * 3)
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve,
            args=(child, self._shm.name, self.rig, size),
            name="telestitch-demo",
            daemon=True,
        )
        self._proc.start()
        child.close()
        try:
            if not self._conn.poll(120):
                raise RuntimeError("the demo renderer did not start")
            kind, payload = self._conn.recv()
        except (EOFError, OSError) as exc:
            self.close()
            raise RuntimeError(f"the demo renderer died: {exc}") from None
        except BaseException:
            self.close()
            raise
        if kind != "ready":
            self.close()
            raise RuntimeError(payload)

    def render(self, pose: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
        self._conn.send(tuple(float(v) for v in pose))
        if not self._conn.poll(10):
            raise RuntimeError("the demo renderer hangs")
        kind, payload = self._conn.recv()
        self.last_ms = payload
        w, h = self.size
        n = w * h * 3
        return tuple(  # type: ignore[return-value]
            np.frombuffer(self._shm.buf, np.uint8, n, i * n).reshape(h, w, 3).copy()
            for i in range(2)
        )

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._conn.send(None)
        self._proc.join(timeout=2)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2)
        with contextlib.suppress(Exception):
            self._conn.close()
        with contextlib.suppress(Exception):
            self._shm.close()
        with contextlib.suppress(Exception):
            self._shm.unlink()
