"""The HTTP routes, one router per area. Each endpoint gets the running service through
``Depends(service)`` and declares who may call it: ``Depends(operator)`` for a change (the
token, when one is set), ``Depends(viewer)`` for watching (the token under
``view_requires_token``). The rules that must come before a body is read (Host, body size,
origin, content type) are the guard middleware's (``server.control.access``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Security
from fastapi.security import APIKeyHeader
from starlette.requests import HTTPConnection

from ..control.access import TOKEN_HEADER, AccessGuard, client_address
from ..service import Service

_operator_token = APIKeyHeader(
    name=TOKEN_HEADER,
    scheme_name="operator",
    description="The robot's token (settings: token): every change needs it.",
    auto_error=False,
)
_viewer_token = APIKeyHeader(
    name=TOKEN_HEADER,
    scheme_name="viewer",
    description="The robot's token, needed to watch only with view_requires_token.",
    auto_error=False,
)


def service(connection: HTTPConnection) -> Service:
    """The service the app runs (``app.state.service``)."""
    return connection.app.state.service


Svc = Annotated[Service, Depends(service)]


def _guard(svc: Service) -> AccessGuard:
    return svc.teleop.hub.guard


def operator(
    connection: HTTPConnection, svc: Svc, token: Annotated[str | None, Security(_operator_token)]
) -> None:
    """A change: :class:`~server.control.access.Refused` without the token (when one is set)."""
    _guard(svc).verify(token, client_address(connection.scope))


def viewer(
    connection: HTTPConnection, svc: Svc, token: Annotated[str | None, Security(_viewer_token)]
) -> None:
    """Watching: open, but for ``view_requires_token``."""
    if svc.settings.view_requires_token:
        _guard(svc).verify(token, client_address(connection.scope))
