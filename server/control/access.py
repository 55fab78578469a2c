"""Who may do what (docs/security.md): the token, the Host allow-list, the same-origin rule,
the backoff after wrong tokens, and the request-body cap, for HTTP and the control socket.

:class:`AccessGuard` holds the rules. :class:`GuardMiddleware` applies those that must come
before FastAPI reads a body, to every request, so that an endpoint added later is covered
without doing anything:

- any Host header that is not allowed: 403 (DNS rebinding: an attacker's name resolving to
  this robot);
- a body over ``MAX_BODY_BYTES``: 413, before it is read;
- every call that is not a read (anything but GET/HEAD/OPTIONS): same origin and JSON (never
  a form or ``text/plain``, which another site's page may POST without a preflight).

The token is each route's own declaration (``server.routes``: ``Depends(operator)`` for a
change, ``Depends(viewer)`` for watching, which needs it only with ``view_requires_token``).
The control socket checks its Origin, caps and token itself (``server/control/api.py``): a
browser cannot put a header on a websocket, so the token comes in its first message.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import math
import socket
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from starlette.datastructures import Headers
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ..settings import Settings

log = logging.getLogger(__name__)

TOKEN_HEADER = "x-telestitch-token"
#: The largest request body: an SDP offer is a few KiB (64 KiB at most), a ground plane less.
MAX_BODY_BYTES = 256 * 1024
READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
#: Wrong tokens from one address before it waits; then the wait doubles up to the maximum.
FREE_FAILURES = 3
FIRST_WAIT_S = 0.5
MAX_WAIT_S = 30.0
#: Addresses whose failures are remembered (the oldest are forgotten first).
TRACKED_ADDRESSES = 4096


class Refused(Exception):
    """A refused request: the HTTP ``status``, a ``code`` for the page and the reason."""

    def __init__(self, status: int, code: str, message: str, retry_after: float = 0.0) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.retry_after = retry_after

    def response(self) -> JSONResponse:
        headers = {}
        if self.retry_after:
            headers["Retry-After"] = str(math.ceil(self.retry_after))
        return JSONResponse(
            {"detail": str(self), "error": self.code}, self.status, headers=headers or None
        )


@dataclass
class _Failures:
    count: int = 0
    until: float = 0.0  # monotonic time before which this address may not try a token


class Backoff:
    """Wrong tokens per client address: each one is logged; after ``FREE_FAILURES`` the
    address waits ``FIRST_WAIT_S``, doubling up to ``MAX_WAIT_S``, before it may try again
    (even the right token waits: otherwise the guessing goes on). The right token clears it."""

    def __init__(self) -> None:
        self._seen: OrderedDict[str, _Failures] = OrderedDict()

    def wait(self, address: str, now: float) -> float:
        f = self._seen.get(address)
        return max(0.0, f.until - now) if f is not None else 0.0

    def failed(self, address: str, now: float) -> None:
        f = self._seen.pop(address, None) or _Failures()
        f.count += 1
        if f.count > FREE_FAILURES:
            f.until = now + min(MAX_WAIT_S, FIRST_WAIT_S * 2 ** (f.count - FREE_FAILURES - 1))
        self._seen[address] = f
        while len(self._seen) > TRACKED_ADDRESSES:
            self._seen.popitem(last=False)
        log.warning(
            "access: wrong token from %s (%d in a row%s)",
            address,
            f.count,
            f"; it waits {f.until - now:.1f} s" if f.until > now else "",
        )

    def succeeded(self, address: str) -> None:
        self._seen.pop(address, None)


def host_name(host: str | None) -> str:
    """The name in a Host header, lower case, without port or brackets."""
    if not host:
        return ""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def machine_names() -> set[str]:
    """localhost and this machine's own names, found without asking a DNS server."""
    names = {"localhost"}
    name = socket.gethostname().lower()
    if name:
        short = name.split(".", 1)[0]
        names |= {name, short, f"{short}.local"}
    return names


def is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


