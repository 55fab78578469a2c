"""Re-estimating the alignment from live frames: a job started by POST, read by GET."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException
from pydantic import BaseModel, Field

from ..alignment import MAX_REALIGN_FRAMES, MAX_REALIGN_SECONDS, AlignmentBusy
from . import Svc, operator, viewer

router = APIRouter()


class RealignRequest(BaseModel):
    """What a realignment is estimated from: ``frames`` frame pairs taken over ``seconds``
    (e.g. along a short drive: the cameras are rigid, so every pair obeys one warp and
    together they cover texture that one frame lacks)."""

    frames: int = Field(1, ge=1, le=MAX_REALIGN_FRAMES, description="frame pairs to align on")
    seconds: float = Field(
        0.0, ge=0.0, le=MAX_REALIGN_SECONDS, description="time over which they are taken (s)"
    )


class JobRef(BaseModel):
    id: str
    state: str
    url: str


@router.post(
    "/api/realign",
    status_code=202,
    summary="Re-estimate the alignment from live frames (202 + job id)",
    response_model=JobRef,
    dependencies=[Depends(operator)],
    responses={
        401: {"description": "the token is missing or wrong"},
        403: {"description": "not from the robot's own page"},
        409: {"description": "a realignment is running"},
    },
)
async def realign(svc: Svc, request: RealignRequest | None = None) -> JobRef:
    request = request or RealignRequest()
    try:
        job = svc.alignment.realign(frames=request.frames, seconds=request.seconds)
    except AlignmentBusy as busy:
        raise HTTPException(
            409, {"reason": str(busy), "id": busy.job.id, "url": f"/api/realign/{busy.job.id}"}
        ) from None
    return JobRef(id=job.id, state=job.state, url=f"/api/realign/{job.id}")


@router.get(
    "/api/realign/{job_id}", summary="A realignment job's state", dependencies=[Depends(viewer)]
)
async def realign_state(job_id: str, svc: Svc) -> dict[str, Any]:
    job = svc.alignment.jobs.get(job_id)
    if job is None:
        raise HTTPException(404, f"no realignment job {job_id!r}")
    return job.as_dict()
