"""Real browser, teleoperation (issue 5's front end): headless Chromium drives the demo's sim
robot from the TVUI (`/`) and the GUI (`/gui`) over /ws/control, against one service per
module that has a token set (TELESTITCH_TOKEN), so the pages get it from ``#token=`` (a
fragment: never sent to the server, nor logged by a proxy).

Times: the browser's event times (performance.timeOrigin + event.timeStamp) and the server's
``robot.last_command.at`` / ``started_moving_at`` / ``stopped_at`` are epoch seconds on this
same machine. Only their order is checked (a slow machine must not fail a test); the
figures are printed. The run saves screenshots of both pages at tablet and phone sizes in
build/screenshots/.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest
from playwright.sync_api import expect

from .harness import ROOT, ServerProcess, chromium, file_server, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]

TOKEN = "teleop-test-token"
TABLET = {"width": 1280, "height": 800}
PHONE = {"width": 390, "height": 844}
SHOTS = ROOT / "build" / "screenshots"
PAGES = {"tvui": "/", "gui": "/gui"}

#: Records the time (epoch ms) of every pointer event the page sees, before any handler.
EVENT_CLOCK = """() => {
  window.__events = [];
  for (const type of ["pointerdown", "pointermove", "pointerup"]) {
    document.addEventListener(type, (e) => window.__events.push(
      {type, at: performance.timeOrigin + e.timeStamp, x: e.clientX, y: e.clientY}), true);
  }
}"""


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("teleop")
    srv = ServerProcess(d / "state", d / "server.log", token=TOKEN).start()
    try:
        srv.wait_healthy()
        wait_for(lambda: srv.status()["model"], 120, "the demo's initial alignment", 0.5)
        wait_for(lambda: srv.client.get("/api/ground").status_code == 200, 30, "the ground")
        SHOTS.mkdir(parents=True, exist_ok=True)
        yield srv
    finally:
        srv.stop()
        print(srv.log_tail(20))
        print(f"screenshots of the teleop pages: {SHOTS}")


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


class Opened:
    """A page of its own browser context (its own localStorage)."""

    def __init__(
        self, browser, server, page: str, token: bool = True, viewport=TABLET, query="", **kw
    ):
        self.context = browser.new_context(viewport=viewport, **kw)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        url = server.url + PAGES[page] + (f"?{query}" if query else "")
        self.page.goto(url + (f"#token={TOKEN}" if token else ""))
        wait_for(lambda: self.js("window.telestitch.stream.frames > 3"), 60, f"{page}: video")
        wait_for(lambda: self.js("window.telestitch.control.open"), 20, f"{page}: control")

    def js(self, expr: str, arg=None):
        return self.page.evaluate(expr, arg)

    def role(self) -> str:
        return self.js("window.telestitch.control.role")

    def wait_role(self, role: str, timeout: float = 10) -> None:
        wait_for(lambda: self.role() == role, timeout, f"the page's role to be {role!r}")

    def close(self) -> None:
        self.context.close()
        assert not self.errors, self.errors


@pytest.fixture
def opened(browser, server):
    pages: list[Opened] = []

    def open_(page: str, **kw) -> Opened:
        o = Opened(browser, server, page, **kw)
        pages.append(o)
        return o

    yield open_
    for o in pages:
        if o.context.pages:
            o.close()
    # The next test starts from a still robot with nobody holding control.
    wait_for(lambda: server.status()["control"]["holder"] is None, 5, "control to be free")


def robot(server) -> dict:
    return server.status()["robot"]


def wait_still(server) -> dict:
    def still():
        r = robot(server)
        return r if r["speeds"] == {"linear": 0.0, "angular": 0.0} and not r["goal"] else None

    return wait_for(still, 10, "the robot to stand still")


def moving(r: dict) -> bool:
    return r["speeds"]["linear"] != 0.0 or r["speeds"]["angular"] != 0.0


def snapshot(server) -> np.ndarray:
    data = server.client.get("/api/snapshot.jpg").content
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE).astype(np.float32)


def content_rect(o: Opened) -> dict:
    """The displayed picture in client pixels, computed here (not by the page's code)."""
    return o.js(
        """() => {
          const v = document.getElementById('video');
          const r = v.getBoundingClientRect();
          const s = Math.min(r.width / v.videoWidth, r.height / v.videoHeight);
          return {left: r.left + (r.width - v.videoWidth * s) / 2,
                  top: r.top + (r.height - v.videoHeight * s) / 2,
                  scale: s, vw: v.videoWidth, vh: v.videoHeight,
                  width: v.videoWidth * s, height: v.videoHeight * s};
        }"""
    )


def first_motion(server, since: float, timeout: float = 10.0) -> tuple[dict, float | None]:
    """Polls status until the robot moves: (status, earliest ``last_command.at`` seen with
    non-zero speeds)."""
    earliest = None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = robot(server)
        c = r["last_command"]
        if c and c["at"] > since and (c["linear"] or c["angular"]):
            earliest = c["at"] if earliest is None else min(earliest, c["at"])
        if (r["started_moving_at"] or 0) > since and earliest is not None:
            return r, earliest
        time.sleep(0.005)
    pytest.fail(f"the robot did not move (last status {r})")


# --------------------------------------------------------------------------- tests


@pytest.mark.parametrize("page", ["tvui", "gui"])
def test_drag_drives_at_once_and_the_view_turns(server, opened, page):
    o = opened(page)
    o.wait_role("driver")
    # The token was taken from the address bar into localStorage.
    assert "token" not in o.page.url
    assert o.js("localStorage.getItem('telestitch.token')") == TOKEN
    f0 = o.js("window.telestitch.stream.frames")
    time.sleep(1.0)
    assert o.js("window.telestitch.stream.frames") > f0 + 5, "the video does not play"

    wait_still(server)
    before = snapshot(server)
    o.js(EVENT_CLOCK)
    t_before = time.time()
    mouse = o.page.mouse
    if page == "tvui":
        c = content_rect(o)
        x, y = c["left"] + c["width"] / 2, c["top"] + c["height"] * 0.7
        mouse.move(x, y)
        mouse.down()
        mouse.move(x + 160, y - 10)  # one move: drag right = turn right (clockwise)
        kind = "pointermove"
    else:
        box = o.page.locator("#joystick").bounding_box()
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        mouse.move(cx + 70, cy)
        mouse.down()  # off-centre: drives from the touch on
        kind = "pointerdown"
    r, earliest = first_motion(server, t_before)
    events = [e for e in o.js("window.__events") if e["type"] == kind]
    assert events, f"no {kind} seen by the page"
    t_event = events[-1]["at"] / 1000.0
    first_ms = (r["started_moving_at"] - t_event) * 1000
    seen_ms = (earliest - t_event) * 1000
    print(f"{page}: event -> first command {first_ms:.1f} ms (first seen in status {seen_ms:.1f})")
    assert r["speeds"]["angular"] < 0, r  # turning right
    assert first_ms >= 0 and seen_ms >= 0, (first_ms, seen_ms)  # after the event, not before

    # Held still: the page keeps sending (a drive lasts deadman_s unless renewed), so it
    # still turns long after the first drive would have expired.
    time.sleep(1.2)
    wait_for(lambda: robot(server)["speeds"]["angular"] < -0.2, 10, "the held drag to turn")
    t_up = time.time()
    mouse.up()
    r = wait_for(lambda: not moving(s := robot(server)) and s, 10, "the robot to stop")
    assert r["stopped_at"] > t_up and r["last_stop"]["why"] == "stop", r
    time.sleep(0.4)  # the demo renders the new pose
    after = snapshot(server)
    still = np.abs(snapshot(server) - after).mean()
    change = np.abs(after - before).mean()
    print(f"{page}: view change {change:.1f} grey levels (still: {still:.1f})")
    assert change > 8 and change > 4 * still, (change, still)


def test_tap_to_go_reaches_the_floor_point(server, opened):
    o = opened("tvui")
    o.wait_role("driver")
    ground = server.client.get("/api/ground").json()
    H = np.array(ground["homography"])
    gw, gh = ground["video_size"]
    state = o.js("window.telestitch.control.state")
    ff_bottom = max(p[1] for p in state["video"]["ff_outline"])
    # A floor point half a metre ahead and a little to the left, in the DF part.
    target = np.array([0.55, 0.15])
    p = np.linalg.solve(H, [*target, 1.0])
    u, v = p[0] / p[2], p[1] / p[2]
    assert ff_bottom + 10 < v < gh and 0 < u < gw, (u, v, ff_bottom)
    c = content_rect(o)
    x = c["left"] + u * c["vw"] / gw * c["scale"]
    y = c["top"] + v * c["vh"] / gh * c["scale"]

    r0 = wait_still(server)
    x0, y0, h0 = (r0["pose"][k] for k in ("x", "y", "heading"))
    cs, sn = math.cos(h0), math.sin(h0)
    expected = np.array(
        [x0 + cs * target[0] - sn * target[1], y0 + sn * target[0] + cs * target[1]]
    )
    o.page.mouse.click(x, y)
    goal = wait_for(lambda: robot(server)["goal"], 10, "the tap-to-go goal")
    assert goal["kind"] == "goto", goal
    # The page drew the planned path on its canvas while the goal is on.
    wait_for(lambda: o.js("(window.telestitch.control.state.path || []).length >= 2"), 10, "path")
    painted = o.js(
        """() => {
          const c = document.getElementById('marks');
          const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
          let n = 0;
          for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++;
          return n;
        }"""
    )
    assert painted > 200, f"nothing drawn on the overlay canvas ({painted} px)"
    o.page.screenshot(path=str(SHOTS / "tvui_tablet_tap_to_go.png"))
    r = wait_for(
        lambda: (s := robot(server))["goal_result"] is not None and not s["goal"] and s,
        20,
        "the robot to end the tap-to-go goal",
    )
    # Reached, not stopped on the way (that says why: "stopped: silence", "stopped: blind"...).
    assert r["goal_result"] == "reached", (r["goal_result"], r["last_stop"], server.log_tail(20))
    pose = np.array([r["pose"]["x"], r["pose"]["y"]])
    miss = float(np.linalg.norm(pose - expected))
    travelled = float(np.linalg.norm(pose - [x0, y0]))
    print(f"tap-to-go: {travelled:.2f} m travelled, {miss * 100:.1f} cm from the tapped point")
    assert travelled > 0.4
    assert miss < 0.10, (pose, expected)


@pytest.mark.parametrize("page", ["tvui", "gui"])
def test_stop_halts_at_once(server, opened, page):
    o = opened(page)
    o.wait_role("driver")
    wait_still(server)
    kb = o.page.keyboard
    kb.down("ArrowUp")
    wait_for(lambda: robot(server)["speeds"]["linear"] > 0.1, 10, "driving forward by key")
    o.page.dispatch_event("#stop", "pointerdown")  # a finger on STOP
    r = wait_for(lambda: not moving(s := robot(server)) and s, 10, "STOP")
    assert r["last_stop"]["why"] == "stop", r  # STOP itself, not a deadman after it
    time.sleep(0.4)  # the key is still held: STOP wins until it is let go
    assert not moving(robot(server))
    kb.up("ArrowUp")
    # Space stops too.
    kb.down("ArrowLeft")
    wait_for(lambda: robot(server)["speeds"]["angular"] > 0.1, 10, "turning left by key")
    kb.press("Space")
    r = wait_for(lambda: not moving(s := robot(server)) and s, 10, "Space to stop")
    assert r["last_stop"]["why"] == "stop", r
    kb.up("ArrowLeft")


def test_closing_the_page_stops_the_robot(server, opened):
    o = opened("tvui")
    o.wait_role("driver")
    wait_still(server)
    o.page.keyboard.down("KeyW")
    wait_for(lambda: moving(robot(server)), 10, "driving forward by key")
    t = time.time()
    o.context.close()
    r = wait_for(lambda: not moving(s := robot(server)) and s, 10, "the robot to stop")
    ms = (r["stopped_at"] - t) * 1000
    print(f"page closed -> robot stopped in {ms:.0f} ms ({r['last_stop']['why']})")
    # Stopped by the page leaving (its STOP, or its socket closing), not by a deadman later.
    assert r["stopped_at"] > t and r["last_stop"]["why"] in ("stop", "left"), r


def test_second_page_is_view_only_until_the_first_releases(server, opened):
    a = opened("tvui")
    a.wait_role("driver")
    b = opened("gui")
    b.wait_role("viewer")
    role = b.page.locator("#role")
    assert role.is_visible() and "View only" in role.inner_text()
    assert b.page.locator("#take").is_hidden()
    wait_still(server)
    t = time.time()
    box = b.page.locator("#joystick").bounding_box()
    b.page.mouse.move(box["x"] + box["width"] / 2, box["y"] + 20)
    b.page.mouse.down()
    time.sleep(0.5)
    r = robot(server)
    assert not moving(r) and (r["last_command"] is None or r["last_command"]["at"] < t), r
    expect(b.page.locator("#toasts")).to_contain_text("View only", timeout=10_000)
    b.page.mouse.up()

    a.page.click("#release")
    a.wait_role("free")
    b.page.locator("#take").wait_for(state="visible", timeout=3000)
    b.page.click("#take")
    b.wait_role("driver")
    assert "Driving" in role.inner_text()
    a.wait_role("viewer")
    b.page.mouse.move(box["x"] + box["width"] / 2, box["y"] + 20)
    b.page.mouse.down()
    wait_for(lambda: robot(server)["speeds"]["linear"] > 0, 10, "the second page to drive")
    b.page.mouse.up()


def test_no_token_refuses_driving_with_a_visible_reason(server, opened):
    o = opened("tvui", token=False)
    o.wait_role("token")
    form = o.page.locator("#token-form")
    form.wait_for(state="visible", timeout=3000)
    text = form.inner_text()
    assert "Driving refused" in text and "token" in text, text
    assert "Token needed" in o.page.locator("#role").inner_text()
    o.page.screenshot(path=str(SHOTS / "tvui_tablet_token_needed.png"))
    # Touching the video does not move the robot, and the page says why.
    wait_still(server)
    t = time.time()
    o.page.locator("#token-form [data-dismiss]").click()
    c = content_rect(o)
    x, y = c["left"] + c["width"] / 2, c["top"] + c["height"] * 0.7
    o.page.mouse.move(x, y)
    o.page.mouse.down()
    o.page.mouse.move(x, y - 120, steps=3)
    time.sleep(0.4)
    r = robot(server)
    assert not moving(r) and (r["last_command"] is None or r["last_command"]["at"] < t), r
    # The refusal is shown as it happens: waited for, not read at once (it was empty on a
    # fresh install when read straight after the drag).
    expect(o.page.locator("#toasts")).to_contain_text("token", timeout=10_000)
    o.page.mouse.up()
    # A wrong token is refused too; the right one drives.
    o.js("window.telestitch.control.setToken('wrong')")
    wait_for(lambda: o.js("window.telestitch.control.tokenReason") == "wrong token", 5, "refusal")
    form.wait_for(state="visible", timeout=3000)
    form.locator("input").fill(TOKEN)
    form.locator("button[type=submit]").click()
    o.wait_role("driver")
    assert o.js("localStorage.getItem('telestitch.token')") == TOKEN


def _no_overlap(o: Opened, a: str, b: str) -> None:
    ra = o.page.locator(a).bounding_box()
    rb = o.page.locator(b).bounding_box()
    apart = (
        ra["x"] + ra["width"] <= rb["x"]
        or rb["x"] + rb["width"] <= ra["x"]
        or ra["y"] + ra["height"] <= rb["y"]
        or rb["y"] + rb["height"] <= ra["y"]
    )
    assert apart, f"{a} {ra} overlaps {b} {rb}"


def _inside(o: Opened, sel: str, viewport: dict) -> dict:
    r = o.page.locator(sel).bounding_box()
    assert r is not None, f"{sel} is not shown"
    assert r["x"] >= 0 and r["y"] >= 0, (sel, r)
    assert r["x"] + r["width"] <= viewport["width"], (sel, r)
    assert r["y"] + r["height"] <= viewport["height"], (sel, r)
    return r


@pytest.mark.parametrize("size", ["tablet", "phone"])
@pytest.mark.parametrize("page", ["tvui", "gui"])
def test_screenshots_and_layout(server, opened, page, size):
    """Screenshots in build/screenshots/, and what a user would see wrong checked here: the
    video filling its area, STOP on screen and big, controls not overlapping."""
    viewport = TABLET if size == "tablet" else PHONE
    extra = (
        {"has_touch": True, "is_mobile": True, "device_scale_factor": 2} if size == "phone" else {}
    )
    o = opened(page, viewport=viewport, **extra)
    o.wait_role("driver")
    time.sleep(1.0)  # fps and camera pills filled in
    SHOTS.mkdir(parents=True, exist_ok=True)
    path = SHOTS / f"{page}_{size}.png"
    o.page.screenshot(path=str(path))
    print(f"screenshot: {path}")

    stop = _inside(o, "#stop", viewport)
    assert min(stop["width"], stop["height"]) >= 88, stop
    if size == "phone":  # reachable by a thumb: the lower half of the screen
        assert stop["y"] > viewport["height"] / 2, stop
    c = content_rect(o)
    stage = o.page.locator("#stage").bounding_box()
    # object-fit: contain fills the stage in one direction.
    assert abs(c["width"] - stage["width"]) < 2 or abs(c["height"] - stage["height"]) < 2, (
        c,
        stage,
    )
    assert _inside(o, "#role", viewport)
    for pill in ("#conn", "#ctl", "#fps", "#cameras"):
        _inside(o, pill, viewport)
        _no_overlap(o, "#role", pill)
        _no_overlap(o, "#release", pill)
        _no_overlap(o, "#stop", pill)
    if page == "gui":
        _inside(o, "#joystick", viewport)
        _inside(o, "#speed", viewport)
        _no_overlap(o, "#joystick", "#stop")
        _no_overlap(o, "#speed", "#stop")
        _no_overlap(o, "#joystick", "#stage")  # the controls do not cover the video
    fonts = o.js(
        "[...document.querySelectorAll('.pill, .role, .btn, .stop')]"
        ".filter((e) => e.offsetParent).map((e) => parseFloat(getComputedStyle(e).fontSize))"
    )
    assert min(fonts) >= 12, fonts

    if page == "tvui" and size == "phone":
        # A finger (touch events, not the mouse) drags on the video and drives.
        wait_still(server)
        t = time.time()
        cdp = o.context.new_cdp_session(o.page)
        x, y = c["left"] + c["width"] / 2, c["top"] + c["height"] * 0.75

        def touch(kind: str, yy: float) -> None:
            points = [] if kind == "touchEnd" else [{"x": x, "y": yy, "id": 1}]
            cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": points})

        touch("touchStart", y)
        for k in range(1, 6):
            touch("touchMove", y - 20 * k)
        r = wait_for(lambda: (s := robot(server))["speeds"]["linear"] > 0 and s, 10, "touch drive")
        assert r["last_command"]["at"] > t
        o.page.screenshot(path=str(SHOTS / "tvui_phone_touch_drag.png"))
        touch("touchEnd", y)
        wait_for(lambda: not moving(robot(server)), 10, "the robot to stop on lifting the finger")


def test_control_reconnects_and_takes_control_again(server, opened):
    o = opened("gui")
    o.wait_role("driver")
    first = o.js("window.telestitch.control.you")
    o.js("window.telestitch.control.ws.close()")  # the socket drops
    wait_for(lambda: o.js("window.telestitch.control.you") not in (None, first), 5, "a new socket")
    o.wait_role("driver", timeout=5)
    assert server.status()["control"]["holder"] == o.js("window.telestitch.control.you")


FAKE_GAMEPAD = """() => {
  const buttons = Array.from({length: 17}, () => ({pressed: false, touched: false, value: 0}));
  window.__pad = {id: "test pad", index: 0, connected: true, mapping: "standard",
                  axes: [0, 0, 0, 0], buttons, timestamp: performance.now()};
  navigator.getGamepads = () => [window.__pad, null, null, null];
  window.dispatchEvent(new Event("gamepadconnected"));
}"""


def test_gamepad_left_stick_drives_and_button_a_stops(server, opened):
    o = opened("tvui")
    o.wait_role("driver")
    wait_still(server)
    o.js(FAKE_GAMEPAD)
    o.js("() => { window.__pad.axes[1] = -0.9; window.__pad.axes[0] = 0.3; }")  # up, a bit right
    r = wait_for(lambda: (s := robot(server))["speeds"]["linear"] > 0.05 and s, 10, "pad drive")
    assert r["speeds"]["angular"] <= 0, r  # right = clockwise
    o.js("() => { window.__pad.buttons[0].pressed = true; window.__pad.buttons[0].value = 1; }")
    r = wait_for(lambda: not moving(s := robot(server)) and s, 10, "button A to stop the robot")
    assert r["last_stop"]["why"] == "stop", r
    o.js("() => { window.__pad.buttons[0].pressed = false; window.__pad.buttons[0].value = 0; }")
    time.sleep(0.4)  # the stick is still pushed: it stays stopped until centred
    assert not moving(robot(server))
    o.js("() => { window.__pad.axes[0] = 0; window.__pad.axes[1] = 0; }")
    time.sleep(0.2)
    o.js("() => { window.__pad.axes[1] = -0.9; }")
    wait_for(lambda: robot(server)["speeds"]["linear"] > 0.05, 3, "the pad to drive again")
    o.js("() => { window.__pad.axes[1] = 0; }")
    wait_for(lambda: not moving(robot(server)), 10, "the centred stick to stop the robot")


def test_view_mode_does_not_take_control_until_asked(server, opened):
    o = opened("tvui", query="view=1")
    time.sleep(0.5)
    assert o.role() == "free" and server.status()["control"]["holder"] is None
    assert "view=1" in o.page.url and "token" not in o.page.url
    o.page.locator("#take").click()
    o.wait_role("driver")


def test_a_robot_that_needs_its_token_to_watch_plays_with_it_only(
    browser, tmp_path, carpark_videos
):
    """With TELESTITCH_VIEW_REQUIRES_TOKEN the page sends the token with its WebRTC offer:
    with ``?token=`` the video plays; without, the offer is refused and the page asks."""
    srv = file_server(tmp_path, carpark_videos, token=TOKEN, view_requires_token="true")
    srv.start()
    try:
        srv.wait_healthy()
        o = Opened(browser, srv, "tvui")  # waits for frames and the control socket
        assert o.role() in ("driver", "free")
        o.close()
        context = browser.new_context(viewport=TABLET)
        try:
            page = context.new_page()
            page.goto(srv.url + "/")
            wait_for(
                lambda: page.evaluate("window.telestitch.control.role") == "token",
                20,
                "the page to ask for the token",
            )
            time.sleep(1.0)
            assert page.evaluate("window.telestitch.stream.frames") == 0
            assert page.locator("#token-form").is_visible()
        finally:
            context.close()
    finally:
        srv.stop()
