"""The control hub: one driver at a time, speed and acceleration limits, the deadmen, the
tap-to-go controller, and the state every page sees at 10 Hz.

Nothing a client sends can raise out of :meth:`ControlHub.handle`: a malformed or refused
message gets an ``error`` reply, and only a valid command from the client that holds control
(with the token, when one is set) moves the robot.

Motion needs fresh intent (docs/security.md): a ``drive`` lasts ``deadman_s`` unless another
renews it (heartbeats keep control and a tap-to-go goal, not a drive); no word at all from the
driver for ``deadman_s`` stops everything; driving is refused, and the robot stopped, while the
operator's video is stale or the robot's base is not connected; and a thread of its own zeroes
the robot when the event loop (which runs all of the above) stops running.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stitching.scenes.geometry import Pose

from ..settings import Settings
from .access import AccessGuard, Refused
from .drivers import Driver
from .messages import Auth, Drive, Goto, Heartbeat, ProtocolError, Release, Stop, Take, parse
from .motion import Goal, approach, limit, planned_path, toward, wrap
from .view import VideoView

log = logging.getLogger(__name__)

CONTROL_HZ = 50.0
#: A control loop this late (s) has stalled: see ``ControlHub._loop_ran``.
STALL_S = 0.05
STATE_HZ = 10.0
#: Messages per second a client may send (bursts up to ``RATE_BURST``) before being refused.
RATE_PER_S = 60.0
RATE_BURST = 30.0
#: A driver silent for this long may have control taken from them by another token holder.
TAKEOVER_S = 1.0
#: How often the watchdog thread looks at the control loop.
WATCHDOG_PERIOD_S = 0.02


@dataclass
class Client:
    id: str
    token_ok: bool
    address: str = "local"
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(maxsize=64))
    allowance: float = RATE_BURST
    rate_checked: float = field(default_factory=time.monotonic)
    rate_warned: float = 0.0

    def send(self, message: dict[str, Any]) -> None:
        """Queue ``message``; a client too slow to take its messages loses the oldest."""
        if self.queue.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self.queue.get_nowait()
        self.queue.put_nowait(message)

    def within_rate(self, now: float) -> bool:
        self.allowance = min(RATE_BURST, self.allowance + (now - self.rate_checked) * RATE_PER_S)
        self.rate_checked = now
        if self.allowance < 1.0:
            return False
        self.allowance -= 1.0
        return True


class ControlHub:
    def __init__(self, settings: Settings, driver: Driver) -> None:
        self.settings = settings
        self.driver = driver
        self.view: VideoView | None = None
        self.clients: dict[str, Client] = {}
        self.holder: str | None = None
        self._ids = itertools.count(1)
        self._last_heard = 0.0  # monotonic time of the holder's last message
        self._stalled = 0.0  # seconds the control loop stalled since then (see _loop_ran)
        self._drive: tuple[float, float] = (0.0, 0.0)  # wanted by the holder (limited)
        self._drive_at = 0.0  # monotonic time of the drive that set ``_drive``
        self.goal: Goal | None = None
        self.goal_result: str | None = None
        self._command = (0.0, 0.0)  # sent to the driver (acceleration limited)
        self._tick = time.monotonic()
        self._seq = 0
        self._tasks: list[asyncio.Task] = []
        self.guard = AccessGuard(settings)
        #: Seconds since the newest video frame that shows a camera (None: none yet); unset,
        #: the video is not checked (a hub without a service).
        self.frame_age: Callable[[], float | None] | None = None
        self._beat = time.monotonic()  # the control loop's last run, for the watchdog
        self._watchdog_stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self.watchdog_stops = 0
        #: What last stopped the robot: stop, release, left, silence, drive expired, blind,
        #: robot_offline, taken over, watchdog, error, shutdown.
        self.last_stop: dict[str, Any] | None = None

    # -- life
    async def start(self) -> None:
        if not self.guard.token_required:
            log.warning(
                "no TELESTITCH_TOKEN is set: anyone who can open the page can drive the robot"
            )
        await self.driver.start()
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._control_loop()), loop.create_task(self._state_loop())]
        self._beat = time.monotonic()
        self._watchdog_stop.clear()
        self._watchdog = threading.Thread(target=self._watch, name="control-watchdog", daemon=True)
        self._watchdog.start()

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._halt("shutdown")
        self._watchdog_stop.set()
        if self._watchdog is not None:
            await asyncio.to_thread(self._watchdog.join, 1.0)
        await self.driver.stop()

    def _watch(self) -> None:
        """Zero the robot when the control loop has not run for ``deadman_s``: the event loop
        is blocked (or starved), so neither the deadmen nor STOP can act."""
        while not self._watchdog_stop.wait(WATCHDOG_PERIOD_S):
            late = time.monotonic() - self._beat
            if late > self.settings.deadman_s and self.driver.speeds != (0.0, 0.0):
                self.driver.command(0.0, 0.0)
                self.last_stop = {"why": "watchdog", "at": time.time()}
                self.watchdog_stops += 1
                log.error("control: the control loop is %.0f ms late: robot stopped", late * 1e3)

    # -- clients
    @property
    def token_required(self) -> bool:
        return self.guard.token_required

    def connect(self, token: str | None = None, address: str = "local") -> Client:
        client = Client(f"c{next(self._ids)}", self.guard.token_ok(token, address), address)
        self.clients[client.id] = client
        client.send(
            {
                "type": "hello",
                "client": client.id,
                "token_required": self.token_required,
                "can_drive": client.token_ok,
                "limits": {
                    "max_linear": self.settings.max_linear,
                    "max_angular": self.settings.max_angular,
                },
                "driver": self.driver.name,
            }
        )
        client.send(self.state_for(client))
        return client

    def disconnect(self, client: Client) -> None:
        self.clients.pop(client.id, None)
        if self.holder == client.id:
            log.info("control: %s left while driving; stopping", client.id)
            self.holder = None
            self._halt("left")

    # -- messages
    def handle(self, client: Client, raw: Any) -> None:
        """One websocket message from ``client``: carried out, or an ``error`` reply. STOP and
        release are never rate-limited: a flood of drives must not delay them."""
        now = time.monotonic()
        try:
            try:
                if not isinstance(raw, str | bytes):
                    raise ProtocolError("malformed", "control messages are JSON text")
                msg = parse(raw)
            except ProtocolError:
                if self._within_rate(client, now):
                    raise
                return
            if isinstance(msg, Stop | Release) or self._within_rate(client, now):
                self._apply(client, msg, now)
        except ProtocolError as exc:
            client.send(exc.reply())

    def _within_rate(self, client: Client, now: float) -> bool:
        if client.within_rate(now):
            return True
        if now - client.rate_warned > 1.0:
            client.rate_warned = now
            raise ProtocolError("rate", "too many messages: slow down")
        return False

    def _apply(self, client: Client, msg: Any, now: float) -> None:
        if self._apply_to_anyone(client, msg):
            return
        if self.holder != client.id:
            raise ProtocolError("not_driver", self._not_driver_reason(client), msg.type)
        self._heard(now)
        if isinstance(msg, Heartbeat):
            return
        refusal = self.refusal()
        if refusal is not None:
            self._halt(refusal[0])
            raise ProtocolError(refusal[0], refusal[1], msg.type)
        if isinstance(msg, Drive):
            self.goal = None
            self._drive = (
                limit(msg.linear, self.settings.max_linear),
                limit(msg.angular, self.settings.max_angular),
            )
            self._drive_at = now
            self._step(now)  # at once: the first command must not wait for the next tick
        elif isinstance(msg, Goto):
            self._goto(msg)
            self._step(now)

    def _apply_to_anyone(self, client: Client, msg: Any) -> bool:
        """The messages any client may send, holding control or not: whether ``msg`` was one."""
        if isinstance(msg, Auth):
            if msg.token:  # "" is a page that has none: nothing to check, nothing to refuse
                self._auth(client, msg.token)
        elif isinstance(msg, Take):
            self._take(client, msg)
        elif isinstance(msg, Release):
            if self.holder == client.id:
                self.holder = None
                self._halt("release")
        elif isinstance(msg, Stop):
            # Anyone allowed to drive may stop the robot, holder or not.
            if not client.token_ok:
                raise ProtocolError("unauthorized", self._token_reason(), msg.type)
            self._halt("stop")
        else:
            return False
        return True

    def refusal(self) -> tuple[str, str] | None:
        """(code, reason) when nobody may drive now: the robot's base is not connected, or
        the operator's video is stale (driving blind)."""
        connected, error = self.driver.link()
        if not connected:
            why = f" ({error})" if error else ""
            return "robot_offline", f"the robot's base is not connected{why}: not driving"
        if self.frame_age is not None:
            age = self.frame_age()
            if age is None:
                return "blind", "there is no video yet: not driving blind"
            if age > self.settings.max_frame_age_s:
                return "blind", f"the video is frozen (newest frame {age:.1f} s old): not driving"
        return None

    def _token_reason(self) -> str:
        return "driving needs the robot's token: open the page with #token=... or enter it"

    def _auth(self, client: Client, token: str | None) -> None:
        try:
            self.guard.verify(token, client.address)
        except Refused as refused:
            raise ProtocolError("unauthorized", str(refused), "auth") from None
        client.token_ok = True

    def _not_driver_reason(self, client: Client) -> str:
        if self.holder is None:
            return "take control first"
        return "someone else is driving: you are view-only until they release control"

    def _take(self, client: Client, msg: Take) -> None:
        if not client.token_ok:
            if not msg.token:
                raise ProtocolError("unauthorized", self._token_reason(), "take")
            self._auth(client, msg.token)
        now = time.monotonic()
        if self.holder not in (None, client.id):
            silent = now - self._last_heard
            if silent <= TAKEOVER_S:
                raise ProtocolError("held", self._not_driver_reason(client), "take")
            log.info(
                "control: %s takes over from %s (silent %.1f s)", client.id, self.holder, silent
            )
            old = self.clients.get(self.holder)
            self._halt("taken over")
            if old is not None:
                reason = f"{client.id} took control: you were silent for {silent:.1f} s"
                old.send(ProtocolError("taken", reason, "take").reply())
        if self.holder != client.id:
            self.holder = client.id
            self._heard(time.monotonic())
            self._drive = (0.0, 0.0)
            log.info("control: %s drives", client.id)
        self._broadcast()

    def _goto(self, msg: Goto) -> None:
        view = self.view
        if view is None:
            raise ProtocolError("no_ground", "the video is not ready yet", "goto")
        if view.ground is None:
            raise ProtocolError(
                "no_ground",
                "no ground plane is set: PUT /api/ground or run `telestitch ground`",
                "goto",
            )
        w, h = view.size
        if not (0 <= msg.u <= w and 0 <= msg.v <= h):
            raise ProtocolError("malformed", f"({msg.u}, {msg.v}) is outside the {w}x{h} video")
        x0, y0, h0 = self.driver.pose()
        if view.in_ff(msg.u, msg.v):
            bearing = view.bearing(msg.u)
            if bearing is None:
                raise ProtocolError("above_horizon", "cannot tell that direction", "goto")
            self.goal = Goal("face", x0, y0, wrap(h0 + bearing), msg.u, msg.v)
        else:
            x, y = view.ground.to_floor(msg.u, msg.v, self.settings.max_goal_m)
            wx, wy, _ = Pose(x0, y0, h0).to_world(np.array([x, y, 0.0]))
            self.goal = Goal("goto", wx, wy, math.atan2(wy - y0, wx - x0), msg.u, msg.v)
        self.goal_result = None
        self._drive = (0.0, 0.0)

    # -- motion
    def _halt(self, why: str) -> None:
        """Zero speed at once (no deceleration ramp) and forget any goal; ``why`` goes into
        ``last_stop`` when the robot was moving."""
        if self.driver.speeds != (0.0, 0.0) or self.goal:
            self.last_stop = {"why": why, "at": time.time()}
        if self.goal is not None:
            self.goal_result = f"stopped: {why}"  # the goal was not reached, and why
        self.goal = None
        self._drive = (0.0, 0.0)
        self._command = (0.0, 0.0)
        self.driver.command(0.0, 0.0)

    def _wanted(self) -> tuple[float, float]:
        if self.goal is None:
            return self._drive
        speeds = toward(self.goal, self.driver.pose(), self.settings)
        if speeds is None:
            self.goal = None
            self.goal_result = "reached"
            return 0.0, 0.0
        return speeds

    def _step(self, now: float) -> None:
        dt = max(0.0, min(now - self._tick, 0.1))
        self._tick = now
        s = self.settings
        moving = self._command != (0.0, 0.0) or self.goal is not None or self._drive != (0, 0)
        if self.holder is not None and now - self._last_heard - self._stalled > s.deadman_s:
            if moving:
                log.info(
                    "control: no word from %s for %.0f ms (%.0f ms of it the loop stalled): "
                    "stopping",
                    self.holder,
                    (now - self._last_heard) * 1000,
                    self._stalled * 1000,
                )
                self._halt("silence")
            return
        if self.goal is None and self._drive != (0.0, 0.0) and now - self._drive_at > s.deadman_s:
            log.info("control: no drive for %.0f ms: stopping", (now - self._drive_at) * 1000)
            self._halt("drive expired")
            return
        if moving and (refusal := self.refusal()) is not None:
            log.warning("control: %s: stopping", refusal[1])
            self._halt(refusal[0])
            return
        linear, angular = self._wanted()
        cmd = (
            approach(self._command[0], linear, s.max_linear_accel * dt),
            approach(self._command[1], angular, s.max_angular_accel * dt),
        )
        if cmd != self._command or cmd != self.driver.speeds:
            self._command = cmd
            self.driver.command(*cmd)

    def _heard(self, now: float) -> None:
        self._last_heard = now
        self._stalled = 0.0

    def _loop_ran(self, now: float) -> None:
        """Note a run of the control loop at ``now`` (monotonic s), for the watchdog and the
        silence deadman. A stall of the event loop is not the driver's silence: what the
        driver sent meanwhile still waits unread in its socket, and the first step after the
        stall runs before it is read. So a stall of over ``STALL_S`` extends the holder's
        silence limit by its length, by at most ``deadman_s`` in all: a silent driver still
        loses motion within 2 x ``deadman_s`` (and a stall of ``deadman_s`` itself is the
        watchdog's to stop)."""
        late = now - self._beat - 1.0 / CONTROL_HZ
        if late > STALL_S:
            self._stalled = min(self._stalled + late, self.settings.deadman_s)
        self._beat = now

    async def _control_loop(self) -> None:
        period = 1.0 / CONTROL_HZ
        while True:
            await asyncio.sleep(period)
            self._loop_ran(time.monotonic())
            try:
                self._step(time.monotonic())
            except Exception:  # a bug here must not leave the robot driving
                log.exception("control step failed; stopping the robot")
                self._halt("error")

    # -- state
    def state_for(self, client: Client | None) -> dict[str, Any]:
        robot = self.driver.status()
        refusal = self.refusal()
        return {
            "type": "state",
            "seq": self._seq,
            "you": None if client is None else client.id,
            "holder": self.holder,
            "driving": client is not None and self.holder == client.id,
            "can_drive": client is not None and client.token_ok,
            "viewers": len(self.clients),
            "pose": robot["pose"],
            "speeds": robot["speeds"],
            "goal": None if self.goal is None else self.goal.as_dict(),
            "goal_result": self.goal_result,
            "path": planned_path(self.goal, self.driver.pose(), self.view),
            "video": None if self.view is None else self.view.as_dict(),
            "refused": None if refusal is None else {"error": refusal[0], "message": refusal[1]},
            "robot_link": robot["link"],
        }

    def _broadcast(self) -> None:
        self._seq += 1
        for client in list(self.clients.values()):
            client.send(self.state_for(client))

    async def _state_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0 / STATE_HZ)
            try:
                self._broadcast()
            except Exception:
                log.exception("control state broadcast failed")

    def status(self) -> dict[str, Any]:
        refusal = self.refusal()
        return {
            "holder": self.holder,
            "viewers": len(self.clients),
            "token_required": self.token_required,
            "refused": None if refusal is None else {"error": refusal[0], "message": refusal[1]},
            "watchdog_stops": self.watchdog_stops,
            "view_model_id": None if self.view is None else self.view.model_id,
        }

    def robot_status(self) -> dict[str, Any]:
        return {
            **self.driver.status(),
            "goal": None if self.goal is None else self.goal.as_dict(),
            "goal_result": self.goal_result,
            "last_stop": self.last_stop,
        }
