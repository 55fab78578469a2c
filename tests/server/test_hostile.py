"""Hostile clients against a real ``telestitch serve`` with a token (issue 15): each attack
of the issue, and what must hold after it. The timed figures of the issue (how fast the robot
stops, how long a stalled loop or a frozen video takes, /api/health under offers, memory on a
64 MiB body) are measured by ``telestitch bench safety``; here only order and causality are
checked, with generous timeouts.

Everything goes to 127.0.0.1. The offers carry no ICE candidates, so that the server sends
no connectivity check anywhere (and none of those peers ever connects, as a stranger's would
not)."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import shutil
import signal
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import websockets

from server.clients import offer_without_candidates

from .harness import file_server, free_port, wait_for

pytestmark = pytest.mark.slow

TOKEN = "hostile-test-token"
WITH_TOKEN = {"X-Telestitch-Token": TOKEN}
DEADMAN_S = 1.0
PER_ADDRESS = 3


@pytest.fixture(scope="module")
def server(tmp_path_factory, carpark_videos, carpark_model_file):
    d = tmp_path_factory.mktemp("hostile")
    (d / "state").mkdir()
    shutil.copyfile(carpark_model_file, d / "state" / "model.npz")
    s = file_server(
        d,
        carpark_videos,
        token=TOKEN,
        deadman_s=DEADMAN_S,
        max_peers_per_address=PER_ADDRESS,
        max_sockets_per_address=6,
    ).start()
    try:
        s.wait_healthy()
        wait_for(lambda: s.status()["model"], 60, "the saved model")
        wait_for(lambda: s.status()["control"]["view_model_id"], 30, "the control view")
        yield s
    finally:
        s.stop()
        print(s.log_tail(40))


def ws_url(server) -> str:
    return server.url.replace("http", "ws") + "/ws/control"


async def next_of(ws, kind: str, timeout: float = 10) -> dict:
    while True:
        msg = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        if msg["type"] == kind:
            return msg


async def connect(server):
    """A control socket that buffers what it has not read yet, as a browser does: with
    websockets' bounded queue, a socket that stops reading stops its TCP reads too, and its
    close() then waits out the 10 s close timeout for a close frame it never reads."""
    return await websockets.connect(ws_url(server), max_queue=None)


async def driver(server):
    """A control socket that holds control (with the token)."""
    ws = await connect(server)
    await ws.send(json.dumps({"type": "auth", "token": TOKEN}))
    await next_of(ws, "hello")
    await ws.send(json.dumps({"type": "take"}))
    state = await next_of(ws, "state")
    while not state["driving"]:
        state = await next_of(ws, "state")
    return ws


def robot(server) -> dict:
    return server.status()["robot"]


def still(server) -> dict:
    return wait_for(
        lambda: (r := robot(server))["speeds"] == {"linear": 0.0, "angular": 0.0} and r,
        10,
        "the robot to stand still",
    )


def raw_http(server, head: str, body: bytes = b"", read: bool = True) -> str:
    """One request over a plain socket (any Host header, any framing); the status line."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=20) as sock:
        sock.sendall(head.encode() + b"\r\n" + body)
        if not read:
            return ""
        return sock.makefile("rb").readline().decode(errors="replace").strip()


def upgrade(server, host: str, origin: str) -> str:
    key = base64.b64encode(os.urandom(16)).decode()
    return raw_http(
        server,
        f"GET /ws/control HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
        f"Origin: {origin}\r\n",
    )


# --------------------------------------------------------------------------- authorisation


def _ground_points(server) -> list[dict]:
    w, h = server.status()["output"]["size"]
    return [
        {"u": round(0.3 * w), "v": round(0.7 * h), "x": 2.0, "y": 1.0},
        {"u": round(0.7 * w), "v": round(0.7 * h), "x": 2.0, "y": -1.0},
        {"u": round(0.2 * w), "v": round(0.9 * h), "x": 0.6, "y": 0.5},
        {"u": round(0.8 * w), "v": round(0.9 * h), "x": 0.6, "y": -0.5},
    ]


def _disk(server) -> dict[str, float]:
    return {p.name: p.stat().st_mtime_ns for p in server.state_dir.iterdir() if p.is_file()}


