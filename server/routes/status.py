"""What the service is doing: status, Prometheus metrics, the newest frame (``router``: for
viewers), and health and clock (``probes``: open, they tell a stranger nothing)."""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
from fastapi import APIRouter, Depends, HTTPException
from fastapi.responses import JSONResponse, Response

from ..metrics import CONTENT_TYPE
from . import Svc, viewer

router = APIRouter(dependencies=[Depends(viewer)])
probes = APIRouter()


class Snapshots:
    """JPEG encoding of the newest frame in a thread of its own, one at a time and once per
    frame: a stranger asking for many must not fill the default executor, where the
    alignment runs."""

    def __init__(self) -> None:
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="snapshot")
        self._encoded: dict[int, bytes] = {}

    async def jpeg(self, frame: Any) -> bytes:
        def encode() -> bytes:
            if frame.seq not in self._encoded:  # those queued behind the first reuse it
                ok, data = cv2.imencode(".jpg", frame.bgr(), [cv2.IMWRITE_JPEG_QUALITY, 90])
                self._encoded.clear()
                self._encoded[frame.seq] = data.tobytes()
            return self._encoded[frame.seq]

        return await asyncio.get_running_loop().run_in_executor(self._executor, encode)

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


@router.get("/api/status", summary="Cameras, stitching, viewers, model, uptime")
async def status(svc: Svc) -> dict[str, Any]:
    return svc.status()


@probes.get("/api/health", summary="200 while frames are being produced, else 503")
async def health(svc: Svc) -> JSONResponse:
    ok, problems = svc.health()
    return JSONResponse({"ok": ok, "problems": problems}, status_code=200 if ok else 503)


@probes.get("/api/clock", summary="Server time in ms (the page's latency probe syncs on it)")
async def clock() -> dict[str, float]:
    return {"ms": time.time() * 1000.0}


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def prometheus(svc: Svc) -> Response:
    return Response(svc.metrics.render(), media_type=CONTENT_TYPE)


@router.get(
    "/api/snapshot.jpg",
    summary="The newest FDF frame as JPEG",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}},
        401: {"description": "watching needs the token (view_requires_token)"},
        503: {"description": "no frame yet"},
    },
)
async def snapshot(svc: Svc) -> Response:
    frame = svc.hub.latest
    if frame is None:
        raise HTTPException(503, "no frame has been stitched yet")
    data = await svc.snapshots.jpeg(frame)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})
