"""The service's settings: pydantic-settings from ``TELESTITCH_*`` environment variables, an
optional TOML or JSON config file, and command-line overrides (highest priority first: command
line, environment, config file, defaults).

A wrong setting fails at start with :class:`SettingsError`, whose message names the field and
the environment variable that sets it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    Field,
    SecretStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from .camera_uri import CameraSpec, parse_camera_uri
from .config_file import ConfigFileSource, SettingsError, config_data, read_config_file

ENV_PREFIX = "TELESTITCH_"


class IceServer(BaseModel):
    """A STUN or TURN server for remote operators (a LAN needs none)."""

    model_config = {"extra": "forbid"}

    urls: list[str] | str = Field(description="stun:HOST:PORT or turn:HOST:PORT?transport=udp")
    username: str | None = None
    credential: str | None = None

    @field_validator("urls")
    @classmethod
    def _check_urls(cls, value: list[str] | str) -> list[str] | str:
        for url in [value] if isinstance(value, str) else value:
            if not url.startswith(("stun:", "stuns:", "turn:", "turns:")):
                raise ValueError(f"ICE server URL {url!r} must start with stun:, turn: or turns:")
        return value


class Settings(BaseSettings):
    """Everything the live service can be told. Environment: ``TELESTITCH_<NAME>`` (lists and
    objects as JSON); config file: the same names as keys (TOML or JSON)."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        extra="forbid",
        validate_default=True,
        case_sensitive=False,
    )

    # Cameras
    ff: str = Field(
        "demo",
        description="The forward-facing wide-angle camera: v4l2:/dev/videoN, rtsp://..., "
        "file:PATH or demo (the embedded simulated robot)",
    )
    df: str = Field("demo", description="The downward-facing fisheye camera, as for ff")
    width: int = Field(1280, ge=64, le=4096, description="Capture width asked of V4L2 cameras")
    height: int = Field(720, ge=48, le=4096, description="Capture height asked of V4L2 cameras")
    fps: int = Field(30, ge=1, le=120, description="Capture frame rate (V4L2, demo)")
    v4l2_format: str = Field(
        "mjpeg", description="V4L2 input pixel format (mjpeg, yuyv422, ...; empty = driver's)"
    )
    demo_size: tuple[int, int] = Field(
        (640, 480), description="Width and height of the demo cameras' frames"
    )
    reconnect_min_s: float = Field(0.2, gt=0, description="First reconnection delay")
    reconnect_max_s: float = Field(1.0, gt=0, description="Longest reconnection delay (backoff)")
    read_timeout_s: float = Field(
        3.0, gt=0, description="A camera that delivers no frame for this long is reopened"
    )
    stale_after_s: float = Field(
        0.5,
        gt=0,
        description="A camera whose newest frame is older than this is treated as down "
        "(the stream goes on with the other camera)",
    )

    # Stitching
    process_width: int = Field(
        640,
        ge=0,
        le=1920,
        description="Width the frames are decoded to, aligned and stitched at (height keeps "
        "the aspect; MJPEG cameras are decoded at 1/2 to 1/8 of their size where that is still "
        "as wide); 0 keeps the camera size",
    )
    align_idle: bool = Field(
        True,
        description="Run the alignment process under Linux's SCHED_IDLE policy: it gets a "
        "core only when the stream leaves one idle, where a niced process still competes "
        "(elsewhere, and when false, align_nice alone)",
    )
    align_idle_timeout_s: float = Field(
        20.0,
        gt=0,
        le=600,
        description="A realignment whose SCHED_IDLE process gets under a tenth of a core for "
        "this long (or that does not start within it) is started again niced (align_nice), "
        "and the alignment stays niced: the stream leaves no core idle",
    )
    align_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="How much lower the alignment process's CPU priority is than the "
        "stream's (nice): a realignment takes what the stream leaves",
    )
    align_threads: int = Field(
        1,
        ge=1,
        le=64,
        description="Threads of the alignment process (OpenCV, OpenBLAS): 1 leaves the other "
        "cores to the stream",
    )
    output_max_width: int = Field(
        1280, ge=64, le=3840, description="Largest FDF video width (the canvas is scaled down)"
    )
    output_max_height: int = Field(
        720,
        ge=64,
        le=3840,
        description="Largest FDF video height (720: a tablet's screen height; every viewer's "
        "encoder and browser pay for each pixel)",
    )
    latency_probe: bool = Field(
        False,
        description="Stamp each frame's capture time as a small code in its top-left corner "
        "so that the page can show the capture-to-display latency",
    )

    # WebRTC
    codecs: list[Literal["VP8", "H264"]] = Field(
        ["VP8", "H264"], min_length=1, description="Video codecs offered, in preference order"
    )
    bitrate: int = Field(
        2_500_000,
        ge=100_000,
        le=50_000_000,
        description="Start video bitrate of each codec's encoder (bit/s)",
    )
    max_bitrate: int = Field(
        6_000_000, ge=100_000, le=50_000_000, description="Largest video bitrate (bit/s)"
    )
    h264_preset: Literal[
        "ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow"
    ] = Field(
        "superfast",
        description="x264 preset of the H.264 encoder (one for all the viewers that chose "
        "H.264); slower presets cost more CPU per frame (medium about 4-5x superfast)",
    )
    zero_playout_delay: bool = Field(
        True,
        description="Ask the browser to show each frame as soon as it is decoded (RTP "
        "playout-delay extension, min = max = 0: no jitter buffer, so less latency); "
        "false leaves the browser's adaptive jitter buffer, smoother on a lossy network",
    )
    ice_servers: list[IceServer] = Field(
        [], description='STUN/TURN servers for remote operators, e.g. [{"urls": "stun:HOST:3478"}]'
    )
    ice_host_addresses: list[str] = Field(
        [],
        description="Only offer these local addresses as ICE host candidates (empty: all "
        "interfaces but loopback; 127.0.0.1 for a browser on the same machine)",
    )
    # Remote operators (TURN), TLS and an SFU
    ice_transport_policy: Literal["all", "relay"] = Field(
        "all",
        description="ICE candidates used, by the service and the pages alike: all, or relay "
        "(only through the TURN server: nothing of either side's own addresses is tried)",
    )
    turn_urls: list[str] = Field(
        [],
        description="TURN servers whose credentials the service makes from turn_secret, "
        'e.g. ["turn:turn.example.org:3478"]: used by the service and handed, with '
        "fresh credentials, only to pages allowed to watch",
    )
    turn_secret: SecretStr | None = Field(
        None,
        description="The TURN server's shared secret (coturn: use-auth-secret, "
        "static-auth-secret): credentials are made from it as the TURN REST API says",
    )
    turn_ttl_s: int = Field(
        86400,
        ge=60,
        le=7 * 86400,
        description="How long a TURN credential is valid (s); a page gets new ones each "
        "time it connects",
    )
    tls_cert: Path | None = Field(
        None, description="Certificate chain (PEM) to serve HTTPS and WSS with; needs tls_key"
    )
    tls_key: Path | None = Field(None, description="Private key (PEM) of tls_cert")
    sfu_rtp: str | None = Field(
        None,
        description="HOST:PORT of an SFU's RTP input (a Janus streaming mountpoint's video "
        "port): the FDF video is sent there once, for audiences larger than the uplink serves",
    )
    sfu_codec: Literal["VP8", "H264"] = Field(
        "VP8", description="Codec of the stream sent to the SFU (as its mountpoint expects)"
    )
    sfu_payload_type: int = Field(
        96, ge=96, le=127, description="RTP payload type of the SFU stream (the mountpoint's)"
    )

    # Audio, and the operator's face on the robot
    mic: str = Field(
        "demo",
        description="The robot's microphone, sent as Opus to every page: none, demo (a short "
        "synthetic chime every 2 s), alsa:DEVICE (e.g. alsa:default, alsa:hw:1,0), "
        "pulse:SOURCE or file:PATH (a WAV, looped)",
    )
    speaker: str = Field(
        "none",
        description="Where the driver's voice plays: none, alsa:DEVICE, pulse:SINK or "
        "file:PATH (written as a 48 kHz mono WAV, silence where nobody spoke)",
    )
    duck_db: float = Field(
        15.0,
        ge=0,
        le=60,
        description="How far the microphone is turned down (dB) while the driver's voice "
        "plays, so that the robot, which has no echo canceller, does not send it back",
    )
    duck_threshold_dbfs: float = Field(
        -45.0,
        ge=-100,
        le=0,
        description="The driver's voice ducks the microphone while its level (RMS of each "
        "20 ms frame, dBFS) is at least this",
    )

    # Teleoperation
    driver: Literal["sim", "rosbridge"] = Field(
        "sim",
        description="Robot driver: sim (a simulated robot; the demo cameras follow it) or "
        "rosbridge (geometry_msgs/Twist through a rosbridge websocket)",
    )
    token: SecretStr | None = Field(
        None,
        description="Token an operator needs to drive, re-aim (PUT /api/ground) or realign: "
        "sent in the X-Telestitch-Token header or the control socket's first message, never "
        "in a URL (the page takes it once from #token= and keeps it in localStorage); unset: "
        "anyone who can open the page drives, and the server warns at start",
    )
    view_requires_token: bool = Field(
        False,
        description="Every read needs the token too: video, snapshot, status, metrics, ground, "
        "ICE servers, control socket (default: anyone may watch; /api/health and /api/clock "
        "stay open)",
    )
    allowed_origins: list[str] = Field(
        [],
        description="Web origins besides the server's own allowed to open the control "
        'websocket and to make changes, e.g. ["https://robots.example.org"]',
    )
    allowed_hosts: list[str] = Field(
        [],
        description="Host names the server answers to (the Host header; closes DNS "
        "rebinding); besides these, localhost, this machine's names and any IP address are "
        'always accepted; "*" accepts any (behind a proxy that checks it)',
    )
    max_peers: int = Field(16, ge=1, le=1000, description="WebRTC viewers at once, in all")
    max_peers_per_address: int = Field(
        4, ge=1, le=1000, description="WebRTC viewers at once from one client address"
    )
    max_sockets: int = Field(64, ge=1, le=10000, description="Control sockets open at once")
    max_sockets_per_address: int = Field(
        8, ge=1, le=10000, description="Control sockets open at once from one client address"
    )
    offers_per_s: float = Field(
        1.0, gt=0, le=100, description="WebRTC offers per second one address may make (burst 4)"
    )
    max_linear: float = Field(0.5, gt=0, le=5, description="Largest forward speed (m/s)")
    max_angular: float = Field(1.2, gt=0, le=10, description="Largest turn rate (rad/s)")
    max_linear_accel: float = Field(
        1.0, gt=0, le=20, description="Largest forward acceleration (m/s^2)"
    )
    max_angular_accel: float = Field(
        3.0, gt=0, le=50, description="Largest turn acceleration (rad/s^2)"
    )
    deadman_s: float = Field(
        0.3,
        gt=0,
        le=5,
        description="A drive lasts this long unless another renews it, and a driver silent "
        "this long loses motion (heartbeats keep control and tap-to-go goals, not a drive)",
    )
    max_frame_age_s: float = Field(
        0.5,
        gt=0,
        le=10,
        description="Driving is refused (and the robot stopped) when the newest video frame "
        "is older than this: the operator would be driving blind",
    )
    max_goal_m: float = Field(
        5.0, gt=0, le=50, description="Farthest floor point tap-to-go drives to (m)"
    )
    rosbridge_url: str = Field(
        "ws://127.0.0.1:9090", description="The rosbridge websocket (driver rosbridge)"
    )
    rosbridge_topic: str = Field(
        "/cmd_vel", description="The geometry_msgs/Twist topic to publish (driver rosbridge)"
    )

    # Service
    host: str = Field("0.0.0.0", description="Address the HTTP server listens on")
    port: int = Field(8080, ge=1, le=65535, description="HTTP port")
    state_dir: Path = Field(
        Path("~/.local/state/telestitch"),
        description="Where the alignment model and other state are kept",
    )
    web_dir: Path | None = Field(
        None, description="Static files to serve (default: the web/ pages)"
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field(
        "info", description="Log level of the service"
    )

    @field_validator("ff", "df")
    @classmethod
    def _check_camera(cls, value: str) -> str:
        parse_camera_uri(value)
        return value.strip()

    @field_validator("mic", "speaker")
    @classmethod
    def _check_audio(cls, value: str, info: ValidationInfo) -> str:
        from .audio import parse_audio_uri

        return parse_audio_uri(value, info.field_name).uri

    @field_validator("token", mode="before")
    @classmethod
    def _empty_token(cls, value: Any) -> Any:
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("rosbridge_url")
    @classmethod
    def _check_rosbridge(cls, value: str) -> str:
        if not value.startswith(("ws://", "wss://")):
            raise ValueError(f"{value!r} is not a websocket URL (ws://HOST:PORT)")
        return value

    @field_validator("rosbridge_topic")
    @classmethod
    def _check_topic(cls, value: str) -> str:
        if not value.startswith("/") or any(c.isspace() for c in value):
            raise ValueError(f"{value!r} is not a ROS topic name like /cmd_vel")
        return value

    @field_validator("state_dir")
    @classmethod
    def _expand(cls, value: Path) -> Path:
        return value.expanduser()

    @model_validator(mode="after")
    def _check_bitrates(self) -> Settings:
        if self.max_bitrate < self.bitrate:
            raise ValueError(f"max_bitrate ({self.max_bitrate}) is below bitrate ({self.bitrate})")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s is below reconnect_min_s")
        return self

    @property
    def cameras(self) -> dict[str, CameraSpec]:
        return {"ff": parse_camera_uri(self.ff), "df": parse_camera_uri(self.df)}

    @property
    def output_max(self) -> tuple[int, int]:
        """(width, height) the FDF video is scaled down to fit."""
        return self.output_max_width, self.output_max_height

    @property
    def demo(self) -> bool:
        return any(spec.kind == "demo" for spec in self.cameras.values())

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, ConfigFileSource(settings_cls))

    @field_validator("turn_urls")
    @classmethod
    def _check_turn_urls(cls, value: list[str]) -> list[str]:
        for url in value:
            if not url.startswith(("turn:", "turns:")):
                raise ValueError(f"TURN URL {url!r} must start with turn: or turns:")
        return value

    @field_validator("sfu_rtp")
    @classmethod
    def _check_sfu(cls, value: str | None) -> str | None:
        if value is None or not value.strip():
            return None
        from .sfu import rtp_target

        rtp_target(value)
        return value.strip()

    @model_validator(mode="after")
    def _check_network(self) -> Settings:
        from .tls import check_tls
        from .turn import check_turn

        check_turn(self)
        check_tls(self.tls_cert, self.tls_key)
        return self


def _describe(error: dict[str, Any], from_file: set[str]) -> str:
    loc = [str(p) for p in error.get("loc", ())]
    msg = str(error.get("msg", "invalid")).removeprefix("Value error, ")
    if not loc:
        return f"invalid settings: {msg}"
    field = loc[0]
    if error.get("type") == "extra_forbidden":
        return f"unknown setting {field!r}"
    name = ".".join(loc)
    where = "config file" if field in from_file else f"env {ENV_PREFIX}{field.upper()}"
    value = error.get("input")
    shown = "" if isinstance(value, dict | list) or value is None else f" (got {value!r})"
    return f"invalid setting {name} ({where}): {msg}{shown}"


def load_settings(config_file: str | Path | None = None, **overrides: Any) -> Settings:
    """Settings from overrides, environment and ``config_file`` (or ``TELESTITCH_CONFIG``);
    :class:`SettingsError` naming every wrong field."""
    config_file = config_file or os.environ.get(f"{ENV_PREFIX}CONFIG") or None
    data = read_config_file(config_file) if config_file else {}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    token = config_data.set(data)
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        lines = [_describe(e, set(data) - set(overrides)) for e in exc.errors()]
        raise SettingsError("; ".join(lines)) from None
    finally:
        config_data.reset(token)
