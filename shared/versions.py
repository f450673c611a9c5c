"""One check for the format_version of every file and message slopewatch reads."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from shared.errors import FormatError

FIELD = "format_version"


def check_version(version: Any, source: str, supported: int, *, field: str = FIELD) -> int:
    """The version as an int; FormatError when it is not a positive integer or newer than `supported`."""
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise FormatError(source, field, f"expected a positive integer, got {version!r}")
    if version > supported:
        raise FormatError(source, field,
                          f"version {version} is newer than this reader ({supported}): upgrade slopewatch")
    return version


def document_version(doc: Any, source: str, supported: int, *, default: int | None = None) -> int:
    """The format_version of a decoded JSON/TOML document (`default` when the field is absent and allowed)."""
    if not isinstance(doc, Mapping):
        raise FormatError(source, "<document>", "expected an object")
    if FIELD not in doc and default is not None:
        return default
    return check_version(doc.get(FIELD), source, supported)
