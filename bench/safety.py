"""``telestitch bench safety``: how fast the robot stops and what hostile clients cost, each
figure beside its bound; exit 1 when one is missed. The tests (tests/server/test_hostile.py)
check order and cause only, so that a slow machine does not fail them; this is where the
times are held to account.

Against a real ``telestitch serve`` on the demo, with a token, on 127.0.0.1:

- one drive, then only heartbeats: zero speed within ``deadman_s`` + 100 ms of the drive;
- a flood of drives, then STOP: zero within 100 ms of STOP;
- the video frozen (the stitching worker stopped with SIGSTOP): driving refused within
  0.6 s of its last frame;
- 200 WebRTC offers from one address: /api/health p95 < 100 ms meanwhile (and how many were
  answered); the peers they made, which never connect, dropped within about 10 s;
- a 64 MiB body (with Content-Length, and chunked): the service's RSS grows < 20 MB.

In this process, on a real control hub and simulated robot: the event loop blocked for 1 s,
zero within ``deadman_s`` + 100 ms, from the watchdog thread. (Nothing can block the event
loop of another process from outside without stopping its threads too.)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from server.clients import offer_without_candidates

from .service import ServiceUnderTest, free_port, rss_mb

TOKEN = "bench-safety-token"
DEADMAN_S = 0.3
RUNS = 5
OFFERS = 200
BODY_BYTES = 64 * 1024 * 1024
#: The bounds (ms, or MB for memory).
STOP_MS = 100.0
FROZEN_MS = 600.0
HEALTH_P95_MS = 100.0
#: "Dropped within about 10 s" (the watchdog looks every second, at 9 s of age).
DROP_S = 10.5
RSS_GROWTH_MB = 20.0


def add_command(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "safety",
        help="how fast the robot stops, and what hostile clients cost",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--work", type=Path, help="directory for the service's state and log")
    p.set_defaults(func=run)
    return p


class SafetyService(ServiceUnderTest):
    """The demo service with a token and the bench's deadman, in its own process."""

    def __init__(self, work: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("TELESTITCH_")}
        env.update(
            TELESTITCH_STATE_DIR=str(work / "state"),
            TELESTITCH_TOKEN=TOKEN,
            TELESTITCH_DEADMAN_S=str(DEADMAN_S),
            TELESTITCH_ICE_HOST_ADDRESSES='["127.0.0.1"]',
            TELESTITCH_LOG_LEVEL="warning",
        )
        self._launch(work, env)

    @property
    def ws_url(self) -> str:
        return self.url.replace("http", "ws") + "/ws/control"

    def robot(self) -> dict[str, Any]:
        return self.get("/api/status")["robot"]


async def _next(ws, kind: str) -> dict[str, Any]:
    while True:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if msg["type"] == kind:
            return msg


async def _driving(svc: SafetyService):
    import websockets

    # Unbounded, as a browser buffers: with a full bounded queue websockets stops reading,
    # and close() waits out its 10 s timeout for a close frame it never reads.
    ws = await websockets.connect(svc.ws_url, max_queue=None)
    await ws.send(json.dumps({"type": "auth", "token": TOKEN}))
    await _next(ws, "hello")
    await ws.send(json.dumps({"type": "take"}))
    while not (await _next(ws, "state"))["driving"]:
        pass
    return ws


async def _until_still(svc: SafetyService, ws, keep_alive: bool) -> dict[str, Any]:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if keep_alive:
            await ws.send(json.dumps({"type": "heartbeat"}))
        r = await asyncio.to_thread(svc.robot)
        if r["speeds"] == {"linear": 0.0, "angular": 0.0} and r["stopped_at"]:
            return r
        await asyncio.sleep(0.05)
    raise RuntimeError(f"the robot did not stop: {r}")


async def drive_then_heartbeats(svc: SafetyService) -> list[float]:
    """ms from the drive reaching the robot to its stop, heartbeats coming all along."""
    out = []
    for _ in range(RUNS):
        ws = await _driving(svc)
        try:
            await ws.send(json.dumps({"type": "drive", "linear": 0.3, "angular": 0.0}))
            r = await _until_still(svc, ws, keep_alive=True)
            if r["last_stop"]["why"] != "drive expired":
                raise RuntimeError(f"stopped by {r['last_stop']}, not by the drive expiring")
            out.append((r["stopped_at"] - r["started_moving_at"]) * 1000)
        finally:
            await ws.close()
        await asyncio.sleep(0.3)
    return out


