"""The service a benchmark measures: ``python -m server`` in a process of its own on the
given clips, and the CPU time and memory of its process tree (from ``/proc``)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from server import procfs


def process_tree(root: int) -> list[int]:
    parents: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := procfs.stat_fields(int(entry))) is not None:
            parents.setdefault(int(st[1]), []).append(int(entry))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += parents.get(pid, [])
    return out


def cpu_seconds(pids: list[int]) -> dict[int, float]:
    return {pid: s for pid in pids if (s := procfs.cpu_seconds(pid)) is not None}


def rss_mb(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1])
        except OSError:
            pass
    return total / 1024.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServiceUnderTest:
    def __init__(
        self,
        work: Path,
        clips: dict[str, Path],
        fps: int,
        codec: str,
        max_viewers: int = 4,
        settings: dict[str, str] | None = None,
    ) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        state = work / "state"
        if state.exists():
            for p in sorted(state.rglob("*"), reverse=True):
                p.unlink() if p.is_file() else p.rmdir()
        env = {k: v for k, v in os.environ.items() if not k.startswith("TELESTITCH_")}
        env.update(
            TELESTITCH_FF=f"file:{clips['ff']}",
            TELESTITCH_DF=f"file:{clips['df']}",
            TELESTITCH_FPS=str(fps),
            TELESTITCH_CODECS=json.dumps([codec]),
            TELESTITCH_STATE_DIR=str(state),
            TELESTITCH_LATENCY_PROBE="1",
            TELESTITCH_ICE_HOST_ADDRESSES='["127.0.0.1"]',
            TELESTITCH_LOG_LEVEL="warning",
            TELESTITCH_MAX_PEERS_PER_ADDRESS=str(max(4, max_viewers)),
        )
        env.update({f"TELESTITCH_{k.upper()}": v for k, v in (settings or {}).items()})
        self._launch(work, env)

    def _launch(self, work: Path, env: dict[str, str]) -> None:
        self.log = open(work / "server.log", "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server", "--host", "127.0.0.1", "--port", str(self.port)],
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        import httpx

        self.http = httpx.Client(base_url=self.url, timeout=20)

    def get(self, path: str) -> Any:
        return self.http.get(path).json()

    def wait(self, check, timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited ({self.proc.returncode}); see its log")
            try:
                if value := check():
                    return value
            except Exception:  # not up yet
                pass
            time.sleep(0.2)
        raise RuntimeError(f"timed out waiting for {what}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.http.close()
        self.log.close()
