"""TURN credentials made from a shared secret, as the TURN REST API has it (coturn's
``use-auth-secret`` with ``static-auth-secret``): the username is ``"<expiry>:<name>"``, with
the expiry in Unix seconds, and the password ``base64(HMAC-SHA1(secret, username))``.

No credential is stored anywhere: the TURN server checks the HMAC with the same secret and
refuses a username whose expiry has passed, so a credential that leaks from a page is good
for ``turn_ttl_s`` at most, and the secret itself never leaves the robot. The pages get
theirs from ``GET /api/webrtc/config`` (which only pages allowed to watch may read) each time
they connect; the service mints its own the same way for every peer connection.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .settings import Settings

#: The ``<name>`` part of the usernames: which side a TURN server's log line is about.
PAGE = "telestitch-viewer"
ROBOT = "telestitch-robot"


def credentials(secret: str, ttl_s: int, name: str, now: float | None = None) -> tuple[str, str]:
    """(username, password) valid for ``ttl_s`` seconds from ``now``."""
    expiry = int(time.time() if now is None else now) + int(ttl_s)
    username = f"{expiry}:{name}"
    digest = hmac.new(secret.encode(), username.encode(), hashlib.sha1).digest()
    return username, base64.b64encode(digest).decode()


def ice_servers(settings: Settings, name: str) -> list[dict[str, Any]]:
    """The ICE servers for one peer connection, as the browser's ``RTCIceServer`` dicts: the
    ``ice_servers`` setting, then the ``turn_urls`` with fresh credentials for ``name``."""
    servers = [s.model_dump(exclude_none=True) for s in settings.ice_servers]
    if settings.turn_urls and settings.turn_secret is not None:
        secret = settings.turn_secret.get_secret_value()
        username, credential = credentials(secret, settings.turn_ttl_s, name)
        servers.append(
            {"urls": list(settings.turn_urls), "username": username, "credential": credential}
        )
    return servers


def _has_turn(settings: Settings) -> bool:
    static = (
        url
        for server in settings.ice_servers
        for url in ([server.urls] if isinstance(server.urls, str) else server.urls)
    )
    return bool(settings.turn_urls) or any(u.startswith(("turn:", "turns:")) for u in static)


def check_turn(settings: Settings) -> None:
    """ValueError naming what is missing: TURN URLs without the secret to sign for them (or
    the other way round), or relay-only ICE with no TURN server to relay through (no
    connection could ever be made)."""
    if settings.turn_urls and settings.turn_secret is None:
        raise ValueError("turn_urls are set but turn_secret is not: credentials need it")
    if settings.turn_secret is not None and not settings.turn_urls:
        raise ValueError("turn_secret is set but turn_urls are not: name the TURN server")
    if settings.ice_transport_policy == "relay" and not _has_turn(settings):
        raise ValueError(
            "ice_transport_policy is relay but no TURN server is set (turn_urls or a turn: "
            "URL in ice_servers): nothing could connect"
        )
