"""The service end to end over HTTP (a real server process): alignment at start on the first
good pair, status / health / metrics / snapshot / docs / the page, realignment jobs (good,
busy, failed keeping the old model), malformed offers, and a camera that never opens."""

from __future__ import annotations

import http.server
import json
import os
import re
import shutil
import threading

import av
import cv2
import numpy as np
import pytest

import stitching
from server import cli
from stitching.images import fit_size

from .harness import ServerProcess, aligned, file_server, free_port, wait_for

# A real `telestitch serve` behind every test here.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(tmp_path_factory, carpark_videos):
    d = tmp_path_factory.mktemp("app")
    yield from aligned(file_server(d, carpark_videos))


def test_aligns_at_start_on_the_first_good_pair_and_saves_it(server):
    st = server.status()
    assert st["model"]["source"] == "aligned"
    assert st["model"]["stats"]["matches"] > 50
    assert (server.state_dir / "model.npz").is_file()
    wait_for(lambda: server.status()["output"]["mode"] == "stitched", 30, "stitched frames")


def test_status(server):
    st = server.status()
    for name in ("ff", "df"):
        cam = st["cameras"][name]
        assert cam["state"] == "live" and cam["error"] is None
        assert cam["fps"] > 0 and cam["size"] == [640, 480] and cam["kind"] == "file"
    s = st["stitch"]
    assert s["fps"] > 0 and s["frames"] > 0 and s["worker_alive"]
    assert 0 < s["ms_p50"] <= s["ms_p95"]
    # The pair is stitched when both cameras have a new frame: then the older one is less
    # than a frame period older than the newer one.
    skew = st["latency"]["pair_skew_ms_p50"]
    assert 0 <= skew <= st["latency"]["pair_skew_ms_p95"]
    assert skew < 1000.0 / min(st["cameras"][n]["fps"] for n in ("ff", "df"))
    assert st["viewers"] == 0 and st["uptime_s"] > 0
    canvas = tuple(st["model"]["canvas_size"])
    assert st["output"]["size"] == list(fit_size(canvas, (1280, 720)))  # the default limits


