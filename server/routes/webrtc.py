"""WebRTC signalling, for viewers: the ICE servers to use, and the browser's offer answered."""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field
from starlette.responses import Response

from .. import turn
from ..control.access import TOKEN_HEADER, client_address
from ..uplink import UplinkRequest
from ..webrtc import OfferError
from . import Svc, viewer


def malformed(errors: list[Any]) -> str:
    """What is wrong with a body that does not validate, as a person would say it."""
    first = errors[0]
    where = [str(part) for part in first.get("loc", ()) if part != "body"]
    if first.get("type") == "json_invalid":
        return "the body must be JSON with sdp and type"
    if not where:
        return "the body must be a JSON object with sdp and type"
    return f"{'.'.join(where)} must be {_expected(first)}"


def _expected(error: dict[str, Any]) -> str:
    if error.get("type") in ("string_type", "missing", "string_too_short"):
        return "a non-empty string"
    return f"valid: {error.get('msg')}"


class MalformedIs400(APIRoute):
    """A body that does not validate is a 400 saying what is wrong, not FastAPI's generic
    422 (FastAPI's docs: a custom APIRoute class)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handle = super().get_route_handler()

        async def handle_malformed(request: Request) -> Response:
            try:
                return await handle(request)
            except RequestValidationError as exc:
                raise HTTPException(400, malformed(list(exc.errors()))) from None

        return handle_malformed


router = APIRouter(dependencies=[Depends(viewer)], route_class=MalformedIs400)


class Offer(BaseModel):
    sdp: str = Field(min_length=1, description="The browser's SDP offer")
    type: str = Field("offer", description="Must be 'offer'")
    client: str | None = Field(
        None,
        max_length=32,
        description="The page's control connection (the id of /ws/control's hello): a page "
        "may send its voice and camera only as that connection, and only while it drives",
    )
    name: str | None = Field(
        None, max_length=40, description="The operator's name, shown on the robot's screen"
    )
    show: Literal["fdf", "face"] = Field(
        "fdf",
        description="fdf: the stitched video; face: the driver's camera (the robot's own "
        "screen, /robot)",
    )


class Uplink(BaseModel):
    talk: bool = Field(description="The server takes this page's voice (while it drives)")
    camera: bool = Field(description="The server takes this page's camera (while it drives)")
    why: str | None = Field(description="Why not, when it does not")


class Answer(BaseModel):
    sdp: str
    type: str
    viewer: str
    uplink: Uplink | None = None


@router.get(
    "/api/webrtc/config",
    summary="The ICE (STUN/TURN) servers the page should use, and its ICE transport policy",
)
async def webrtc_config(svc: Svc, response: Response) -> dict[str, Any]:
    """Only for pages allowed to watch (the router's ``viewer``): the TURN servers come with
    credentials minted for this page (``server.turn``), which must not be cached."""
    response.headers["Cache-Control"] = "no-store"
    return {
        "iceServers": turn.ice_servers(svc.settings, turn.PAGE),
        "iceTransportPolicy": svc.settings.ice_transport_policy,
    }


@router.post(
    "/api/webrtc/offer",
    summary="WebRTC signalling: the browser's SDP offer in, the answer out",
    response_model=Answer,
    responses={
        400: {"description": "malformed offer (the reason is given)"},
        401: {"description": "watching needs the token (view_requires_token)"},
        429: {"description": "too many offers from this address"},
        503: {"description": "as many viewers as allowed are connected"},
    },
)
async def offer(offer: Offer, request: Request, svc: Svc) -> Answer:
    page = UplinkRequest(offer.client, offer.name, request.headers.get(TOKEN_HEADER), offer.show)
    try:
        answer = await svc.webrtc.answer(offer.sdp, offer.type, client_address(request.scope), page)
    except OfferError as exc:
        raise HTTPException(400, str(exc)) from None
    return Answer(**answer)
