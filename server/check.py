"""``telestitch serve --check``: the settings are already valid (the command exits 2 naming the
field otherwise); here each camera is opened once and one frame read from it: V4L2, RTSP and
files through the service's own PyAV opening (:meth:`server.sources.PyAVSource.open`, with its
timeouts), the demo by rendering one frame pair through :class:`server.demo.DemoRenderer`.
Also checked: the state directory can be written and the web pages are installed.

Prints one line per camera (name, URI, ok or failed with the reason, frame size, fps if known)
and returns 0 when everything is usable, 1 otherwise.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from .camera_uri import CameraSpec
from .settings import Settings

#: Extra seconds allowed past a camera's own open and read timeouts before it is given up.
GRACE_S = 5.0
#: The demo renderer's process imports the scene and loads its textures first.
DEMO_TIMEOUT_S = 150.0


@dataclass
class CameraCheck:
    """What opening one camera found."""

    name: str
    spec: CameraSpec
    ok: bool = False
    error: str | None = None
    size: tuple[int, int] | None = None
    fps: float | None = None
    detail: str = ""
    seconds: float = 0.0

    def line(self) -> str:
        head = f"{self.name} ({self.spec.shown})"
        if not self.ok:  # FFmpeg's reasons quote the URL, password and all
            return f"{head}: failed: {self.spec.hide(str(self.error))}"
        parts = [f"{self.size[0]}x{self.size[1]}" if self.size else "size unknown"]
        parts.append(f"{self.fps:g} fps" if self.fps else "fps unknown")
        if self.detail:
            parts.append(self.detail)
        return f"{head}: ok, {', '.join(parts)} (opened in {self.seconds:.1f} s)"


def probe_pyav(name: str, spec: CameraSpec, settings: Settings) -> CameraCheck:
    """Open a V4L2 device, RTSP stream or file as the service does and decode one frame."""
    from .sources import CameraFeed, PyAVSource, describe_error

    result = CameraCheck(name, spec)
    source = PyAVSource(CameraFeed(name, spec), settings)  # never started: only its open()
    t0 = time.monotonic()
    try:
        container = source.open()
    except Exception as exc:
        waited = time.monotonic() - t0
        if spec.kind == "rtsp" and waited >= 0.9 * max(settings.read_timeout_s, 2.0):
            # FFmpeg's reason for a camera that never answers is seldom "timeout"
            raise RuntimeError(f"no answer within {waited:.0f} s ({describe_error(exc)})") from exc
        raise
    try:
        if not container.streams.video:
            raise RuntimeError("no video stream")
        stream = container.streams.video[0]
        frame = next(iter(container.decode(stream)), None)
        if frame is None:
            raise RuntimeError("no video frame")
        rate = stream.average_rate or stream.guessed_rate
        result.size = (frame.width, frame.height)
        result.fps = round(float(rate), 2) if rate else None
        result.detail = stream.codec_context.name
        result.ok = True
    finally:
        container.close()
    return result


def probe_demo(names: list[str], rig: str, settings: Settings) -> list[CameraCheck]:
    """Render one FF/DF pair of the demo rig (as the demo source does) for ``names``."""
    from .demo import DemoRenderer

    renderer = DemoRenderer(rig, tuple(settings.demo_size))
    try:
        ff, df = renderer.render((0.0, 0.0, 0.0))
    finally:
        renderer.close()
    views = {"ff": ff, "df": df}
    spec = CameraSpec("demo", rig)
    detail = f"demo rig {renderer.rig}"
    return [
        CameraCheck(
            n,
            spec,
            True,
            size=(views[n].shape[1], views[n].shape[0]),
            fps=settings.fps,
            detail=detail,
        )
        for n in names
    ]


def _run_with_timeout(
    fn: Callable[[], list[CameraCheck]], timeout: float
) -> tuple[list[CameraCheck] | None, str | None, float]:
    """``fn()`` in a daemon thread: (result, None, seconds) or (None, reason, seconds)."""
    from .sources import describe_error

    box: dict[str, object] = {}

    def target() -> None:
        try:
            box["result"] = fn()
        except BaseException as exc:  # any failure is the camera's reason
            box["error"] = describe_error(exc)

    t0 = time.monotonic()
    thread = threading.Thread(target=target, name="telestitch-check", daemon=True)
    thread.start()
    thread.join(timeout)
    seconds = time.monotonic() - t0
    if thread.is_alive():
        return None, f"timed out after {timeout:.0f} s", seconds
    if "error" in box:
        return None, str(box["error"]), seconds
    return box["result"], None, seconds  # type: ignore[return-value]


def check_cameras(settings: Settings) -> list[CameraCheck]:
    """Open every configured camera once, all at the same time; one result per camera, in
    the order ff, df."""
    specs = settings.cameras
    jobs: list[tuple[list[str], Callable[[], list[CameraCheck]], float]] = []
    demo: dict[str, list[str]] = {}
    live_timeout = max(settings.read_timeout_s, 2.0) + 2 * settings.read_timeout_s + GRACE_S
    for name, spec in specs.items():
        if spec.kind == "demo":
            demo.setdefault(spec.target, []).append(name)
        else:
            jobs.append(([name], lambda n=name, s=spec: [probe_pyav(n, s, settings)], live_timeout))
    for rig, names in demo.items():
        jobs.append((names, lambda r=rig, ns=names: probe_demo(ns, r, settings), DEMO_TIMEOUT_S))

    results: dict[str, CameraCheck] = {}
    lock = threading.Lock()

    def run(names: list[str], fn: Callable[[], list[CameraCheck]], timeout: float) -> None:
        found, error, seconds = _run_with_timeout(fn, timeout)
        with lock:
            for i, name in enumerate(names):
                check = found[i] if found else CameraCheck(name, specs[name], error=error)
                check.seconds = seconds
                results[name] = check

    threads = [threading.Thread(target=run, args=job, daemon=True) for job in jobs]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return [results[name] for name in specs]


def writable_dir(path: Path) -> str | None:
    """None if ``path`` is (or can be created as) a writable directory, else why not."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        return f"{probe} is not a directory"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"{probe} is not writable by this user (uid {os.getuid()})"
    return None


def run_check(settings: Settings, config_file: str | None = None, out: TextIO | None = None) -> int:
    """Print the findings; 0 if the service can run with these settings and cameras, else 1."""
    out = out or sys.stdout
    source = f"config file {config_file} + environment" if config_file else "environment"
    cams = f"FF {settings.cameras['ff'].shown}, DF {settings.cameras['df'].shown}"
    print(f"settings: ok ({source}; {cams})", file=out, flush=True)
    problems: list[str] = []

    for check in check_cameras(settings):
        print(f"camera {check.line()}", file=out, flush=True)
        if not check.ok:
            problems.append(f"camera {check.name} ({check.spec.shown}) failed")

    why = writable_dir(settings.state_dir)
    print(f"state dir {settings.state_dir}: {why or 'writable'}", file=out)
    if why:
        problems.append("state dir not writable")

    from .app import web_dir  # also proves the service's own imports (FastAPI, aiortc) work

    pages = web_dir(settings)
    if pages is not None and (pages / "index.html").is_file():
        print(f"web pages: {pages}", file=out)
    else:
        print(f"web pages: missing ({settings.web_dir or 'the installed web/ package'})", file=out)
        problems.append("web pages missing")

    if problems:
        print(f"check failed: {'; '.join(problems)}", file=out, flush=True)
        return 1
    print("check ok", file=out, flush=True)
    return 0