def test_health_metrics_snapshot_docs_and_page(server):
    c = server.client
    assert c.get("/api/health").json() == {"ok": True, "problems": []}
    text = c.get("/metrics").text
    assert 'telestitch_camera_up{camera="ff"} 1.0' in text
    assert "telestitch_stitch_seconds_count" in text and "telestitch_viewers 0.0" in text
    assert "telestitch_robot_link_up 1.0" in text and "telestitch_driving_refused " in text
    assert "telestitch_watchdog_stops_total" in text
    r = c.get("/api/snapshot.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    image = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert [image.shape[1], image.shape[0]] == server.status()["output"]["size"]
    assert image.std() > 20
    assert c.get("/docs").status_code == 200
    paths = c.get("/openapi.json").json()["paths"]
    for p in ("/api/status", "/api/realign", "/api/realign/{job_id}", "/api/webrtc/offer"):
        assert p in paths
    page = c.get("/")
    assert page.status_code == 200 and "<video" in page.text
    assert c.get("/js/stream.js").status_code == 200


def test_every_route_declares_who_may_call_it(server):
    """The token is each route's own dependency: every change needs the operator's token,
    every read of the API (and the offer, which only watches) the viewer's, but for the
    health probe and the clock. A route added without one fails here."""
    spec = server.client.get("/openapi.json").json()
    seen = set()
    for path, operations in spec["paths"].items():
        for method, op in operations.items():
            schemes = {name for need in op.get("security", []) for name in need}
            seen.add((method, path))
            if (method, path) in (("get", "/api/health"), ("get", "/api/clock")):
                assert not schemes, (method, path)
            elif method == "get" or path == "/api/webrtc/offer":
                assert schemes == {"viewer"}, (method, path, schemes)
            else:
                assert schemes == {"operator"}, (method, path, schemes)
    assert {("put", "/api/ground"), ("post", "/api/realign"), ("get", "/metrics")} <= seen


def test_health_command_finds_the_service_as_serve_does(server, tmp_path, monkeypatch, capsys):
    """`telestitch health` (Docker's HEALTHCHECK) on the running service: the port from the
    environment, then from a config file; a port with no service is unhealthy."""
    for name in [k for k in os.environ if k.startswith("TELESTITCH_")]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("TELESTITCH_PORT", str(server.port))
    assert cli.main(["health"]) == 0
    assert capsys.readouterr().out.strip() == f"ok: {server.url}/api/health"
    monkeypatch.delenv("TELESTITCH_PORT")
    config = tmp_path / "telestitch.toml"
    config.write_text(f"port = {server.port}\n")
    monkeypatch.setenv("TELESTITCH_CONFIG", str(config))
    assert cli.main(["health"]) == 0
    closed = free_port()
    assert cli.main(["health", "--port", str(closed)]) == 1
    assert f"cannot reach http://127.0.0.1:{closed}/api/health" in capsys.readouterr().out
    config.write_text("port = 'eighty'\n")
    assert cli.main(["health"]) == 2
    assert "port" in capsys.readouterr().err


def test_health_command_says_why_a_service_is_unhealthy(capsys):
    """The 503 of /api/health, from a local HTTP server answering as an unhealthy service
    would (a real one is hard to keep unhealthy: its worker is restarted at once)."""

    class Unhealthy(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the http.server API
            body = json.dumps({"ok": False, "problems": ["no frame for 7.0 s"]}).encode()
            self.send_response(503)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    httpd = http.server.HTTPServer(("127.0.0.1", 0), Unhealthy)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{httpd.server_port}"
        assert cli.main(["health", "--url", url]) == 1
    finally:
        httpd.shutdown()
    assert capsys.readouterr().out.strip() == f"unhealthy: {url}/api/health: no frame for 7.0 s"


def test_realign_runs_beside_the_stream(server):
    c = server.client
    before = server.status()
    r = c.post("/api/realign")
    assert r.status_code == 202
    job = r.json()
    assert job["url"] == f"/api/realign/{job['id']}" and job["state"] in ("queued", "running")
    busy = c.post("/api/realign")
    assert busy.status_code == 409 and busy.json()["detail"]["id"] == job["id"]
    modes = []

    def finished():
        modes.append(server.status()["output"]["mode"])
        state = c.get(job["url"]).json()
        return state if state["state"] in ("done", "failed") else None

    state = wait_for(finished, 120, "the realignment", interval=0.2)
    assert state["state"] == "done", state
    assert state["stats"]["matches"] > 50 and state["error"] is None
    assert set(modes) == {"stitched"}  # the stream ran on the old model meanwhile
    after = server.status()
    assert after["model"]["id"] == job["id"] != before["model"]["id"]
    # A good one is saved: the next start loads it.
    assert json.loads((server.state_dir / "model.json").read_text())["id"] == job["id"]
    assert not list((server.state_dir / "candidates").glob("*.npz"))
    wait_for(lambda: server.status()["stitch"]["model_id"] == job["id"], 30, "the new model")
    assert after["stitch"]["frames"] > before["stitch"]["frames"]
    assert c.get("/api/realign/nope").status_code == 404


def test_a_realignment_on_several_frame_pairs_taken_over_time(server):
    """POST /api/realign {"frames", "seconds"}: that many distinct pairs, spread over that
    time, aligned together (stitching.align's more_pairs); bad counts are refused (422)."""
    c = server.client
    for bad in ({"frames": 0}, {"frames": 1000}, {"seconds": -1}, {"frames": "many"}):
        assert c.post("/api/realign", json=bad).status_code == 422, bad
    wait_for(
        lambda: (
            (j := server.status()["alignment"]["job"]) is None or j["state"] in ("done", "failed")
        ),
        120,
        "no realignment running",
    )
    r = c.post("/api/realign", json={"frames": 3, "seconds": 0.6})
    assert r.status_code == 202, r.text
    job = r.json()

    def finished():
        state = c.get(job["url"]).json()
        return state if state["state"] in ("done", "failed") else None

    state = wait_for(finished, 120, "the realignment on three pairs", interval=0.2)
    assert state["state"] == "done", state
    assert state["frames"] == 3 and state["seconds"] >= 0.6  # collecting took the span
    phases = state["phases"]
    assert list(phases) == ["collected", "aligned", "in_use", "saved"]
    assert 0.6 <= phases["collected"] < phases["aligned"] <= phases["in_use"] <= phases["saved"]
    assert phases["aligned"] - phases["collected"] >= state["stats"]["seconds"]
    assert state["stats"]["pairs"] == 3
    # One thread: the alignment's CPU time is at most its wall time (and some of it).
    assert 0 < state["stats"]["cpu_seconds"] <= state["stats"]["seconds"] + 0.05
    # status tells the model's own estimate of its error, without the per-cell map
    held_out = server.status()["model"]["stats"]["holdout_px"]
    assert held_out["rms"] > 0 and held_out["p90"] > 0 and "map" not in held_out


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (b"not json", "JSON"),
        (b"[1, 2]", "JSON object"),
        (b'{"sdp": 5, "type": "offer"}', "sdp must be"),
        (b'{"sdp": "v=0", "type": "answer"}', "type must be 'offer'"),
        (b'{"sdp": "hello", "type": "offer"}', "v=0"),
        (b'{"sdp": "v=0\\r\\nm=audio 9 UDP/TLS/RTP/SAVPF 111\\r\\n", "type": "offer"}', "video"),
        (
            b'{"sdp": "v=0\\r\\nm=video 9 UDP/TLS/RTP/SAVPF 96\\r\\n", "type": "offer"}',
            "fingerprint",
        ),
        (
            b'{"sdp": "v=0\\r\\no=- 1 1 IN IP4 0.0.0.0\\r\\nm=video x UDP 96\\r\\n'
            b'a=fingerprint:sha-256 00\\r\\n", "type": "offer"}',
            "cannot answer this offer",
        ),
    ],
)
def test_a_malformed_offer_is_400_and_the_service_stays_up(server, body, reason):
    r = server.client.post(
        "/api/webrtc/offer", content=body, headers={"content-type": "application/json"}
    )
    assert r.status_code == 400, r.text
    assert reason in r.json()["detail"]
    assert server.client.get("/api/health").status_code == 200
    assert server.status()["viewers"] == 0


