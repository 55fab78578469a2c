"""HTTP side of teleoperation: the control websocket ``/ws/control``, the GUI page at
``/gui``, and the ground plane at ``/api/ground``."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from starlette.websockets import WebSocketState

from .ground import GroundError, GroundPlane, GroundPoints
from .teleop import Teleop

log = logging.getLogger(__name__)

#: Close codes (the 4000-4999 range is the application's).
CLOSE_UNAUTHORIZED = 4401
CLOSE_ORIGIN = 4403


def origin_allowed(origin: str | None, host: str | None, allowed: list[str]) -> bool:
    """A browser sends ``Origin``: it must be the page's own server (same host and port as
    the ``Host`` header) or listed in settings. A client without one (not a browser, so not
    a page another site could use against the robot) is let in."""
    if origin is None:
        return True
    if origin in allowed:
        return True
    parts = urlsplit(origin)
    return bool(parts.netloc) and parts.netloc == host


def router(teleop: Teleop, web_dir: Path | None) -> APIRouter:
    api = APIRouter()
    hub = teleop.hub
    settings = teleop.settings

    @api.websocket("/ws/control")
    async def control(ws: WebSocket) -> None:
        if not origin_allowed(
            ws.headers.get("origin"), ws.headers.get("host"), settings.allowed_origins
        ):
            log.warning("control: refused a websocket from origin %s", ws.headers.get("origin"))
            await ws.close(CLOSE_ORIGIN, "origin not allowed")
            return
        token = ws.query_params.get("token")
        if settings.view_requires_token and not hub.token_ok(token):
            await ws.accept()
            await ws.close(CLOSE_UNAUTHORIZED, "this robot needs its token to watch")
            return
        await ws.accept()
        client = hub.connect(token)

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

    if web_dir is not None and (web_dir / "gui.html").is_file():

        @api.get("/gui", include_in_schema=False)
        async def gui() -> FileResponse:
            return FileResponse(web_dir / "gui.html")

    @api.get("/api/ground", summary="The ground plane (video pixel -> floor point homography)")
    async def get_ground() -> dict[str, Any]:
        view = hub.view
        if view is None or view.ground is None:
            why = teleop.ground_error or "no ground plane is set: PUT /api/ground"
            raise HTTPException(404, why)
        return {**view.ground.as_dict(), "current_video_size": list(view.size)}

    @api.put(
        "/api/ground",
        summary="Set the ground plane from four or more floor points with known positions",
        responses={400: {"description": "the points make no ground plane (reason given)"}},
    )
    async def put_ground(points: GroundPoints) -> dict[str, Any]:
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

    return api
