"""``telestitch serve [--config FILE] [--host HOST] [--port PORT] [--check]``: run the live
service, or with ``--check`` only validate the settings and open each camera once."""

from __future__ import annotations

import argparse
import contextlib
import logging
import socket
import sys

from .settings import Settings, SettingsError, load_settings
from .tls import uvicorn_options


def settings_parser(
    sub: argparse._SubParsersAction, name: str, help: str, description: str
) -> argparse.ArgumentParser:
    """The sub-command ``name`` with the ``--config`` option of the commands that read the
    service's settings (``serve``, ``health``)."""
    p = sub.add_parser(name, help=help, description=description)
    p.add_argument("--config", metavar="FILE", help="TOML or JSON settings file")
    return p


def add_command(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = settings_parser(
        sub,
        "serve",
        "run the live service (WebRTC video, REST); the embedded demo by default",
        "Run the live service. Settings come from TELESTITCH_* environment variables, an "
        "optional TOML/JSON config file and these options.",
    )
    p.add_argument("--host", help="address to listen on (default 0.0.0.0)")
    p.add_argument("--port", type=int, help="HTTP port (default 8080)")
    p.add_argument(
        "--check",
        action="store_true",
        help="validate the settings (exit 2 naming a wrong one), open each camera once and "
        "print what was found (exit 1 on a problem), then exit without serving",
    )
    p.set_defaults(func=run)
    return p


def urls(settings: Settings) -> list[str]:
    """The addresses to open the page at (https with ``tls_cert``)."""
    host, port = settings.host, settings.port
    scheme = "https" if settings.tls_cert is not None else "http"
    if host in ("0.0.0.0", "::", ""):
        names = ["127.0.0.1"]
        with contextlib.suppress(OSError):
            names.append(socket.gethostname())
        return [f"{scheme}://{n}:{port}/" for n in names]
    if ":" in host:
        host = f"[{host}]"
    return [f"{scheme}://{host}:{port}/"]


def listening_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port), as uvicorn binds one (IPv6 when the host has a
    colon), bound before the service starts: a port in use is then a clear error, not a
    service that starts its cameras and stitching worker only to stop them again."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def run(args: argparse.Namespace) -> int:
    try:
        settings = load_settings(args.config, host=args.host, port=args.port)
    except SettingsError as exc:
        print(f"telestitch serve: {exc}", file=sys.stderr)
        return 2
    if args.check:
        from .check import run_check

        return run_check(settings, config_file=args.config)
    try:
        sock = listening_socket(settings.host, settings.port)
    except OSError as exc:
        print(
            f"telestitch serve: cannot listen on {settings.host}:{settings.port}: "
            f"{exc.strerror or exc} (another telestitch? --port or TELESTITCH_PORT picks "
            "another port)",
            file=sys.stderr,
        )
        return 1
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    import uvicorn

    from .app import create_app

    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        access_log=False,
        **uvicorn_options(settings.tls_cert, settings.tls_key),  # HTTPS and WSS
    )
    server = uvicorn.Server(config)
    cams = f"FF {settings.cameras['ff'].shown}, DF {settings.cameras['df'].shown}"
    print(f"telestitch: {cams}; open {' or '.join(urls(settings))}", flush=True)
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:  # uvicorn re-raises Ctrl+C after its graceful shutdown
        return 130
    return 0