def test_anonymous_and_cross_origin_writes_are_refused_and_change_nothing(server):
    points = {"points": _ground_points(server)}
    before_disk, before = _disk(server), server.status()
    evil = {"Origin": f"http://evil.example:{server.port}", "Sec-Fetch-Site": "cross-site"}
    attempts = [
        ("anonymous ground", "PUT", "/api/ground", {}, points),
        ("anonymous realign", "POST", "/api/realign", {}, None),
        ("wrong token", "POST", "/api/realign", {"X-Telestitch-Token": "guess"}, None),
        ("cross-origin ground", "PUT", "/api/ground", {**WITH_TOKEN, **evil}, points),
        ("cross-origin realign", "POST", "/api/realign", {**WITH_TOKEN, **evil}, None),
    ]
    for what, method, path, headers, body in attempts:
        r = server.client.request(method, path, headers=headers, json=body)
        assert r.status_code in (401, 403), (what, r.status_code, r.text)
    # What any web page can send without a preflight: a text/plain POST, cross-site.
    for headers in (evil, {**WITH_TOKEN, **evil}, WITH_TOKEN):
        r = server.client.post(
            "/api/realign", content=b"{}", headers={**headers, "Content-Type": "text/plain"}
        )
        assert r.status_code in (401, 403, 415), (headers, r.status_code)
    after = server.status()
    assert _disk(server) == before_disk
    assert after["alignment"]["job"] == before["alignment"]["job"]
    assert after["model"]["id"] == before["model"]["id"]
    assert server.client.get("/api/ground").status_code == 404  # still none set
    # The same requests from the page's own origin with the token are accepted.
    own = {**WITH_TOKEN, "Origin": server.url, "Sec-Fetch-Site": "same-origin"}
    r = server.client.put("/api/ground", json=points, headers=own)
    assert r.status_code == 200, r.text
    (server.state_dir / "ground.json").unlink()


def test_a_rebinding_host_is_refused_on_http_and_on_the_control_socket(server):
    evil = f"evil.example:{server.port}"
    status = raw_http(server, f"GET /api/status HTTP/1.1\r\nHost: {evil}\r\nConnection: close\r\n")
    assert " 403 " in status, status
    put = json.dumps({"points": _ground_points(server)}).encode()
    status = raw_http(
        server,
        f"PUT /api/ground HTTP/1.1\r\nHost: {evil}\r\nOrigin: http://{evil}\r\n"
        f"X-Telestitch-Token: {TOKEN}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(put)}\r\nConnection: close\r\n",
        put,
    )
    assert " 403 " in status, status
    assert " 403 " in upgrade(server, evil, f"http://{evil}")
    # The control: the same handshake to the server's own names is let in.
    for host in (f"127.0.0.1:{server.port}", f"localhost:{server.port}"):
        assert " 101 " in upgrade(server, host, f"http://{host}"), host
    assert server.status()["control"]["holder"] is None
    assert not (server.state_dir / "ground.json").exists()


def test_wrong_tokens_are_logged_and_backed_off_per_address(server):
    codes = [
        server.client.post("/api/realign", headers={"X-Telestitch-Token": f"guess{i}"}).status_code
        for i in range(6)
    ]
    assert codes[:4] == [401] * 4 and 429 in codes[4:], codes
    r = server.client.post("/api/realign", headers=WITH_TOKEN)
    assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1  # even the right one
    wait_for(lambda: "wrong token from 127.0.0.1" in server.log_tail(200), 10, "the log line")
    # Once the wait is over the right token works (and clears the count): past the token,
    # this body is refused for what it is.
    r = wait_for(
        lambda: (
            (r := server.client.put("/api/ground", json={}, headers=WITH_TOKEN)).status_code != 429
            and r
        ),
        60,
        "the backoff to end",
        interval=0.5,
    )
    assert r.status_code == 422


# --------------------------------------------------------------------------- resources