def test_a_failed_realignment_keeps_the_old_model(
    tmp_path, carpark_videos, unrelated_video, carpark_model_file
):
    state = tmp_path / "state"
    state.mkdir()
    shutil.copyfile(carpark_model_file, state / "model.npz")
    s = ServerProcess(
        state,
        tmp_path / "server.log",
        ff=f"file:{carpark_videos['ff']}",
        df=f"file:{unrelated_video}",
    ).start()
    try:
        s.wait_healthy()
        model = wait_for(lambda: s.status()["model"], 60, "the saved model")
        assert model["source"] == "saved"
        job = s.client.post("/api/realign").json()
        state_ = wait_for(
            lambda: (j := s.client.get(job["url"]).json())["state"] in ("done", "failed") and j,
            120,
            "the realignment",
            interval=0.2,
        )
        assert state_["state"] == "failed"
        # The AlignmentError's own text (numbers aside: the clips are compressed and noisy).
        assert _no_digits(state_["error"]) == _no_digits(
            _alignment_error(carpark_videos, unrelated_video)
        )
        st = s.status()
        assert st["model"]["id"] == model["id"] and st["stitch"]["model_id"] == model["id"]
        assert st["output"]["mode"] == "stitched"
    finally:
        s.stop()


def _no_digits(text: str) -> str:
    return re.sub(r"[0-9.]+", "#", text)


def _alignment_error(videos, unrelated) -> str:
    frames = []
    for path in (videos["ff"], unrelated):
        with av.open(str(path)) as c:
            frames.append(next(c.decode(video=0)).to_ndarray(format="bgr24"))
    with pytest.raises(stitching.AlignmentError) as info:
        stitching.align(*frames)
    return str(info.value)


def test_a_device_that_never_opens_is_a_camera_state(tmp_path, carpark_videos):
    s = ServerProcess(
        tmp_path / "state",
        tmp_path / "server.log",
        ff="v4l2:/dev/video93",
        df=f"file:{carpark_videos['df']}",
    ).start()
    try:
        s.wait_healthy()  # the service is up
        ff = wait_for(
            lambda: (c := s.status()["cameras"]["ff"])["state"] == "failed" and c, 30, "ff failed"
        )
        assert "/dev/video93" in ff["error"]
        st = wait_for(lambda: (x := s.status())["output"]["mode"] == "preview" and x, 30, "preview")
        assert st["cameras"]["df"]["state"] == "live"
        assert st["model"] is None
        r = s.client.post("/api/realign")
        assert r.status_code == 202
        job = wait_for(
            lambda: (j := s.client.get(r.json()["url"]).json())["state"] == "failed" and j,
            30,
            "the refused realignment",
        )
        assert "FF camera failed" in job["error"] and "/dev/video93" in job["error"]
    finally:
        s.stop()
