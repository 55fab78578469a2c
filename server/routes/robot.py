"""The robot's own screen (``/robot``): who drives, and whether their camera is on."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends

from . import Svc, viewer

router = APIRouter(dependencies=[Depends(viewer)])


@router.get(
    "/api/face",
    summary="The driver's name as the robot's screen shows it (null: nobody is driving), "
    "and whether their camera is on",
)
async def face(svc: Svc) -> dict[str, Any]:
    return svc.uplink.face_status()
