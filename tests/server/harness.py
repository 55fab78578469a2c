"""Helpers for the live-service tests: the service in a subprocess (``python -m server``, the
same code path as ``telestitch serve``), headless Chromium through Playwright, waiting."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
import pytest

from server.clients import CHROMIUM, CHROMIUM_FLAGS

__all__ = ["CHROMIUM", "CHROMIUM_FLAGS"]

ROOT = Path(__file__).resolve().parents[2]
SYSTEM_PYTHON = "/usr/bin/python3"

T = TypeVar("T")


def require(path: str, package: str) -> None:
    """Fail (not skip) when a system tool that scripts/test.sh installs is missing."""
    if not Path(path).exists():
        pytest.fail(f"{path} is missing: apt-get install {package} (scripts/test.sh does it)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(check: Callable[[], T], timeout: float, what: str, interval: float = 0.1) -> T:
    """Poll ``check`` until it returns something truthy; fail naming ``what`` on timeout."""
    deadline = time.monotonic() + timeout
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = check()
        except (httpx.HTTPError, KeyError, TypeError) as exc:
            last = exc
        if last and not isinstance(last, Exception):
            return last
        time.sleep(interval)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what} (last: {last!r})")


class ServerProcess:
    """``python -m server`` on a free port with ``TELESTITCH_*`` settings from ``env``."""

    def __init__(self, state_dir: Path, log_path: Path, **settings: Any) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.state_dir = state_dir
        self.log_path = log_path
        env = {k: v for k, v in os.environ.items() if not k.startswith("TELESTITCH_")}
        env.update(
            TELESTITCH_STATE_DIR=str(state_dir),
            TELESTITCH_ICE_HOST_ADDRESSES='["127.0.0.1"]',
            TELESTITCH_LOG_LEVEL="warning",
            PYTHONUNBUFFERED="1",
        )
        for key, value in settings.items():
            env[f"TELESTITCH_{key.upper()}"] = str(value)
        self.env = env
        self.proc: subprocess.Popen | None = None
        self.client = httpx.Client(base_url=self.url, timeout=20)

    def start(self) -> ServerProcess:
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server", "--host", "127.0.0.1", "--port", str(self.port)],
            cwd=ROOT,
            env=self.env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        return self

    def wait_healthy(self, timeout: float = 90) -> None:
        def up() -> bool:
            if self.proc is not None and self.proc.poll() is not None:
                pytest.fail(f"the server exited ({self.proc.returncode}):\n{self.log_tail()}")
            return self.client.get("/api/health").status_code == 200

        wait_for(up, timeout, "the server to be healthy", interval=0.25)

    def status(self) -> dict[str, Any]:
        return self.client.get("/api/status").json()

    def log_tail(self, n: int = 60) -> str:
        with contextlib.suppress(OSError):
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        return ""

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.client.close()
        with contextlib.suppress(Exception):
            self._log.close()


@contextlib.contextmanager
def chromium() -> Iterator[Any]:
    """A headless Chromium (Playwright's Browser), closed after."""
    require(CHROMIUM, "chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS)
        try:
            yield browser
        finally:
            browser.close()


@contextlib.contextmanager
def playing_page(server: ServerProcess, frames: int) -> Iterator[Any]:
    """``server`` started and healthy, and a headless Chromium page on its ``/`` that has
    shown more than ``frames`` frames; the browser closed and the server stopped after."""
    require(CHROMIUM, "chromium")
    server.start()
    try:
        server.wait_healthy()
        with chromium() as browser:
            page = browser.new_page()
            page.goto(server.url + "/")
            wait_for(
                lambda: page.evaluate("window.telestitch.stream.frames") > frames,
                60,
                f"{frames} frames in the browser",
            )
            yield page
    finally:
        server.stop()


def file_server(directory: Path, videos: dict[str, Path], **settings: Any) -> ServerProcess:
    """The service on two looping clips (``videos["ff"]``, ``videos["df"]``), its state and
    log in ``directory``."""
    return ServerProcess(
        directory / "state",
        directory / "server.log",
        ff=f"file:{videos['ff']}",
        df=f"file:{videos['df']}",
        **settings,
    )


def aligned(server: ServerProcess) -> Iterator[ServerProcess]:
    """For a module fixture: ``server`` started, healthy and aligned; stopped after, with
    its log's tail printed."""
    server.start()
    try:
        server.wait_healthy()
        wait_for(lambda: server.status()["model"], 120, "the initial alignment", interval=0.25)
        yield server
    finally:
        server.stop()
        print(server.log_tail(30))


class RtspStream:
    """One GStreamer RTSP server (tests/rtsp_server.py under the system Python)."""

    def __init__(self, image: Path, log_path: Path, port: int | None = None) -> None:
        self.image = image
        self.port = port or free_port()
        self.url = f"rtsp://127.0.0.1:{self.port}/cam"
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 30) -> float:
        """Start it; the seconds until it listens."""
        require(SYSTEM_PYTHON, "python3-gi")
        t0 = time.monotonic()
        self.proc = subprocess.Popen(
            [
                SYSTEM_PYTHON,
                str(Path(__file__).with_name("rtsp_server.py")),
                *("--port", str(self.port), "--image", str(self.image)),
            ],
            stdout=subprocess.PIPE,
            stderr=open(self.log_path, "ab"),  # noqa: SIM115
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("READY"):
            self.proc.kill()
            pytest.fail(
                f"the RTSP server did not start ({line!r}):\n{self.log_path.read_text()[-3000:]}"
                "\n(needs gir1.2-gst-rtsp-server-1.0, python3-gi, gstreamer1.0-plugins-ugly)"
            )
        return time.monotonic() - t0

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None
