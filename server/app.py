"""The FastAPI application: REST (``server.routes``), the control socket and ground plane
(``server.control.api``), metrics and the static pages of ``web/``."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from .control import api as control
from .control.access import GuardMiddleware, Refused
from .metrics import Metrics
from .routes import realign, robot, status, webrtc
from .routes.status import Snapshots
from .service import Service
from .settings import Settings

log = logging.getLogger(__name__)

WEB_DIR = Path(__file__).resolve().parent.parent / "web"

#: The pages' routes besides the static files (which take every path left).
pages = APIRouter(include_in_schema=False)
#: Without ``web/``: the API's documentation at ``/``.
no_pages = APIRouter(include_in_schema=False)


def web_dir(settings: Settings) -> Path | None:
    d = settings.web_dir or WEB_DIR
    return d if d.is_dir() else None


def _page(request: Request, name: str, what: str) -> FileResponse:
    static = web_dir(request.app.state.settings)
    page = None if static is None else static / name
    if page is None or not page.is_file():
        raise HTTPException(404, f"this installation has no {what} page")
    return FileResponse(page)


@pages.get("/gui")
async def gui(request: Request) -> FileResponse:
    return _page(request, "gui.html", "GUI")


@pages.get("/robot")
async def robot_screen(request: Request) -> FileResponse:
    """The robot's own screen: the driver's camera, full screen, and who drives."""
    return _page(request, "robot.html", "robot screen")


@no_pages.get("/")
async def root() -> RedirectResponse:
    return RedirectResponse("/docs")


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Starts and stops the service (cameras, worker, alignment, teleoperation)."""
    svc: Service = app.state.service
    await svc.start()
    try:
        yield
    finally:
        await svc.stop()
        svc.snapshots.close()


async def refused(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, Refused)
    return exc.response()


def create_app(settings: Settings, service: Service | None = None) -> FastAPI:
    """The app for ``service`` (made from ``settings`` if not given). The routes come
    before the static files of ``web/``."""
    svc = service or Service(settings)
    svc.metrics = Metrics(svc)
    svc.snapshots = Snapshots()
    app = FastAPI(
        title="telestitch",
        description="One live FDF video from a robot's forward wide-angle and downward fisheye "
        "cameras, over WebRTC.",
        version="0.1.0",
        lifespan=lifespan,
    )
    app.state.service = svc
    app.state.settings = settings
    # Host, body size, origin and content type are checked before a route reads anything.
    app.add_middleware(GuardMiddleware, guard=svc.teleop.hub.guard)
    app.add_exception_handler(Refused, refused)
    routers = (status.probes, status.router, realign.router, webrtc.router, robot.router)
    for router in (*routers, control.router):
        app.include_router(router)
    app.include_router(pages)
    static = web_dir(settings)
    if static is not None:
        app.mount("/", StaticFiles(directory=static, html=True), name="web")
    else:
        app.include_router(no_pages)
    return app
