"""The rosbridge driver against a websocket server in the test. The server stands in for a
real rosbridge (rosbridge_suite needs ROS, which cannot be installed here): it records what
the driver sends and checks each message against the rosbridge v2 protocol (advertise before
publish, geometry_msgs/Twist with the six fields)."""

from __future__ import annotations

import asyncio
import json
import time

import pytest
import websockets

from server.control.hub import ControlHub
from server.control.rosbridge import RosbridgeDriver
from server.settings import load_settings

from .harness import free_port


class FakeRosbridge:
    def __init__(self, port: int) -> None:
        self.port = port
        self.messages: list[dict] = []
        self.violations: list[str] = []
        self.connections = 0
        self._server = None

    async def _handle(self, ws) -> None:
        self.connections += 1
        advertised: set[str] = set()
        async for raw in ws:
            msg = json.loads(raw)
            self.messages.append(msg)
            op = msg.get("op")
            if op == "advertise":
                if msg.get("type") != "geometry_msgs/Twist":
                    self.violations.append(f"advertised type {msg.get('type')!r}")
                advertised.add(msg["topic"])
            elif op == "publish":
                if msg.get("topic") not in advertised:
                    self.violations.append(f"published {msg.get('topic')!r} before advertising")
                twist = msg.get("msg", {})
                for part in ("linear", "angular"):
                    if sorted(twist.get(part, {})) != ["x", "y", "z"]:
                        self.violations.append(f"bad Twist {twist!r}")
            else:
                self.violations.append(f"unexpected op {op!r}")

    async def start(self) -> None:
        self._server = await websockets.serve(self._handle, "127.0.0.1", self.port)

    async def stop(self) -> None:
        self._server.close()
        await self._server.wait_closed()

    def published(self) -> list[tuple[float, float]]:
        return [
            (m["msg"]["linear"]["x"], m["msg"]["angular"]["z"])
            for m in self.messages
            if m.get("op") == "publish"
        ]


async def until(check, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


def test_rosbridge_driver_speaks_the_protocol_reconnects_and_zeroes_on_loss():
    async def scenario() -> None:
        port = free_port()
        bridge = FakeRosbridge(port)
        await bridge.start()
        driver = RosbridgeDriver(f"ws://127.0.0.1:{port}", "/robot/cmd_vel", backoff=(0.05, 0.2))
        settings = load_settings(driver="rosbridge", deadman_s=0.3, max_linear_accel=20)
        hub = ControlHub(settings, driver)
        await hub.start()
        try:
            await until(lambda: driver.connected, 5, "the driver to connect")
            first = bridge.messages[0]
            assert first == {
                "op": "advertise",
                "topic": "/robot/cmd_vel",
                "type": "geometry_msgs/Twist",
            }

            # An operator drives: the Twist goes out.
            client = hub.connect(None)
            hub.handle(client, json.dumps({"type": "take"}))
            hub.handle(client, json.dumps({"type": "drive", "linear": 0.4, "angular": -0.2}))
            await until(lambda: (0.4, -0.2) in bridge.published(), 2, "the drive Twist")

            # The operator goes quiet: the deadman publishes zero.
            n = len(bridge.messages)
            await asyncio.sleep(0.5)
            assert bridge.published()[-1] == (0.0, 0.0)
            assert any(m.get("op") == "publish" for m in bridge.messages[n:])

            # The bridge goes away and comes back: the driver re-advertises, then publishes.
            await bridge.stop()
            await until(lambda: not driver.connected, 5, "the driver to notice")
            assert driver.error
            mark = len(bridge.messages)
            await bridge.start()
            await until(lambda: driver.connected, 5, "the driver to reconnect")
            hub.handle(client, json.dumps({"type": "drive", "linear": 0.1, "angular": 0.0}))
            await until(lambda: (0.1, 0.0) in bridge.published(), 2, "a Twist after reconnecting")
            again = bridge.messages[mark:]
            assert again[0]["op"] == "advertise" and bridge.connections == 2

            # The operator's page closes: zero.
            hub.disconnect(client)
            await until(lambda: bridge.published()[-1] == (0.0, 0.0), 1, "zero on disconnect")
            st = hub.robot_status()
            assert (
                st["driver"] == "rosbridge" and st["connected"] and st["pose_source"] == "commanded"
            )
        finally:
            await hub.stop()
            await bridge.stop()
        assert bridge.published()[-1] == (0.0, 0.0)
        assert bridge.violations == []

    asyncio.run(scenario())


def test_rosbridge_driver_keeps_retrying_a_bridge_that_is_not_there():
    async def scenario() -> None:
        driver = RosbridgeDriver(f"ws://127.0.0.1:{free_port()}", backoff=(0.05, 0.1))
        await driver.start()
        await until(lambda: driver.error is not None, 5, "a connection error")
        assert not driver.connected and "Error" in driver.error
        driver.command(0.2, 0.0)  # no bridge: nothing raises, the pose is dead-reckoned
        await driver.stop()
        assert driver.speeds == (0.0, 0.0)

    asyncio.run(scenario())
