"""Camera URIs as the settings name them: ``v4l2:/dev/videoN``, ``rtsp://...``, ``file:PATH``
or ``demo[:RIG]``, parsed into a :class:`CameraSpec`, with RTSP passwords kept out of what is
shown."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal
from urllib.parse import urlsplit, urlunsplit

CAMERA_URI_HELP = "use v4l2:/dev/videoN, rtsp://HOST[:PORT]/PATH, file:PATH (a video file) or demo"


@dataclass(frozen=True)
class CameraSpec:
    """A parsed camera URI: ``kind`` is one of v4l2, rtsp, file, demo; ``target`` the device,
    URL, path or demo rig name ("" for the default rig)."""

    kind: Literal["v4l2", "rtsp", "file", "demo"]
    target: str

    @property
    def uri(self) -> str:
        if self.kind == "rtsp":
            return self.target
        return f"{self.kind}:{self.target}" if self.target else self.kind

    @property
    def shown(self) -> str:
        """The URI as status, logs and messages show it: an RTSP password hidden."""
        return shown_uri(self.uri)

    def hide(self, text: str) -> str:
        """``text`` (an error that may quote the URI, as FFmpeg's do) with the password hidden."""
        return text.replace(self.uri, self.shown)


def shown_uri(uri: str) -> str:
    """``uri`` with the password of an RTSP URL hidden."""
    parts = urlsplit(uri)
    if not parts.scheme.startswith("rtsp") or parts.password is None:
        return uri
    user, host = parts.netloc.rsplit("@", 1)
    return urlunsplit(parts._replace(netloc=f"{user.split(':', 1)[0]}:***@{host}"))


def _rtsp_spec(uri: str) -> CameraSpec:
    parts = urlsplit(uri)
    if not parts.hostname:
        raise ValueError(f"RTSP URI {uri!r} has no host: {CAMERA_URI_HELP}")
    try:
        parts.port  # noqa: B018 - raises ValueError on a bad port
    except ValueError as exc:
        raise ValueError(f"RTSP URI {uri!r} has a bad port: {exc}") from None
    return CameraSpec("rtsp", uri)


def _after_scheme(text: str) -> str:
    """What follows ``v4l2:`` or ``file:`` (and an optional ``//``)."""
    rest = text[5:]
    return rest[2:] if rest.startswith("//") else rest


def parse_camera_uri(uri: str) -> CameraSpec:
    """``v4l2:/dev/video0`` | ``rtsp://...`` | ``rtsps://...`` | ``file:clip.mp4`` | ``demo``
    (or ``demo:RIG``); ValueError naming what is wrong otherwise."""
    text = uri.strip()
    if not text:
        raise ValueError(f"empty camera URI: {CAMERA_URI_HELP}")
    lower = text.lower()
    if lower in ("demo", "demo:"):
        return CameraSpec("demo", "")
    if lower.startswith("demo:"):
        return CameraSpec("demo", text[5:])
    if lower.startswith(("rtsp://", "rtsps://")):
        return _rtsp_spec(text)
    if lower.startswith("v4l2:"):
        device = _after_scheme(text)
        if not device.startswith("/dev/"):
            raise ValueError(f"V4L2 URI {uri!r} must name a device like v4l2:/dev/video0")
        return CameraSpec("v4l2", device)
    if lower.startswith("file:"):
        path = _after_scheme(text)
        if not path:
            raise ValueError(f"file URI {uri!r} names no file: use file:PATH")
        return CameraSpec("file", path)
    scheme = text.split(":", 1)[0] if ":" in text else text
    raise ValueError(f"unknown camera URI {uri!r} (scheme {scheme!r}): {CAMERA_URI_HELP}")
