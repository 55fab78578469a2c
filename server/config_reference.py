"""The configuration reference of the README, generated from :class:`server.settings.Settings`
at run time (every field: name, environment variable, type, default, description and limits).

    python -m server.config_reference                    # print the reference
    python -m server.config_reference --write README.md  # replace the README's block
    python -m server.config_reference --check README.md  # exit 1 if the block is stale

The block lies between ``<!-- config-reference:start -->`` and ``<!-- config-reference:end -->``.
"""

from __future__ import annotations

import argparse
import enum
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any

import annotated_types
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

START = "<!-- config-reference:start -->"
END = "<!-- config-reference:end -->"
COMMAND = "python -m server.config_reference --write README.md"


def type_name(annotation: Any) -> str:
    """A reader's name for a field's type: ``int``, ``list of VP8 / H264``, ``path or none``."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if annotation is type(None):
        return "none"
    if origin is typing.Literal:
        return " / ".join(str(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(type_name(a) for a in args)
    if origin is typing.Annotated:
        return type_name(args[0])
    if origin in (list, set, frozenset) or (origin is tuple and len(args) == 2 and args[1] is ...):
        return f"list of {type_name(args[0])}"
    if origin is tuple:
        return "[" + ", ".join(type_name(a) for a in args) + "]"
    if origin is dict:
        return f"object of {type_name(args[0])}: {type_name(args[1])}"
    if isinstance(annotation, type):
        return _class_name(annotation)
    return str(annotation).replace("typing.", "")


def _class_name(annotation: type) -> str:
    if issubclass(annotation, BaseModel):
        return f"{annotation.__name__} {{{', '.join(annotation.model_fields)}}}"
    if issubclass(annotation, enum.Enum):
        return " / ".join(str(m.value) for m in annotation)
    if issubclass(annotation, Path):
        return "path"
    if annotation.__name__.startswith("Secret"):
        return "secret string"
    return {"str": "string", "bool": "bool"}.get(annotation.__name__, annotation.__name__)


def _jsonable(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(exclude_none=True)
    if isinstance(value, list | tuple | set | frozenset):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    return value


def default_text(field: FieldInfo) -> str:
    """The default as it would be written in the environment (lists and objects as JSON)."""
    if field.is_required():
        return "(required)"
    value = field.get_default(call_default_factory=True)
    if value is None or value is PydanticUndefined:
        return "(none)"
    if hasattr(value, "get_secret_value"):
        return "(set)" if value.get_secret_value() else '""'
    value = _jsonable(value)
    if isinstance(value, str):
        return value if value else '""'
    return json.dumps(value, separators=(",", ":"))


_LIMITS = (
    (annotated_types.Ge, "ge", ">= {}"),
    (annotated_types.Gt, "gt", "> {}"),
    (annotated_types.Le, "le", "<= {}"),
    (annotated_types.Lt, "lt", "< {}"),
    (annotated_types.MinLen, "min_length", "length >= {}"),
    (annotated_types.MaxLen, "max_length", "length <= {}"),
)


def limits_text(field: FieldInfo) -> str:
    """The field's numeric and length limits, e.g. ``>= 64, <= 4096``."""
    found = []
    for meta in field.metadata:
        for cls, attr, fmt in _LIMITS:
            if isinstance(meta, cls):
                found.append(fmt.format(getattr(meta, attr)))
    return ", ".join(found)


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _code(text: str) -> str:
    text = _cell(text)
    return f"`` {text} ``" if "`" in text else f"`{text}`"


def rows(settings_cls: type[BaseModel] | None = None) -> list[dict[str, str]]:
    """One row per field of the settings class, in declaration order (the type column
    carries the field's limits)."""
    if settings_cls is None:
        from .settings import Settings as settings_cls
    prefix = settings_cls.model_config.get("env_prefix", "")
    out = []
    for name, field in settings_cls.model_fields.items():
        kind, limits = type_name(field.annotation), limits_text(field)
        out.append(
            {
                "field": name,
                "env": f"{prefix}{name}".upper(),
                "type": f"{kind}, {limits}" if limits else kind,
                "default": default_text(field),
                "description": field.description or "",
            }
        )
    return out


def render(settings_cls: type[BaseModel] | None = None) -> str:
    """The Markdown block (without the markers)."""
    lines = [
        f"<!-- generated by `{COMMAND}` from server/settings.py: do not edit by hand -->",
        "",
        "| field | environment variable | type | default | description |",
        "| --- | --- | --- | --- | --- |",
    ]
    for row in rows(settings_cls):
        lines.append(
            f"| `{row['field']}` | `{row['env']}` | {_cell(row['type'])} | "
            f"{_code(row['default'])} | {_cell(row['description'])} |"
        )
    return "\n".join(lines) + "\n"


def replace_block(text: str, block: str) -> str:
    """``text`` with the part between the markers replaced by ``block``; ValueError if the
    markers are missing or out of order."""
    start, end = text.find(START), text.find(END)
    if start < 0 or end < 0 or end < start:
        raise ValueError(f"the markers {START} and {END} are missing or out of order")
    head = text[: start + len(START)]
    return f"{head}\n{block}{text[end:]}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m server.config_reference",
        description="Generate the configuration reference from the Settings class.",
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--write", metavar="FILE", help="replace the block in FILE")
    mode.add_argument("--check", metavar="FILE", help="exit 1 if the block in FILE is stale")
    args = parser.parse_args(argv)
    block = render()
    path = Path(args.write or args.check or "")
    if not (args.write or args.check):
        sys.stdout.write(block)
        return 0
    text = path.read_text()
    try:
        fresh = replace_block(text, block)
    except ValueError as exc:
        print(f"{path}: {exc}", file=sys.stderr)
        return 1
    if args.check:
        if fresh != text:
            print(f"{path}: the configuration reference is stale; run: {COMMAND}", file=sys.stderr)
            return 1
        print(f"{path}: the configuration reference is up to date")
        return 0
    if fresh != text:
        path.write_text(fresh)
        print(f"{path}: configuration reference written ({len(rows())} settings)")
    else:
        print(f"{path}: configuration reference already up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
