"""Load a TOML file into a pydantic model; every error names the file, the key, the value and what was expected."""

from __future__ import annotations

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


def describe_errors(exc: ValidationError) -> list[str]:
    """One line per problem: key, bad value and what was expected."""
    lines = []
    for err in exc.errors():
        key = ".".join(str(part) for part in err["loc"]) or "<file>"
        kind = err["type"]
        if kind == "extra_forbidden":
            lines.append(f"key '{key}': unknown key (value {err.get('input')!r}); check the spelling")
        elif kind == "missing":
            lines.append(f"key '{key}': missing; this key is required")
        else:
            lines.append(f"key '{key}': bad value {err.get('input')!r}: expected {err['msg'].lower()}")
    return lines


def parse_config(data: dict[str, Any], model: type[ModelT], source: str) -> ModelT:
    """Validate already-parsed TOML data against a model."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, describe_errors(exc)) from None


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
