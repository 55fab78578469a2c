"""HTTP side of teleoperation: the control websocket ``/ws/control`` and the ground plane at
``/api/ground``."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, WebSocket, WebSocketDisconnect
from starlette.websockets import WebSocketState

from ..routes import Svc, operator, viewer
from .access import Refused
from .ground import GroundError, GroundPlane, GroundPoints
from .messages import Auth, ProtocolError, parse
from .teleop import Teleop

log = logging.getLogger(__name__)

#: Close codes (the 4000-4999 range is the application's).
CLOSE_UNAUTHORIZED = 4401
CLOSE_ORIGIN = 4403
#: With ``view_requires_token``, the first message (``auth``) must come within this time.
AUTH_TIMEOUT_S = 5.0


router = APIRouter()


def teleop(svc: Svc) -> Teleop:
    return svc.teleop


Tele = Annotated[Teleop, Depends(teleop)]


def socket_refusal(teleop: Teleop, ws: WebSocket, address: str) -> str | None:
    """Why a control socket is not let in (None when it is): another site's page, or as
    many sockets open as allowed, in all or from ``address``."""
    settings, sockets = teleop.settings, teleop.sockets
    why = teleop.hub.guard.origin_refusal(ws.headers)
    if why is not None:
        return why
    if sockets.total() >= settings.max_sockets:
        return f"{settings.max_sockets} control sockets are open: no more"
    if sockets[address] >= settings.max_sockets_per_address:
        return f"{settings.max_sockets_per_address} control sockets are open from {address}"
    return None


async def first_auth(teleop: Teleop, ws: WebSocket, address: str) -> str:
    """The token of the socket's first message; :class:`Refused` when it is not one."""
    try:
        message = await asyncio.wait_for(ws.receive(), AUTH_TIMEOUT_S)
    except TimeoutError:
        raise Refused(401, "unauthorized", "this robot needs its token to watch") from None
    try:
        msg = parse(message.get("text") or message.get("bytes") or "")
    except ProtocolError as exc:
        raise Refused(401, "unauthorized", f"send auth first: {exc}") from None
    if not isinstance(msg, Auth):
        raise Refused(401, "unauthorized", "this robot needs its token to watch: send auth")
    teleop.hub.guard.verify(msg.token, address)
    return msg.token


@router.websocket("/ws/control")
async def control(ws: WebSocket, teleop: Tele) -> None:
    address = ws.client.host if ws.client else "unknown"
    why = socket_refusal(teleop, ws, address)
    if why is not None:
        log.warning("control: refused a websocket from %s: %s", address, why)
        await ws.close(CLOSE_ORIGIN, why[:120])
        return
    sockets = teleop.sockets
    sockets[address] += 1
    try:
        await serve_socket(teleop, ws, address)
    finally:
        sockets[address] -= 1
        if sockets[address] <= 0:
            del sockets[address]


async def serve_socket(teleop: Teleop, ws: WebSocket, address: str) -> None:
    await ws.accept()
    token = None
    if teleop.settings.view_requires_token:
        try:
            token = await first_auth(teleop, ws, address)
        except Refused as refused:
            with contextlib.suppress(Exception):
                await ws.close(CLOSE_UNAUTHORIZED, str(refused)[:120])
            return
    hub = teleop.hub
    client = hub.connect(token, address)

    async def sender() -> None:
        while True:
            await ws.send_json(await client.queue.get())

    send_task = asyncio.get_running_loop().create_task(sender())
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            hub.handle(client, message.get("text", message.get("bytes")))
    except WebSocketDisconnect:
        pass
    finally:
        hub.disconnect(client)
        send_task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await send_task
        if ws.application_state != WebSocketState.DISCONNECTED:
            with contextlib.suppress(Exception):
                await ws.close()


@router.get(
    "/api/ground",
    summary="The ground plane (video pixel -> floor point homography)",
    dependencies=[Depends(viewer)],
)
async def get_ground(teleop: Tele) -> dict[str, Any]:
    view = teleop.hub.view
    if view is None or view.ground is None:
        why = teleop.ground_error or "no ground plane is set: PUT /api/ground"
        raise HTTPException(404, why)
    return {**view.ground.as_dict(), "current_video_size": list(view.size)}


@router.put(
    "/api/ground",
    summary="Set the ground plane from four or more floor points with known positions",
    responses={400: {"description": "the points make no ground plane (reason given)"}},
    dependencies=[Depends(operator)],
)
async def put_ground(points: GroundPoints, teleop: Tele) -> dict[str, Any]:
    size = teleop.video_size or points.video_size
    if size is None:
        raise HTTPException(400, "the video size is not known yet: give video_size")
    try:
        plane = GroundPlane.from_request(points, size)
    except GroundError as exc:
        raise HTTPException(400, str(exc)) from None
    try:
        plane = await asyncio.to_thread(teleop.set_ground, plane, points)
    except GroundError as exc:
        raise HTTPException(400, str(exc)) from None
    return plane.as_dict()