async def flood_then_stop(svc: SafetyService) -> list[float]:
    """ms from sending STOP, behind 400 drives, to the robot's stop."""
    out = []
    for _ in range(RUNS):
        ws = await _driving(svc)
        try:
            for _ in range(400):
                await ws.send(json.dumps({"type": "drive", "linear": 0.4, "angular": 0.2}))
            sent = time.time()
            await ws.send(json.dumps({"type": "stop"}))
            r = await _until_still(svc, ws, keep_alive=False)
            if r["last_stop"]["why"] != "stop":
                raise RuntimeError(f"stopped by {r['last_stop']}, not by STOP")
            out.append((r["stopped_at"] - sent) * 1000)
        finally:
            await ws.close()
        await asyncio.sleep(0.3)
    return out


async def frozen_video(svc: SafetyService) -> list[float]:
    """ms from the video's last frame (the stitching worker stopped) to the first drive
    refused as blind."""
    out = []
    for _ in range(RUNS):
        pid = (await asyncio.to_thread(svc.get, "/api/status"))["stitch"]["worker_pid"]
        ws = await _driving(svc)
        try:
            os.kill(pid, signal.SIGSTOP)
            frozen = time.time()
            try:
                refused = None
                while refused is None and time.time() - frozen < 10:
                    await ws.send(json.dumps({"type": "drive", "linear": 0.1, "angular": 0.0}))
                    try:
                        msg = json.loads(await asyncio.wait_for(ws.recv(), 0.02))
                    except TimeoutError:
                        continue
                    if msg["type"] == "error" and msg["error"] == "blind":
                        refused = time.time()
                if refused is None:
                    raise RuntimeError("driving was not refused while the video was frozen")
                # From the last frame, which the feeder may still have taken after SIGSTOP.
                output = (await asyncio.to_thread(svc.get, "/api/status"))["output"]
                last = time.time() - output["age_s"]
                out.append((refused - min(frozen, last)) * 1000)
            finally:
                os.kill(pid, signal.SIGCONT)
        finally:
            await ws.close()
        await asyncio.sleep(1.0)  # frames again
    return out


def health_during_offers(svc: SafetyService) -> tuple[list[float], list[int], float]:
    """/api/health times (ms) while ``OFFERS`` offers come from this address; their codes;
    and the seconds until the peers they made, which never connect, are all dropped."""
    import httpx

    sdp = offer_without_candidates()
    times: list[float] = []
    done = threading.Event()

    def probe() -> None:
        with httpx.Client(base_url=svc.url, timeout=20) as client:
            while not done.is_set():
                t0 = time.perf_counter()
                client.get("/api/health")
                times.append((time.perf_counter() - t0) * 1000)
                time.sleep(0.02)

    prober = threading.Thread(target=probe)
    prober.start()
    try:
        with httpx.Client(base_url=svc.url, timeout=60) as client, ThreadPoolExecutor(16) as pool:
            codes = list(
                pool.map(
                    lambda _: (
                        client.post(
                            "/api/webrtc/offer", json={"sdp": sdp, "type": "offer"}
                        ).status_code
                    ),
                    range(OFFERS),
                )
            )
    finally:
        done.set()
        prober.join()
    answered = time.monotonic()
    svc.wait(lambda: svc.get("/api/status")["peers"] == 0, 60, "the unconnected peers to go")
    return times, codes, time.monotonic() - answered


