"""Load a TOML file into a pydantic model; every error names the file, the key, the value and what was expected."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from shared.errors import SlopewatchError

ModelT = TypeVar("ModelT", bound=BaseModel)


class ConfigModel(BaseModel):
    """Base for every configuration section: unknown keys and inf/nan refused, values checked on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)


class ConfigError(SlopewatchError):
    """A configuration file could not be read or does not match its model."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = problems
        lines = "\n".join(f"  {p}" for p in problems)
        super().__init__(f"{path}: invalid configuration:\n{lines}")


def _file_key(loc: tuple[Any, ...], data: Any) -> str:
    """The dotted key as written in the file: a tagged union's tag (camera.gphoto2.iso) is not part of it."""
    parts, node = [], data
    for part in loc:
        if isinstance(node, dict) and part not in node and node.get("type") == part:
            continue  # pydantic's discriminator step, e.g. 'gphoto2' under [camera] type = "gphoto2"
        parts.append(str(part))
        node = node.get(part) if isinstance(node, dict) else node[part] if isinstance(node, list) and \
            isinstance(part, int) and 0 <= part < len(node) else None
    return ".".join(parts)


URL_PASSWORD = re.compile(r"(://[^:/@\s'\"]+:)[^@\s'\"]+@")


def hide_passwords(text: str) -> str:
    """URLs in a message with their passwords replaced by ***."""
    return URL_PASSWORD.sub(r"\1***@", text)


def describe_errors(exc: ValidationError, data: Any = None) -> list[str]:
    """One line per problem: key (as written in the file), bad value and what was expected."""
    lines = []
    for err in exc.errors():
        key = _file_key(tuple(err["loc"]), data) or "<file>"
        kind = err["type"]
        if kind == "extra_forbidden":
            lines.append(f"key '{key}': unknown key (value {err.get('input')!r}); check the spelling")
        elif kind == "missing":
            lines.append(f"key '{key}': missing; this key is required")
        else:
            lines.append(f"key '{key}': bad value {err.get('input')!r}: expected {err['msg'].lower()}")
    return [hide_passwords(line) for line in lines]


def parse_config(data: dict[str, Any], model: type[ModelT], source: str) -> ModelT:
    """Validate already-parsed TOML data against a model."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, describe_errors(exc, data)) from None


def load_config(path: str | Path, model: type[ModelT]) -> ModelT:
    """Read a TOML file and validate it against a model."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(str(path), [f"cannot read the file: {exc.strerror}"]) from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(str(path), ["not UTF-8 text"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), [f"not valid TOML: {exc}"]) from None
    return parse_config(data, model, str(path))
