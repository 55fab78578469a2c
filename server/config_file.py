"""The settings' config file: TOML or JSON, read once by :func:`server.settings.load_settings`
and handed to pydantic-settings as one more source (between the environment and the
defaults), and the error every wrong setting is reported with."""

from __future__ import annotations

import json
import tomllib
from contextvars import ContextVar
from pathlib import Path
from typing import Any

from pydantic.fields import FieldInfo
from pydantic_settings import PydanticBaseSettingsSource


class SettingsError(ValueError):
    """A setting is wrong; the message names it."""


#: The config file's settings for the Settings() being built now (set by load_settings for
#: that call only, so that settings built elsewhere never see another call's file).
config_data: ContextVar[dict[str, Any] | None] = ContextVar("telestitch_config", default=None)


class ConfigFileSource(PydanticBaseSettingsSource):
    """The settings read from the config file given to :func:`load_settings`."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        data = config_data.get() or {}
        return data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(config_data.get() or {})


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The settings in a TOML (``.toml``) or JSON file; SettingsError if unreadable. A TOML
    file may keep them at top level or under a ``[telestitch]`` table."""
    path = Path(path).expanduser()
    try:
        text = path.read_text()
    except OSError as exc:
        raise SettingsError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise SettingsError(f"config file {path} is not valid: {exc}") from None
    if isinstance(data, dict) and isinstance(data.get("telestitch"), dict) and len(data) == 1:
        data = data["telestitch"]
    if not isinstance(data, dict):
        raise SettingsError(f"config file {path} must hold a table of settings")
    return data
