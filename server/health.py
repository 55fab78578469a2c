"""``telestitch health [--config FILE] [--port PORT] [--url URL]``: ask a running service
whether it is producing frames (``GET /api/health``); exit 0 if it is, 1 if it is not or
cannot be reached, 2 for a wrong setting.

Docker's HEALTHCHECK runs it, so it finds the service the way ``serve`` does: from the
``TELESTITCH_*`` variables and the config file (``TELESTITCH_CONFIG`` or ``--config``).
"""

from __future__ import annotations

import argparse
import json
import sys
import urllib.error
import urllib.request

from .serve import settings_parser, urls
from .settings import SettingsError, load_settings
from .tls import local_client_context


def add_command(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = settings_parser(
        sub,
        "health",
        "check that a running service produces frames (exit 0) or not (exit 1)",
        "GET /api/health of a running service. Without --url the address comes from the same "
        "settings as `telestitch serve` (TELESTITCH_* variables, config file).",
    )
    p.add_argument("--port", type=int, help="HTTP port (default: the settings' port)")
    p.add_argument("--url", help="the service's base URL, e.g. http://robot:8080")
    p.add_argument(
        "--timeout", type=float, default=4.0, metavar="S", help="seconds to wait (default 4)"
    )
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    url, context = args.url, None
    if url is None:
        try:
            settings = load_settings(args.config, port=args.port)
        except SettingsError as exc:
            print(f"telestitch health: {exc}", file=sys.stderr)
            return 2
        url = urls(settings)[0]  # this machine's address of it, as `serve` prints it
        context = local_client_context(settings.tls_cert)
    url = url.rstrip("/") + "/api/health"
    # The standard library's client: the image installs no HTTP client for the service.
    try:
        with urllib.request.urlopen(url, timeout=args.timeout, context=context) as r:
            status, raw = r.status, r.read()
    except urllib.error.HTTPError as exc:  # 503: the body says why
        status, raw = exc.code, exc.read()
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", None) or exc
        print(f"telestitch health: cannot reach {url}: {reason}")
        return 1
    try:
        body = json.loads(raw)
    except ValueError:
        body = {}
    if not isinstance(body, dict):
        body = {}
    if status == 200 and body.get("ok"):
        print(f"ok: {url}")
        return 0
    problems = "; ".join(body.get("problems") or []) or f"HTTP {status}"
    print(f"unhealthy: {url}: {problems}")
    return 1