class AccessGuard:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        token = settings.token
        self._token = token.get_secret_value().encode() if token is not None else None
        self.hosts = machine_names() | {h.lower().rstrip(".") for h in settings.allowed_hosts}
        self.origins = set(settings.allowed_origins)
        self.backoff = Backoff()

    @property
    def token_required(self) -> bool:
        return self._token is not None

    # -- the token
    def verify(self, token: str | None, address: str) -> None:
        """Nothing when ``token`` may act (or no token is set); :class:`Refused` otherwise."""
        if self._token is None:
            return
        now = time.monotonic()
        wait = self.backoff.wait(address, now)
        if wait > 0:
            raise Refused(429, "backoff", f"too many wrong tokens: try again in {wait:.0f} s", wait)
        if not token:
            raise Refused(401, "unauthorized", "this needs the robot's token")
        if not hmac.compare_digest(token.encode(), self._token):
            self.backoff.failed(address, now)
            raise Refused(401, "unauthorized", "wrong token")
        self.backoff.succeeded(address)

    def token_ok(self, token: str | None, address: str) -> bool:
        try:
            self.verify(token, address)
        except Refused:
            return False
        return True

    # -- where the request comes from
    def host_allowed(self, host: str | None) -> bool:
        """An IP address cannot be rebound (only names are), so any is fine; a name must be
        this machine's or listed in ``allowed_hosts``."""
        if "*" in self.hosts:
            return True
        name = host_name(host).rstrip(".")
        return bool(name) and (name in self.hosts or name.endswith(".localhost") or is_ip(name))

    def origin_refusal(self, headers: Headers) -> str | None:
        """Why a request is not from this server's own pages (None when it is). A client
        without ``Origin`` and ``Sec-Fetch-Site`` is not a browser, so not a page another
        site could use against the robot."""
        origin = headers.get("origin")
        if origin is not None and origin in self.origins:
            return None
        if origin is not None:
            netloc = urlsplit(origin).netloc.lower()
            # The Host header was allow-listed: a page it served has that host as its origin.
            if not netloc or netloc != (headers.get("host") or "").lower():
                return f"origin {origin} is not this server's"
        site = headers.get("sec-fetch-site")
        if site is not None and site not in ("same-origin", "none"):
            return f"a {site} request"
        return None


def client_address(scope: Scope) -> str:
    client = scope.get("client")
    return client[0] if client else "unknown"


def _json_body(headers: Headers) -> bool:
    kind = headers.get("content-type", "").split(";", 1)[0].strip().lower()
    return kind == "application/json" or kind.endswith("+json")


class GuardMiddleware:
    """The rules of the module docstring, in front of the whole application."""

    def __init__(self, app: ASGIApp, guard: AccessGuard) -> None:
        self.app = app
        self.guard = guard

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        host = headers.get("host")
        if not self.guard.host_allowed(host):
            log.warning("access: refused Host %r from %s", host, client_address(scope))
            reason = f"this server does not answer to the host {host_name(host)!r}"
            return await self._refuse(scope, receive, send, Refused(403, "host", reason))
        if scope["type"] == "websocket":
            return await self.app(scope, receive, send)
        try:
            self._check(scope, headers)
            receive = await self._capped(scope, headers, receive)
        except Refused as refused:
            return await self._refuse(scope, receive, send, refused)
        await self.app(scope, receive, send)

    def _check(self, scope: Scope, headers: Headers) -> None:
        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            raise Refused(413, "too_large", f"the body is over {MAX_BODY_BYTES} bytes")
        if scope["method"] in READ_METHODS:
            return
        why = self.guard.origin_refusal(headers)
        if why is not None:
            raise Refused(403, "origin", f"refused: {why}; changes come from the robot's page")
        has_body = (length not in (None, "0")) or "transfer-encoding" in headers
        if (has_body or "content-type" in headers) and not _json_body(headers):
            raise Refused(415, "content_type", "the body must be JSON (application/json)")

    async def _capped(self, scope: Scope, headers: Headers, receive: Receive) -> Receive:
        """``receive`` for a body without ``Content-Length`` (chunked): read here, at most
        ``MAX_BODY_BYTES`` of it, and replayed to the application."""
        if "content-length" in headers or scope["method"] in READ_METHODS:
            return receive
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return receive
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > MAX_BODY_BYTES:
                raise Refused(413, "too_large", f"the body is over {MAX_BODY_BYTES} bytes")
            chunks.append(chunk)
            if not message.get("more_body"):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        return replay

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, refused: Refused) -> Any:
        if scope["type"] == "websocket":
            # Closed before it is accepted: the handshake is answered 403.
            return await send({"type": "websocket.close", "code": 4403, "reason": str(refused)})
        response = refused.response()
        if refused.code == "too_large":
            # Not one more byte read: close the connection rather than drain the body.
            response.headers["Connection"] = "close"
        await response(scope, receive, send)
