"""HTTPS and WSS served by the service itself (``tls_cert`` and ``tls_key``): a browser gives
a page its microphone, and a remote operator's traffic its privacy, only in a secure context.

The pair is loaded once when the settings are read, exactly as the server will load it, so
that a missing, unreadable or mismatched file stops the start with a message naming it,
instead of uvicorn's traceback once the cameras are already open.
"""

from __future__ import annotations

import ssl
from pathlib import Path
from typing import Any


def check_tls(cert: Path | None, key: Path | None) -> None:
    """Nothing without TLS, or when ``cert`` and ``key`` load as one pair; ValueError naming
    the setting and the file otherwise."""
    if cert is None and key is None:
        return
    if cert is None or key is None:
        given, missing = ("tls_cert", "tls_key") if key is None else ("tls_key", "tls_cert")
        raise ValueError(f"{given} is set but {missing} is not: HTTPS needs both")
    for name, path in (("tls_cert", cert), ("tls_key", key)):
        try:
            path.expanduser().read_bytes()
        except OSError as exc:
            raise ValueError(f"{name} {path}: cannot read it: {exc.strerror or exc}") from None
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(
            cert.expanduser(), key.expanduser()
        )
    except ssl.SSLError as exc:
        raise ValueError(
            f"tls_cert {cert} and tls_key {key} are not a PEM certificate and its key: "
            f"{exc.reason or exc}"
        ) from None


def uvicorn_options(cert: Path | None, key: Path | None) -> dict[str, Any]:
    """uvicorn's keyword arguments that make it serve HTTPS (and so WSS) with the pair."""
    if cert is None or key is None:
        return {}
    return {"ssl_certfile": str(cert.expanduser()), "ssl_keyfile": str(key.expanduser())}


def local_client_context(cert: Path | None) -> ssl.SSLContext | None:
    """The TLS context with which this machine's own checks (``telestitch health``) reach the
    service: it trusts exactly the served certificate ``cert`` (self-signed or the leaf of a
    chain), whatever names it holds, since the check dials 127.0.0.1. None without TLS."""
    if cert is None:
        return None
    context = ssl.create_default_context(cafile=str(cert.expanduser()))
    context.check_hostname = False
    context.verify_flags |= ssl.VERIFY_X509_PARTIAL_CHAIN
    return context
