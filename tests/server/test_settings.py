"""Settings: environment, config file, overrides; a wrong setting fails at start naming it."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from server.camera_uri import CameraSpec, parse_camera_uri
from server.settings import SettingsError, load_settings

from .harness import ROOT


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    import os

    for key in list(os.environ):
        if key.startswith("TELESTITCH_"):
            monkeypatch.delenv(key)


@pytest.mark.parametrize(
    ("uri", "spec"),
    [
        ("demo", CameraSpec("demo", "")),
        ("demo:room_a", CameraSpec("demo", "room_a")),
        ("v4l2:/dev/video0", CameraSpec("v4l2", "/dev/video0")),
        ("v4l2:///dev/video2", CameraSpec("v4l2", "/dev/video2")),
        ("rtsp://10.0.0.5:8554/cam", CameraSpec("rtsp", "rtsp://10.0.0.5:8554/cam")),
        ("rtsps://cam.local/stream", CameraSpec("rtsp", "rtsps://cam.local/stream")),
        ("file:clips/ff.mp4", CameraSpec("file", "clips/ff.mp4")),
        ("file:///data/ff.mp4", CameraSpec("file", "/data/ff.mp4")),
    ],
)
def test_camera_uris(uri, spec):
    assert parse_camera_uri(uri) == spec


@pytest.mark.parametrize(
    ("uri", "words"),
    [
        ("http://cam/stream", ["unknown camera URI", "'http'"]),
        ("usb0", ["unknown camera URI"]),
        ("", ["empty camera URI"]),
        ("v4l2:video0", ["/dev/video0"]),
        ("rtsp://", ["no host"]),
        ("rtsp://cam:99999/x", ["bad port"]),
        ("file:", ["names no file"]),
    ],
)
def test_bad_camera_uris(uri, words):
    with pytest.raises(ValueError) as info:
        parse_camera_uri(uri)
    for word in words:
        assert word in str(info.value)


def test_defaults_are_the_demo(tmp_path):
    s = load_settings(state_dir=tmp_path)
    assert s.ff == s.df == "demo" and s.demo
    assert s.port == 8080 and s.codecs == ["VP8", "H264"]


def test_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("TELESTITCH_FF", "rtsp://127.0.0.1:8554/ff")
    monkeypatch.setenv("TELESTITCH_DF", "v4l2:/dev/video2")
    monkeypatch.setenv("TELESTITCH_CODECS", '["H264"]')
    monkeypatch.setenv("TELESTITCH_ICE_SERVERS", '[{"urls": "stun:stun.example:3478"}]')
    monkeypatch.setenv("TELESTITCH_STATE_DIR", str(tmp_path))
    monkeypatch.setenv("TELESTITCH_SYSTEM_PACKAGES", "chromium")  # not a setting: ignored
    s = load_settings()
    assert s.cameras["ff"] == CameraSpec("rtsp", "rtsp://127.0.0.1:8554/ff")
    assert s.cameras["df"] == CameraSpec("v4l2", "/dev/video2")
    assert s.codecs == ["H264"]
    assert s.ice_servers[0].urls == "stun:stun.example:3478"
    assert s.state_dir == tmp_path


def test_config_files_and_priority(monkeypatch, tmp_path):
    toml = tmp_path / "telestitch.toml"
    toml.write_text('ff = "file:a.mp4"\ndf = "file:b.mp4"\nport = 9000\nfps = 15\n')
    s = load_settings(toml)
    assert (s.ff, s.df, s.port, s.fps) == ("file:a.mp4", "file:b.mp4", 9000, 15)
    # environment beats the file, the command line beats both
    monkeypatch.setenv("TELESTITCH_PORT", "9100")
    assert load_settings(toml).port == 9100
    assert load_settings(toml, port=9200).port == 9200
    js = tmp_path / "telestitch.json"
    js.write_text(json.dumps({"telestitch": {"bitrate": 1_000_000}}))
    assert load_settings(js).bitrate == 1_000_000
    monkeypatch.setenv("TELESTITCH_CONFIG", str(toml))
    assert load_settings().fps == 15


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"ff": "foo://x"}, ["ff", "TELESTITCH_FF", "unknown camera URI"]),
        ({"df": "v4l2:video0"}, ["df", "TELESTITCH_DF"]),
        ({"port": 0}, ["port", "TELESTITCH_PORT"]),
        ({"codecs": ["AV1"]}, ["codecs", "VP8"]),
        ({"fps": "fast"}, ["fps", "integer"]),
        ({"ice_servers": [{"urls": "http://x"}]}, ["ice_servers", "stun:"]),
        ({"bitrate": 2_000_000, "max_bitrate": 1_000_000}, ["max_bitrate"]),
    ],
)
def test_wrong_settings_name_the_field(kwargs, words):
    with pytest.raises(SettingsError) as info:
        load_settings(**kwargs)
    for word in words:
        assert word in str(info.value)


def test_wrong_config_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('ff = "rtsp://"\nbogus = 1\n')
    with pytest.raises(SettingsError) as info:
        load_settings(bad)
    text = str(info.value)
    assert "ff (config file)" in text and "unknown setting 'bogus'" in text
    with pytest.raises(SettingsError, match="cannot read config file"):
        load_settings(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("ff = \n")
    with pytest.raises(SettingsError, match="is not valid"):
        load_settings(broken)


def _serve(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    import os

    full = {k: v for k, v in os.environ.items() if not k.startswith("TELESTITCH_")}
    full.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "server", *args],
        cwd=ROOT,
        env=full,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_serve_refuses_a_wrong_setting_at_start(tmp_path):
    run = _serve(env={"TELESTITCH_DF": "webcam:0"})
    assert run.returncode == 2
    assert "TELESTITCH_DF" in run.stderr and "unknown camera URI 'webcam:0'" in run.stderr
    cfg = tmp_path / "c.toml"
    cfg.write_text('ff = "v4l2:/tmp/video0"\n')
    run = _serve("--config", str(cfg))
    assert run.returncode == 2 and "ff (config file)" in run.stderr


def test_serve_on_a_port_in_use_says_so_and_starts_nothing():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run = _serve("--host", "127.0.0.1", "--port", str(port))
    assert run.returncode == 1
    assert f"cannot listen on 127.0.0.1:{port}: Address already in use" in run.stderr
    assert "camera" not in run.stderr + run.stdout  # no camera opened only to be closed


def test_telestitch_serve_command(tmp_path):
    from server.cli import build_parser, main

    args = build_parser().parse_args(["serve", "--config", "x.toml", "--port", "9000"])
    assert (args.config, args.port, args.host) == ("x.toml", 9000, None)
    assert main(["serve", "--config", str(tmp_path / "missing.toml")]) == 2