def _send_body(port: int, chunked: bool) -> None:
    head = f"POST /api/webrtc/offer HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
    head += "Content-Type: application/json\r\n"
    head += "Transfer-Encoding: chunked\r\n" if chunked else f"Content-Length: {BODY_BYTES}\r\n"
    block = b"{" * 65536
    piece = b"%x\r\n%s\r\n" % (len(block), block) if chunked else block
    with socket.create_connection(("127.0.0.1", port), timeout=20) as sock:
        try:
            sock.sendall(head.encode() + b"\r\n")
            for _ in range(BODY_BYTES // len(block)):
                sock.sendall(piece)
        except OSError:  # refused and closed before all of it was sent: as it should be
            pass


def rss_after_big_bodies(svc: SafetyService) -> tuple[float, float]:
    """The service's RSS (MB) before and after a 64 MiB body, sent both ways."""
    before = rss_mb([svc.proc.pid])
    for chunked in (False, True):
        _send_body(svc.port, chunked)
    time.sleep(1.0)
    return before, rss_mb([svc.proc.pid])


def watchdog_in_process() -> float:
    """ms from blocking the event loop (1 s) to the robot's zero speed."""
    from server.control.drivers import SimDriver
    from server.control.hub import ControlHub
    from server.settings import load_settings

    hub = ControlHub(load_settings(deadman_s=DEADMAN_S, token=TOKEN), SimDriver())
    zeroed: list[float] = []
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(0.001):
            if not zeroed and hub.driver.speeds == (0.0, 0.0):
                zeroed.append(time.monotonic())

    async def scenario() -> float:
        await hub.start()
        try:
            client = hub.connect(TOKEN)
            hub.handle(client, json.dumps({"type": "take"}))
            hub.handle(client, json.dumps({"type": "drive", "linear": 0.3, "angular": 0}))
            await asyncio.sleep(0.05)  # the loop runs, the robot drives
            threading.Thread(target=watch, daemon=True).start()
            blocked = time.monotonic()
            time.sleep(1.0)  # the event loop is blocked
            return blocked
        finally:
            stop.set()
            await hub.stop()

    blocked = asyncio.run(scenario())
    if not zeroed or hub.last_stop is None or hub.last_stop["why"] != "watchdog":
        raise RuntimeError(f"the watchdog did not stop the robot ({hub.last_stop})")
    return (zeroed[0] - blocked) * 1000


def _row(name: str, value: float, bound: float, unit: str) -> bool:
    ok = value < bound
    print(
        f"  {name:<58} {value:8.1f} {unit:<3} < {bound:7.1f} {unit:<3} {'PASS' if ok else 'FAIL'}"
    )
    return ok


def run(args: argparse.Namespace) -> int:
    work = args.work or Path(tempfile.mkdtemp(prefix="telestitch-bench-safety-"))
    work.mkdir(parents=True, exist_ok=True)
    svc = SafetyService(work)
    try:
        svc.wait(lambda: svc.get("/api/status")["model"], 180, "the demo's alignment")
        svc.wait(lambda: svc.get("/api/status")["output"]["age_s"] < 0.2, 30, "fresh frames")
        expiry = asyncio.run(drive_then_heartbeats(svc))
        stop = asyncio.run(flood_then_stop(svc))
        frozen = asyncio.run(frozen_video(svc))
        health, codes, dropped_s = health_during_offers(svc)
        rss = rss_after_big_bodies(svc)
        alive = svc.http.get("/api/health").status_code == 200
    finally:
        svc.stop()
    watchdog = [watchdog_in_process() for _ in range(RUNS)]

    deadline = DEADMAN_S * 1000 + 100
    health.sort()
    p95 = health[min(len(health) - 1, int(0.95 * len(health)))]
    print(f"telestitch bench safety (deadman_s {DEADMAN_S}, worst of {RUNS} runs; log {work})")
    results = [
        _row("one drive, then heartbeats: drive -> zero", max(expiry), deadline, "ms"),
        _row("a flood of drives, then STOP: STOP -> zero", max(stop), STOP_MS, "ms"),
        _row("event loop blocked 1 s: block -> zero (watchdog)", max(watchdog), deadline, "ms"),
        _row("video frozen: last frame -> driving refused", max(frozen), FROZEN_MS, "ms"),
        _row(f"/api/health p95 during {OFFERS} offers", p95, HEALTH_P95_MS, "ms"),
        _row("peers that never connect: last answer -> all dropped", dropped_s, DROP_S, "s"),
        _row("RSS growth after 64 MiB bodies", rss[1] - rss[0], RSS_GROWTH_MB, "MB"),
    ]
    answered = codes.count(200)
    print(
        f"  {OFFERS} offers: {answered} answered, {codes.count(429)} rate-limited, "
        f"{codes.count(503)} over the viewer cap; service healthy after: {alive}"
    )
    for name, values in (("drive -> zero", expiry), ("STOP -> zero", stop)):
        print(f"  {name} each run (ms): {', '.join(f'{v:.1f}' for v in values)}")
    return 0 if all(results) and alive else 1
