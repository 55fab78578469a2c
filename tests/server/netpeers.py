"""The network peers of the issue 16 tests, each a real Debian program on loopback, on free
ports, in a temporary directory of its own, stopped (by its own PID) at the end: coturn
(``turnserver``) and Janus. And what the TURN, HTTPS and Janus tests check of a page alike:
it plays the video and its control socket drives the robot."""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from .harness import free_port, require, wait_for

TURNSERVER = "/usr/bin/turnserver"
JANUS = "/usr/bin/janus"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


class Daemon:
    """A program started by a test, its output in ``log``; stopped by its own PID."""

    def __init__(self, argv: list[str], log: Path, cwd: Path, env: dict | None = None) -> None:
        self.log = log
        self._out = open(log, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            argv, cwd=cwd, stdout=self._out, stderr=subprocess.STDOUT, env=env
        )

    def wait_port(self, port: int, what: str, timeout: float = 20) -> None:
        def up() -> bool:
            if self.proc.poll() is not None:
                pytest.fail(f"{what} exited ({self.proc.returncode}):\n{self.tail()}")
            return _listening(port)

        wait_for(up, timeout, f"{what} to listen on {port}", interval=0.1)

    def tail(self, n: int = 40) -> str:
        with contextlib.suppress(OSError):
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._out.close()


class Coturn(Daemon):
    """coturn on 127.0.0.1 with the TURN REST API's shared secret (``use-auth-secret``),
    relaying between loopback peers (refused by default: ``--allow-loopback-peers``)."""

    def __init__(self, directory: Path, secret: str) -> None:
        require(TURNSERVER, "coturn")
        directory.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.secret = secret
        self.url = f"turn:127.0.0.1:{self.port}?transport=udp"
        low = 20000 + (self.port * 7) % 20000  # a relay port range of its own, out of the
        argv = [  # kernel's ephemeral range (aioice's and Chromium's sockets)
            TURNSERVER,
            "-n",  # no configuration file: everything is here
            "--listening-ip=127.0.0.1",
            "--relay-ip=127.0.0.1",
            f"--listening-port={self.port}",
            f"--min-port={low}",
            f"--max-port={low + 200}",
            "--use-auth-secret",
            f"--static-auth-secret={secret}",
            "--realm=telestitch.test",
            "--allow-loopback-peers",
            "--no-tls",
            "--no-dtls",
            "--no-cli",
            f"--pidfile={directory / 'turnserver.pid'}",
            f"--userdb={directory / 'turndb.sqlite'}",
            "--log-file=stdout",
            "--simple-log",
            "--verbose",
        ]
        super().__init__(argv, directory / "turnserver.log", directory)
        self.wait_port(self.port, "turnserver")

    def allocations(self) -> int:
        """Relay allocations made so far, from its log."""
        return self.log.read_text(errors="replace").count("ALLOCATE processed, success")


def https_client(server: Any) -> None:
    """Point ``server`` (a harness.ServerProcess started with tls_cert/tls_key) at https,
    accepting its self-signed certificate."""
    import httpx

    server.url = f"https://127.0.0.1:{server.port}"
    server.client.close()
    server.client = httpx.Client(base_url=server.url, timeout=20, verify=False)


def plays_and_drives(page: Any, server: Any, frames: int = 60) -> dict[str, Any]:
    """The page (a driver: no ``?view=1``) shows ``frames`` new frames and its control
    socket moves the sim robot (ArrowUp held) and stops it; its fps over them."""
    wait_for(lambda: page.evaluate("window.telestitch.stream.frames") > 3, 60, "the page's video")
    wait_for(lambda: page.evaluate("window.telestitch.control.open"), 20, "the control socket")
    wait_for(lambda: page.evaluate("window.telestitch.control.role") == "driver", 10, "driving")
    start, t0 = page.evaluate("window.telestitch.stream.frames"), time.monotonic()
    wait_for(
        lambda: page.evaluate("window.telestitch.stream.frames") >= start + frames,
        30,
        f"{frames} more frames",
    )
    fps = (page.evaluate("window.telestitch.stream.frames") - start) / (time.monotonic() - t0)
    page.keyboard.down("ArrowUp")
    try:
        wait_for(
            lambda: server.status()["robot"]["speeds"]["linear"] > 0.05,
            10,
            "the robot to drive forward (a command over the control socket)",
        )
    finally:
        page.keyboard.up("ArrowUp")
    wait_for(lambda: server.status()["robot"]["speeds"]["linear"] == 0.0, 10, "the robot to stop")
    return {"fps": fps, "url": page.evaluate("window.telestitch.control.url")}


JANUS_LIB = Path("/usr/lib/x86_64-linux-gnu/janus")


def _all_but(folder: str, keep: str) -> str:
    """The ``disable = "..."`` list of a janus.jcfg section: every module in ``folder`` but
    ``keep`` (Janus loads every module it finds unless told not to)."""
    names = sorted(p.name for p in (JANUS_LIB / folder).glob("*.so") if p.name != keep)
    return ",".join(names)


class Janus(Daemon):
    """Janus on loopback with only the streaming plugin and the HTTP transport, from a
    configuration folder of its own (``-F``), and one RTP mountpoint (id 1) for the FDF
    video: what README's "Many viewers: Janus" section sets up, on free ports."""

    def __init__(self, directory: Path, codec: str = "vp8", payload_type: int = 96) -> None:
        require(JANUS, "janus")
        directory.mkdir(parents=True, exist_ok=True)
        self.http_port = free_port()
        self.video_port = free_udp_port()
        self.api = f"http://127.0.0.1:{self.http_port}/janus"
        (directory / "janus.jcfg").write_text(
            f"""general: {{
  configs_folder = "{directory}"
  plugins_folder = "{JANUS_LIB / "plugins"}"
  transports_folder = "{JANUS_LIB / "transports"}"
  events_folder = "{JANUS_LIB / "events"}"
  loggers_folder = "{JANUS_LIB / "loggers"}"
  debug_level = 4
  session_timeout = 30
}}
media: {{
}}
nat: {{
  ice_enforce_list = "127.0.0.1"
}}
plugins: {{
  disable = "{_all_but("plugins", "libjanus_streaming.so")}"
}}
transports: {{
  disable = "{_all_but("transports", "libjanus_http.so")}"
}}
loggers: {{
  disable = "{_all_but("loggers", "")}"
}}
events: {{
  broadcast = false
  disable = "{_all_but("events", "")}"
}}
"""
        )
        (directory / "janus.transport.http.jcfg").write_text(
            f"""general: {{
  json = "plain"
  base_path = "/janus"
  http = true
  port = {self.http_port}
  ip = "127.0.0.1"
  https = false
}}
admin: {{
  admin_http = false
}}
"""
        )
        (directory / "janus.plugin.streaming.jcfg").write_text(
            f"""general: {{
}}
fdf: {{
  type = "rtp"
  id = 1
  description = "telestitch FDF video"
  audio = false
  video = true
  videoport = {self.video_port}
  videortcpport = {self.video_port + 1}
  videoiface = "127.0.0.1"
  videopt = {payload_type}
  videocodec = "{codec}"
  playoutdelay_ext = true
}}
"""
        )
        argv = [JANUS, "-C", str(directory / "janus.jcfg"), "-F", str(directory), "-o"]
        super().__init__(argv, directory / "janus.log", directory)
        self.wait_port(self.http_port, "janus")