def test_a_64_mib_body_is_refused_before_it_is_read(server):
    size = 64 * 1024 * 1024
    status = raw_http(
        server,
        f"POST /api/webrtc/offer HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {size}\r\n",
        b"{" * 65536,  # a little of it: the answer comes without the rest
    )
    assert " 413 " in status, status
    # Without Content-Length (chunked), it is cut off at the cap as it comes.
    chunk = b"%x\r\n%s\r\n" % (65536, b"{" * 65536)
    with socket.create_connection(("127.0.0.1", server.port), timeout=20) as sock:
        sock.sendall(
            f"PUT /api/ground HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
            f"X-Telestitch-Token: {TOKEN}\r\nContent-Type: application/json\r\n"
            "Transfer-Encoding: chunked\r\n\r\n".encode()
        )
        sent = [0]

        def send_all() -> None:
            try:
                for _ in range(size // 65536):
                    sock.sendall(chunk)
                    sent[0] += len(chunk)
            except OSError:  # the server closed the connection: expected
                pass

        sender = threading.Thread(target=send_all, daemon=True)
        sender.start()
        status = sock.makefile("rb").readline().decode()
        with contextlib.suppress(OSError):  # the server may have closed it first
            sock.shutdown(socket.SHUT_RDWR)
        sender.join(30)
    assert " 413 " in status, status
    assert sent[0] < size  # it was not all taken in
    assert server.client.get("/api/health").status_code == 200


def test_200_offers_from_one_address_get_no_more_answers_than_the_cap(server):
    sdp = offer_without_candidates()
    with httpx.Client(base_url=server.url, timeout=60) as client:

        def offer(_: int) -> int:
            r = client.post("/api/webrtc/offer", json={"sdp": sdp, "type": "offer"})
            assert r.status_code in (200, 429, 503), r.text
            return r.status_code

        with ThreadPoolExecutor(16) as pool:
            codes = list(pool.map(offer, range(200)))
    answered = codes.count(200)
    print(f"200 offers: {answered} answered, {codes.count(429)} 429, {codes.count(503)} 503")
    assert 1 <= answered <= PER_ADDRESS
    assert server.client.get("/api/health").status_code == 200
    # None of those peers connects: they are dropped, and an offer is answered again.
    wait_for(lambda: server.status()["peers"] == 0, 60, "the unconnected peers to be dropped")
    r = wait_for(
        lambda: (
            (r := server.client.post("/api/webrtc/offer", json={"sdp": sdp})).status_code == 200
            and r
        ),
        30,
        "an answer after the drop",
        interval=0.5,
    )
    assert r.json()["viewer"]


def test_control_sockets_are_capped_per_address(server):
    async def scenario() -> int:
        opened = []
        try:
            for _ in range(6):
                opened.append(await connect(server))
            with pytest.raises(websockets.InvalidStatus) as refused:
                await connect(server)
            return refused.value.response.status_code
        finally:
            for ws in opened:
                await ws.close()

    assert asyncio.run(scenario()) == 403
    wait_for(lambda: server.status()["control"]["viewers"] == 0, 10, "the sockets to close")


# --------------------------------------------------------------------------- driving


def test_one_drive_then_only_heartbeats_stops_after_the_deadman(server):
    still(server)

    async def scenario() -> dict:
        ws = await driver(server)
        try:
            await ws.send(json.dumps({"type": "drive", "linear": 0.3, "angular": 0.0}))
            deadline = time.monotonic() + 3 * DEADMAN_S + 5
            while time.monotonic() < deadline:
                await ws.send(json.dumps({"type": "heartbeat"}))
                r = robot(server)
                if r["started_moving_at"] and r["speeds"]["linear"] == 0.0:
                    return {**r, "holder": server.status()["control"]["holder"]}
                await asyncio.sleep(0.05)
            pytest.fail(f"still moving on heartbeats alone: {robot(server)}")
        finally:
            await ws.close()

    r = asyncio.run(scenario())
    assert r["last_stop"]["why"] == "drive expired", r
    assert r["holder"] is not None  # the heartbeats kept control
    # Not before the deadman expired.
    assert r["stopped_at"] - r["started_moving_at"] >= DEADMAN_S - 0.02, r


def test_a_flood_of_drives_then_stop_stops_at_once(server):
    still(server)

    async def scenario() -> dict:
        ws = await driver(server)
        try:
            for _ in range(400):
                await ws.send(json.dumps({"type": "drive", "linear": 0.4, "angular": 0.2}))
            await ws.send(json.dumps({"type": "stop"}))
            rate = await next_of(ws, "error")
            assert rate["error"] == "rate", rate  # the flood was over the limit
            return wait_for(
                lambda: (r := robot(server))["speeds"]["linear"] == 0.0 and r, 10, "STOP"
            )
        finally:
            await ws.close()

    r = asyncio.run(scenario())
    assert r["last_stop"]["why"] == "stop", r  # STOP itself, not the deadman after it


def test_a_paused_driver_loses_control_to_a_token_holder(server):
    async def scenario() -> None:
        paused = await driver(server)
        other = await connect(server)
        try:
            await other.send(json.dumps({"type": "auth", "token": TOKEN}))
            await next_of(other, "hello")
            await other.send(json.dumps({"type": "take"}))
            assert (await next_of(other, "error"))["error"] == "held"  # not silent yet
            taken = None
            deadline = time.monotonic() + 20
            while taken is None and time.monotonic() < deadline:
                await asyncio.sleep(0.3)
                await other.send(json.dumps({"type": "take"}))
                # Up to this take's answer: a refusal, or the state that says we drive.
                while True:
                    msg = json.loads(await asyncio.wait_for(other.recv(), 10))
                    if msg["type"] == "state" and msg["driving"]:
                        taken = msg
                        break
                    if msg["type"] == "error":
                        assert msg["error"] == "held", msg
                        break
            assert taken is not None, "the silent driver kept control"
            assert (await next_of(paused, "error"))["error"] == "taken"
        finally:
            await paused.close()
            await other.close()

    asyncio.run(scenario())


def test_driving_is_refused_while_the_video_is_frozen(server):
    """The stitching worker is stopped (SIGSTOP, as a hung worker): no new frame."""
    pid = server.status()["stitch"]["worker_pid"]

    async def scenario() -> None:
        ws = await driver(server)
        try:
            os.kill(pid, signal.SIGSTOP)
            try:
                state = await next_of(ws, "state")
                while not state["refused"]:
                    state = await next_of(ws, "state")
                assert state["refused"]["error"] == "blind", state
                await ws.send(json.dumps({"type": "drive", "linear": 0.3, "angular": 0.0}))
                error = await next_of(ws, "error")
                assert error["error"] == "blind" and "frozen" in error["message"]
                assert robot(server)["speeds"]["linear"] == 0.0
                assert server.status()["output"]["age_s"] > 0.5
            finally:
                os.kill(pid, signal.SIGCONT)
            state = await next_of(ws, "state")
            while state["refused"]:
                state = await next_of(ws, "state")
        finally:
            await ws.close()

    asyncio.run(scenario())


# --------------------------------------------------------------------------- faults


def realigned(server, what: str) -> dict:
    """POST /api/realign with the token (202), and the job once it has ended."""
    r = server.client.post("/api/realign", headers=WITH_TOKEN)
    assert r.status_code == 202, r.text
    return wait_for(
        lambda: (
            (j := server.client.get(r.json()["url"]).json())["state"] in ("done", "failed") and j
        ),
        120,
        what,
        interval=0.25,
    )


def test_a_failed_save_fails_the_job_keeps_the_old_model_and_the_next_realign_works(server):
    """The save fails because model.json is a directory (the service runs as root here, so
    permissions cannot make the state directory unwritable)."""
    old = _everywhere(server, server.status()["model"]["id"], "an earlier test's model everywhere")
    blocker = server.state_dir / "model.json"
    saved_info = blocker.read_text() if blocker.is_file() else None
    if blocker.exists():
        blocker.unlink()
    blocker.mkdir()
    (blocker / "keep").write_text("a directory in the way")
    npz = (server.state_dir / "model.npz").read_bytes()
    try:
        job = realigned(server, "the realignment")
        assert job["state"] == "failed" and "saved" in job["error"], job
        _everywhere(server, old, "the worker, status and teleop back on the old model")
        assert (server.state_dir / "model.npz").read_bytes() == npz
    finally:
        shutil.rmtree(blocker)
        if saved_info is not None:
            blocker.write_text(saved_info)
    job = realigned(server, "the next realignment")
    assert job["state"] == "done", job
    _everywhere(server, job["id"], "the new model everywhere")


def _everywhere(server, model_id: str, what: str) -> str:
    """Wait until the worker, status and the control view all use ``model_id`` (the view
    follows the model by polling, so it may lag a realignment by a moment)."""
    wait_for(
        lambda: (
            (s := server.status())["stitch"]["model_id"] == model_id
            and s["model"]["id"] == model_id
            and s["control"]["view_model_id"] == model_id
        ),
        60,
        what,
    )
    return model_id


def test_a_snapshot_flood_does_not_starve_a_realignment(server):
    """Snapshots have a thread of their own: 8 clients asking for them without pause while a
    realignment runs (in the default executor) do not keep it from finishing."""
    done = threading.Event()
    served = []

    def hammer() -> None:
        with httpx.Client(base_url=server.url, timeout=60) as client:
            while not done.is_set():
                served.append(client.get("/api/snapshot.jpg").status_code)

    threads = [threading.Thread(target=hammer) for _ in range(8)]
    for t in threads:
        t.start()
    try:
        job = realigned(server, "the realignment beside the snapshots")
    finally:
        done.set()
        for t in threads:
            t.join()
    assert job["state"] == "done", job
    assert served and set(served) == {200}, set(served)


def test_rosbridge_down_is_shown_and_refuses_driving(tmp_path, carpark_videos, carpark_model_file):
    """Nothing listens where the rosbridge driver connects (rosbridge needs ROS, which is not
    installed here): the page's state and the status say so, and driving is refused."""
    (tmp_path / "state").mkdir()
    shutil.copyfile(carpark_model_file, tmp_path / "state" / "model.npz")
    s = file_server(
        tmp_path,
        carpark_videos,
        token=TOKEN,
        driver="rosbridge",
        rosbridge_url=f"ws://127.0.0.1:{free_port()}",
    ).start()
    try:
        s.wait_healthy()
        link = s.status()["robot"]["link"]
        assert link == {"connected": False, "error": link["error"]} and link["error"]

        async def scenario() -> None:
            ws = await driver(s)
            try:
                state = await next_of(ws, "state")
                assert state["robot_link"]["connected"] is False
                assert state["refused"]["error"] == "robot_offline"
                await ws.send(json.dumps({"type": "drive", "linear": 0.3, "angular": 0.0}))
                error = await next_of(ws, "error")
                assert error["error"] == "robot_offline" and "not connected" in error["message"]
            finally:
                await ws.close()

        asyncio.run(scenario())
        assert s.status()["robot"]["speeds"]["linear"] == 0.0
    finally:
        s.stop()
