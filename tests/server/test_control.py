"""The control hub without a server: one driver at a time, the token, limits, acceleration,
the deadman, STOP, tap-to-go with a ground plane, and hostile input (hypothesis) that must
never crash the hub nor move the robot."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from server.control.drivers import SimDriver, integrate
from server.control.ground import GroundPlane
from server.control.hub import ControlHub
from server.control.view import VideoView
from server.settings import load_settings


def make_hub(**overrides) -> ControlHub:
    return ControlHub(load_settings(**overrides), SimDriver())


def drain(client) -> list[dict]:
    out = []
    while not client.queue.empty():
        out.append(client.queue.get_nowait())
    return out


def errors(client) -> list[dict]:
    return [m for m in drain(client) if m["type"] == "error"]


def send(hub, client, **message) -> None:
    hub.handle(client, json.dumps(message))


#: Video 600x700: the FF image above y = 300, the floor below; pixel (u, v) shows the floor
#: point x = (700 - v) / 100 m ahead, y = (300 - u) / 100 m to the left (so v = 700 is under
#: the robot and the horizon is far above the video).
GROUND = GroundPlane.fit(
    np.array([[300, 600], [100, 600], [300, 400], [500, 400]], float),
    np.array([[1.0, 0.0], [1.0, 2.0], [3.0, 0.0], [3.0, -2.0]]),
    (600, 700),
    "test",
)
FF = np.array([[0, 0], [599, 0], [599, 300], [0, 300]], float)


def with_view(hub: ControlHub, ground=GROUND) -> ControlHub:
    hub.view = VideoView((600, 700), FF, ground)
    return hub


def test_integrate_is_exact_on_a_circle():
    # A quarter turn at 1 rad/s and 1 m/s: a quarter circle of radius 1 m.
    x, y, h = integrate((0.0, 0.0, 0.0), 1.0, 1.0, math.pi / 2)
    assert (x, y, h) == pytest.approx((1.0, 1.0, math.pi / 2))
    assert integrate((1.0, 2.0, math.pi), 0.5, 0.0, 2.0) == pytest.approx((0.0, 2.0, math.pi))


def test_one_driver_at_a_time_and_release():
    hub = make_hub()
    a, b = hub.connect(None), hub.connect(None)
    send(hub, a, type="take")
    send(hub, b, type="take")
    assert hub.holder == a.id
    assert [e["error"] for e in errors(b)] == ["held"]
    send(hub, b, type="drive", linear=0.3, angular=0.0)
    assert [e["error"] for e in errors(b)] == ["not_driver"]
    assert hub.driver.speeds == (0.0, 0.0)
    send(hub, a, type="release")
    assert hub.holder is None
    send(hub, b, type="take")
    assert hub.holder == b.id and not errors(b)


def test_driving_needs_the_token_when_one_is_set():
    hub = make_hub(token="s3cret")
    anon, wrong, right = hub.connect(None), hub.connect("nope"), hub.connect("s3cret")
    send(hub, anon, type="take")
    (e,) = errors(anon)
    assert e["error"] == "unauthorized" and "token" in e["message"]
    send(hub, wrong, type="take", token="guess")
    assert errors(wrong)[0]["message"] == "wrong token"
    send(hub, anon, type="stop")
    assert errors(anon)[0]["error"] == "unauthorized"
    assert hub.holder is None
    send(hub, right, type="take")
    assert hub.holder == right.id
    send(hub, anon, type="take", token="s3cret")  # the token may come in the message
    assert errors(anon)[0]["error"] == "held"


def test_drive_is_limited_in_speed_and_acceleration_and_reaches_the_driver_at_once():
    hub = make_hub(max_linear=0.5, max_angular=1.0, max_linear_accel=1.0)
    c = hub.connect(None)
    send(hub, c, type="take")
    hub._tick = time.monotonic() - 0.05
    send(hub, c, type="drive", linear=3.0, angular=-9.0)
    assert hub._drive == (0.5, -1.0)
    first = hub.driver.speeds
    # Applied at once, not at the next tick, and within one step of the acceleration limit.
    assert 0 < first[0] <= 1.0 * 0.1 + 1e-9 and first[1] < 0
    for _ in range(40):
        time.sleep(0.02)
        send(hub, c, type="drive", linear=3.0, angular=-9.0)
    assert hub.driver.speeds == pytest.approx((0.5, -1.0))


def test_a_drive_expires_after_the_deadman_unless_another_drive_renews_it():
    """Heartbeats keep control, not motion: one drive and then only heartbeats stops the
    robot after ``deadman_s`` (this test asserted the opposite before issue 15). The steps
    are given their times, so a slow machine does not change the outcome."""
    hub = make_hub(deadman_s=0.3)
    c = hub.connect(None)
    send(hub, c, type="take")
    send(hub, c, type="drive", linear=0.2, angular=0.0)
    first = hub._drive_at
    hub._step(first + 0.2)
    assert hub.driver.speeds != (0.0, 0.0)
    send(hub, c, type="heartbeat")
    hub._step(first + 0.31)
    assert hub.driver.speeds == (0.0, 0.0) and hub.holder == c.id
    hub._tick = time.monotonic() - 0.05  # the step above was given a time ahead of now
    send(hub, c, type="drive", linear=0.2, angular=0.0)  # a new drive moves it again
    assert hub.driver.speeds != (0.0, 0.0) and hub._drive_at > first
    hub._step(hub._drive_at + 0.2)
    assert hub.driver.speeds != (0.0, 0.0)


def heading_for_a_goal():
    """A hub (deadman 0.3 s) whose one client drives towards a tap-to-go goal, its last
    message a heartbeat: (hub, client)."""
    hub = with_view(make_hub(deadman_s=0.3))
    c = hub.connect(None)
    send(hub, c, type="take")
    send(hub, c, type="goto", u=300, v=500)
    send(hub, c, type="heartbeat")
    return hub, c


def test_silence_and_a_closed_socket_stop_the_robot():
    """A tap-to-go goal lives on heartbeats; no word at all for ``deadman_s`` ends it."""
    hub, c = heading_for_a_goal()
    heard = hub._last_heard
    hub._step(heard + 0.2)
    assert hub.goal is not None and hub.driver.speeds != (0.0, 0.0)
    hub._step(heard + 0.31)
    assert hub.goal is None and hub.driver.speeds == (0.0, 0.0)
    assert hub.goal_result == "stopped: silence"  # not reached, and why
    hub._tick = time.monotonic() - 0.05  # the step above was given a time ahead of now
    send(hub, c, type="drive", linear=0.2, angular=0.0)
    assert hub.driver.speeds != (0.0, 0.0)
    hub.disconnect(c)
    assert hub.driver.speeds == (0.0, 0.0) and hub.holder is None


def test_a_stall_of_the_loop_is_not_the_drivers_silence():
    """A stall of the server's event loop leaves the driver's heartbeats unread in the socket:
    the step after it must not end the goal for silence. A driver silent for real still loses
    the goal within 2 x ``deadman_s`` however the loop stalls, and small lateness of the loop
    earns no credit."""
    hub, c = heading_for_a_goal()
    heard = hub._last_heard
    hub._loop_ran(heard + 0.02)
    hub._loop_ran(heard + 0.28)  # the loop stalled for a quarter second
    hub._step(heard + 0.35)
    assert hub.goal is not None, hub.goal_result  # the heartbeats are still unread
    hub._loop_ran(heard + 0.55)
    hub._loop_ran(heard + 0.90)  # stalls beyond the cap earn nothing more
    hub._step(heard + 0.59)
    assert hub.goal is not None
    hub._step(heard + 0.61)
    assert hub.goal is None and hub.goal_result == "stopped: silence"

    hub._tick = time.monotonic() - 0.05
    send(hub, c, type="goto", u=300, v=500)
    heard = hub._last_heard
    for k in range(1, 20):  # a loop 40 ms late on every run has not stalled
        hub._loop_ran(heard + k * 0.06)
    hub._step(heard + 0.31)
    assert hub.goal is None and hub.goal_result == "stopped: silence"


def test_stop_and_release_are_never_rate_limited():
    hub = make_hub()
    c = hub.connect(None)
    send(hub, c, type="take")
    for _ in range(200):  # far over the rate: most of these are refused
        send(hub, c, type="drive", linear=0.4, angular=0.0)
    assert any(e["error"] == "rate" for e in errors(c))
    c.allowance, c.rate_checked = -100.0, time.monotonic()  # over it however slow this runs
    send(hub, c, type="stop")
    assert hub.driver.speeds == (0.0, 0.0)
    send(hub, c, type="release")
    assert hub.holder is None


def test_a_token_holder_takes_control_from_a_silent_driver():
    hub = make_hub(token="s3cret")
    a, b = hub.connect("s3cret"), hub.connect("s3cret")
    send(hub, a, type="take")
    send(hub, a, type="heartbeat")
    send(hub, b, type="take")
    assert hub.holder == a.id and [e["error"] for e in errors(b)] == ["held"]
    hub._last_heard -= 1.01  # a has been silent for over a second
    send(hub, b, type="take")
    assert hub.holder == b.id
    (taken,) = errors(a)
    assert taken["error"] == "taken" and "silent" in taken["message"]


def test_driving_is_refused_while_the_video_is_stale_or_the_robot_offline():
    from server.control.rosbridge import RosbridgeDriver

    hub = make_hub()
    age = [0.1]
    hub.frame_age = lambda: age[0]
    c = hub.connect(None)
    send(hub, c, type="take")
    send(hub, c, type="drive", linear=0.3, angular=0.0)
    assert hub.driver.speeds != (0.0, 0.0)
    age[0] = 0.6  # the video froze while driving: the next step stops the robot
    hub._step(time.monotonic())
    assert hub.driver.speeds == (0.0, 0.0)
    send(hub, c, type="drive", linear=0.3, angular=0.0)
    (e,) = errors(c)
    assert e["error"] == "blind" and "frozen" in e["message"]
    assert hub.state_for(c)["refused"]["error"] == "blind"
    age[0] = None
    send(hub, c, type="drive", linear=0.3, angular=0.0)
    assert errors(c)[0]["error"] == "blind" and hub.driver.speeds == (0.0, 0.0)

    # A rosbridge driver that is not connected (this one never started).
    offline = ControlHub(load_settings(driver="rosbridge"), RosbridgeDriver("ws://127.0.0.1:9"))
    c = offline.connect(None)
    send(offline, c, type="take")
    send(offline, c, type="drive", linear=0.3, angular=0.0)
    (e,) = errors(c)
    assert e["error"] == "robot_offline" and offline.driver.speeds == (0.0, 0.0)
    state = offline.state_for(c)
    assert state["robot_link"]["connected"] is False and state["refused"]


def test_the_watchdog_stops_the_robot_while_the_event_loop_is_blocked():
    """A real hub on a real event loop, which a coroutine then blocks (a hung handler would)
    until the robot stops: the watchdog thread zeroes it, after the deadman, while the loop
    is still blocked (nothing on the loop could have done it)."""
    import asyncio
    import threading

    hub = make_hub(deadman_s=0.3)
    zeroed: list[float] = []

    def watch(stop: threading.Event) -> None:
        while not stop.wait(0.005):
            if hub.driver.speeds == (0.0, 0.0) and not zeroed and hub.holder:
                zeroed.append(time.monotonic())

    async def scenario() -> tuple[float, float]:
        await hub.start()
        try:
            c = hub.connect(None)
            send(hub, c, type="take")
            send(hub, c, type="drive", linear=0.3, angular=0.0)
            assert hub.driver.speeds != (0.0, 0.0)
            stop = threading.Event()
            observer = threading.Thread(target=watch, args=(stop,))
            observer.start()
            blocked = time.monotonic()
            last_run = hub._beat  # the control loop's last run before the block
            while not zeroed and time.monotonic() - blocked < 30:
                time.sleep(0.01)  # the event loop is blocked
            unblocked = time.monotonic()
            stop.set()
            observer.join()
            return last_run, unblocked
        finally:
            await hub.stop()

    last_run, unblocked = asyncio.run(scenario())
    assert zeroed, "the robot was not stopped while the loop was blocked"
    assert last_run + hub.settings.deadman_s <= zeroed[0] < unblocked
    assert hub.watchdog_stops == 1


def _holding_a_goal():
    """A hub whose one client holds the controls and has tapped a goal at (300, 500)."""
    hub = with_view(make_hub())
    c = hub.connect(None)
    send(hub, c, type="take")
    send(hub, c, type="goto", u=300, v=500)
    assert hub.goal is not None
    return hub, c


def test_stop_halts_at_once_and_cancels_the_goal():
    hub, c = _holding_a_goal()
    for _ in range(10):
        time.sleep(0.02)
        hub._step(time.monotonic())
    assert hub.driver.speeds != (0.0, 0.0)
    send(hub, c, type="stop")
    assert hub.driver.speeds == (0.0, 0.0) and hub.goal is None


def run_to_goal(hub, client, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while hub.goal is not None and time.monotonic() < deadline:
        time.sleep(0.02)
        send(hub, client, type="heartbeat")
        hub._step(time.monotonic())


@pytest.mark.slow
@pytest.mark.parametrize("tap", [(300, 500), (150, 550), (520, 620)])
def test_tap_to_go_reaches_the_floor_point(tap):
    hub = with_view(make_hub(max_linear=1.0, max_angular=2.0))
    c = hub.connect(None)
    send(hub, c, type="take")
    hub.driver._pose = (1.0, -0.5, 0.4)  # start away from the origin, turned
    send(hub, c, type="goto", u=tap[0], v=tap[1])
    x, y = GROUND.floor_points(np.array([tap], float))[0]
    c0, s0 = math.cos(0.4), math.sin(0.4)
    want = (1.0 + c0 * x - s0 * y, -0.5 + s0 * x + c0 * y)
    path = hub.state_for(c)["path"]
    assert len(path) >= 2 and path[-1] == pytest.approx(list(tap), abs=1.0)
    run_to_goal(hub, c, 12)
    px, py, _ = hub.driver.pose()
    assert hub.goal_result == "reached"
    assert math.hypot(px - want[0], py - want[1]) < 0.05


def test_tap_in_the_ff_part_turns_to_face_it():
    hub = with_view(make_hub())
    c = hub.connect(None)
    send(hub, c, type="take")
    send(hub, c, type="goto", u=100, v=150)  # left of centre in the FF image
    assert hub.goal.kind == "face"
    want = math.atan2(*GROUND.floor_points(np.array([[100, 302.0]]))[0][::-1])
    assert want > 0.3
    run_to_goal(hub, c, 6)
    x, y, h = hub.driver.pose()
    assert abs(h - want) < 0.03 and math.hypot(x, y) < 1e-6


def test_taps_above_the_horizon_too_far_or_without_ground_are_refused():
    # This ground plane has its horizon at v = 350 (inside the DF part of the video).
    near = GroundPlane.fit(
        np.array([[300, 700], [100, 700], [300, 400], [500, 400]], float),
        np.array([[0.5, 0.0], [0.5, 0.2], [3.0, 0.0], [3.0, -2.5]]),
        (600, 700),
        "test",
    )
    horizon_v = -near.homography[2, 2] / near.homography[2, 1]
    assert 300 < horizon_v < 400
    hub = with_view(make_hub(max_goal_m=5.0), near)
    c = hub.connect(None)
    send(hub, c, type="take")
    for v, code in ((horizon_v - 5, "above_horizon"), (horizon_v + 1, "too_far")):
        send(hub, c, type="goto", u=300, v=v)
        (e,) = errors(c)
        assert e["error"] == code and hub.goal is None
    with_view(hub, None)
    send(hub, c, type="goto", u=300, v=600)
    assert errors(c)[0]["error"] == "no_ground"
    assert hub.driver.pose() == (0.0, 0.0, 0.0)


def test_state_says_who_drives():
    hub = make_hub()
    a, b = hub.connect(None), hub.connect(None)
    hello = drain(a)[0]
    assert hello["type"] == "hello" and hello["limits"]["max_linear"] == 0.5
    send(hub, a, type="take")
    hub._broadcast()
    sa, sb = drain(a)[-1], drain(b)[-1]
    assert sa["driving"] and sa["holder"] == a.id and sa["viewers"] == 2
    assert not sb["driving"] and sb["holder"] == a.id


# -- hostile input
NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.booleans(),
    st.none(),
    st.text(max_size=5),
)
JSON = st.recursive(
    st.none() | st.booleans() | NUMBERS | st.text(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
TYPES = st.sampled_from(["drive", "goto", "stop", "take", "release", "heartbeat", "DRIVE", "", 3])


@st.composite
def hostile(draw):
    """Wrong types, missing and extra fields, non-finite and huge numbers, non-objects,
    broken JSON, binary, oversized messages."""
    kind = draw(st.integers(0, 5))
    if kind == 0:
        return draw(st.binary(max_size=64))
    if kind == 1:
        return draw(st.text(max_size=64))
    if kind == 2:
        return json.dumps(draw(JSON))
    if kind == 3:
        return "[" * draw(st.integers(1, 3000)) + "]" * draw(st.integers(0, 3000))
    msg = {"type": draw(TYPES)}
    for key in draw(st.lists(st.sampled_from(["linear", "angular", "u", "v", "token", "x"]))):
        msg[key] = draw(JSON)
    text = json.dumps(msg, allow_nan=True)
    return text if kind == 4 else text + " " * draw(st.integers(4000, 9000))


def is_harmless(raw) -> bool:
    """Messages that validly drive the robot are not hostile: skip them."""
    try:
        from server.control.messages import Drive, Goto, parse

        msg = parse(raw)
    except Exception:
        return True
    return not isinstance(msg, Drive | Goto)


@pytest.mark.slow
@hsettings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages=st.lists(hostile(), min_size=1, max_size=20))
def test_hostile_messages_never_crash_the_hub_nor_move_the_robot(messages):
    hub = with_view(make_hub())
    driver = hub.connect(None)
    viewer = hub.connect(None)
    send(hub, driver, type="take")
    drain(driver)
    for raw in messages:
        if not is_harmless(raw):
            continue
        for client in (driver, viewer):
            hub.handle(client, raw)
        hub._step(time.monotonic())
    assert hub.driver.speeds == (0.0, 0.0)
    assert hub.driver.pose() == (0.0, 0.0, 0.0)
    assert hub.goal is None
    for message in drain(driver) + drain(viewer):
        json.dumps(message)  # every reply is JSON
        if message["type"] == "error":
            assert message["message"]


@hsettings(max_examples=200, deadline=None)
@given(
    linear=st.floats(allow_nan=False, allow_infinity=False, width=32),
    angular=st.floats(allow_nan=False, allow_infinity=False, width=32),
)
def test_a_viewer_never_moves_the_robot_and_the_driver_stays_within_limits(linear, angular):
    hub = make_hub()
    holder, viewer = hub.connect(None), hub.connect(None)
    send(hub, holder, type="take")
    send(hub, viewer, type="drive", linear=linear, angular=angular)
    send(hub, viewer, type="goto", u=10, v=10)
    assert hub.driver.speeds == (0.0, 0.0)
    send(hub, holder, type="drive", linear=linear, angular=angular)
    v, w = hub._drive
    assert abs(v) <= hub.settings.max_linear and abs(w) <= hub.settings.max_angular


def test_a_new_command_cancels_the_goal():
    hub, c = _holding_a_goal()
    send(hub, c, type="drive", linear=0.0, angular=0.3)
    assert hub.goal is None and hub._drive == (0.0, 0.3)
    send(hub, c, type="goto", u=300, v=500)
    send(hub, c, type="goto", u=100, v=150)  # the newest tap wins
    assert hub.goal.kind == "face"


def test_without_a_token_the_hub_warns_at_start(caplog):
    import asyncio

    async def start_stop(hub):
        await hub.start()
        await hub.stop()

    with caplog.at_level("WARNING", logger="server.control.hub"):
        asyncio.run(start_stop(make_hub()))
    assert any("anyone who can open the page can drive" in r.message for r in caplog.records)
    caplog.clear()
    with caplog.at_level("WARNING", logger="server.control.hub"):
        asyncio.run(start_stop(make_hub(token="t")))
    assert not caplog.records


def test_access_hosts_origins_and_backoff():
    from starlette.datastructures import Headers

    from server.control.access import FREE_FAILURES, AccessGuard, Refused

    guard = AccessGuard(load_settings(token="s3cret", allowed_hosts=["robot.example.org"]))
    for host in ("localhost:8080", "127.0.0.1:8080", "[::1]:8080", "10.1.2.3", "a.localhost"):
        assert guard.host_allowed(host), host
    assert guard.host_allowed("ROBOT.example.org.:443")
    for host in ("evil.example:8080", "", None, "127.0.0.1.evil.example"):
        assert not guard.host_allowed(host), host

    def refusal(**headers):
        return guard.origin_refusal(Headers({k.replace("_", "-"): v for k, v in headers.items()}))

    assert refusal(host="127.0.0.1:8080") is None  # not a browser
    assert refusal(host="127.0.0.1:8080", origin="http://127.0.0.1:8080") is None
    assert refusal(host="127.0.0.1:8080", origin="http://evil.example:8080")
    assert refusal(host="127.0.0.1:8080", origin="null")
    assert refusal(host="127.0.0.1:8080", sec_fetch_site="cross-site")
    assert refusal(host="127.0.0.1:8080", sec_fetch_site="same-origin") is None

    for _ in range(FREE_FAILURES):
        with pytest.raises(Refused) as wrong:
            guard.verify("guess", "10.0.0.9")
        assert wrong.value.status == 401
    with pytest.raises(Refused):
        guard.verify("guess", "10.0.0.9")
    with pytest.raises(Refused) as waits:
        guard.verify("s3cret", "10.0.0.9")  # even the right token waits
    assert waits.value.status == 429 and waits.value.retry_after > 0
    guard.verify("s3cret", "10.0.0.8")  # another address is not held back
    with pytest.raises(Refused) as missing:
        guard.verify(None, "10.0.0.7")  # no token at all is not a guess
    assert missing.value.status == 401 and guard.backoff.wait("10.0.0.7", time.monotonic()) == 0


def test_a_ground_plane_that_cannot_follow_a_new_model_sets_ground_error_and_is_retried(
    tmp_path, carpark_model_file, monkeypatch
):
    """The saved plane's anchors cannot be carried onto the new model: the view takes the
    new model without a ground plane (never the old homography), ``ground_error`` says why,
    and it is tried again (here it then succeeds: the broken plane was removed)."""
    import asyncio

    from server.control import teleop as teleop_module
    from server.control.teleop import Teleop

    monkeypatch.setattr(teleop_module, "RETRY_S", 0.2)
    nan = float("nan")
    broken = GroundPlane(
        GROUND.homography, (600, 700), "set", 0.0, (("ff", nan, nan, 1, 0),) * 4, "old"
    )
    broken.save(tmp_path)
    info = {"id": "new", "path": str(carpark_model_file)}
    teleop = Teleop(load_settings(state_dir=tmp_path), lambda: info, None)

    async def scenario() -> None:
        task = asyncio.get_running_loop().create_task(teleop._follow_model())
        try:
            for _ in range(600):
                if teleop.ground_error:
                    break
                await asyncio.sleep(0.05)
            assert teleop.ground_error and "left the video" in teleop.ground_error
            view = teleop.hub.view
            assert view is not None and view.model_id == "new" and view.ground is None
            (tmp_path / "ground.json").unlink()
            for _ in range(600):
                if teleop.ground_error is None:
                    break
                await asyncio.sleep(0.05)
            assert teleop.ground_error is None and teleop.hub.view.model_id == "new"
        finally:
            task.cancel()

    asyncio.run(scenario())


def test_the_view_follows_the_model_in_use_even_when_an_old_view_is_written_back(
    tmp_path, carpark_model_file
):
    """A ground plane set while a new model's view was being loaded could write the old view
    back, and the view then stayed on the old model for good (the loop compared with the
    last model it had loaded): a random-order run of the hostile suite showed the worker and
    status on one model and teleop on another. The loop now compares with the view in use
    and puts the model's view back."""
    import asyncio
    from dataclasses import replace

    from server.control.teleop import Teleop

    info = {"id": "new", "path": str(carpark_model_file)}
    teleop = Teleop(load_settings(state_dir=tmp_path), lambda: info, None)

    async def until(check, what: str) -> None:
        for _ in range(600):
            if check():
                return
            await asyncio.sleep(0.05)
        raise AssertionError(f"no {what}: view of {getattr(teleop.hub.view, 'model_id', None)}")

    async def scenario() -> None:
        task = asyncio.get_running_loop().create_task(teleop._follow_model())
        try:
            await until(lambda: teleop.hub.view is not None, "first view")
            teleop.hub.view = replace(teleop.hub.view, model_id="old")  # written back
            await until(lambda: teleop.hub.view.model_id == "new", "view of the model in use")
        finally:
            task.cancel()

    asyncio.run(scenario())
