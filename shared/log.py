"""One line per event on stderr: level, component, event and key=value fields (journald-friendly)."""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

_SAFE = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-:/+@")


def _quote(value: Any) -> str:
    text = str(value)
    if text and all(ch in _SAFE for ch in text):
        return text
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


class KeyValueFormatter(logging.Formatter):
    """Render a record as `level=info component=station.spool event=stored key=value ...`."""

    converter = time.gmtime  # type: ignore[assignment]  # with_time writes UTC, marked with Z

    def __init__(self, with_time: bool = False) -> None:
        super().__init__()
        self.with_time = with_time

    def format(self, record: logging.LogRecord) -> str:
        """Format one record as a single line."""
        parts = []
        if self.with_time:
            parts.append(f"time={self.formatTime(record, '%Y-%m-%dT%H:%M:%SZ')}")
        parts += [f"level={record.levelname.lower()}", f"component={record.name}",
                  f"event={_quote(record.getMessage())}"]
        fields: dict[str, Any] = getattr(record, "fields", {})
        parts += [f"{key}={_quote(value)}" for key, value in fields.items()]
        if record.exc_info:
            parts.append(f"error={_quote(self.formatException(record.exc_info))}")
        return " ".join(parts)


class EventLogger:
    """A logger whose calls take an event name and key=value fields."""

    def __init__(self, component: str) -> None:
        self._logger = logging.getLogger(component)

    def _log(self, level: int, event: str, fields: dict[str, Any], exc_info: bool = False) -> None:
        if self._logger.isEnabledFor(level):
            self._logger.log(level, event, extra={"fields": fields}, exc_info=exc_info, stacklevel=3)

    def debug(self, event: str, **fields: Any) -> None:
        """Log a debug event."""
        self._log(logging.DEBUG, event, fields)

    def info(self, event: str, **fields: Any) -> None:
        """Log an informational event."""
        self._log(logging.INFO, event, fields)

    def warning(self, event: str, **fields: Any) -> None:
        """Log a warning event."""
        self._log(logging.WARNING, event, fields)

    def error(self, event: str, exc_info: bool = False, **fields: Any) -> None:
        """Log an error event, optionally with the current exception."""
        self._log(logging.ERROR, event, fields, exc_info=exc_info)


def get_logger(component: str) -> EventLogger:
    """The event logger for a component, e.g. `station.spool`."""
    return EventLogger(component)


class StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """The stderr of setup time; once that stream is closed, the sys.stderr of the moment.

    A test runner closes the stream it captured with after each test, and every later line would fail with a
    'Logging error' traceback. The stream stays the one of setup while it is open: a Celery worker replaces
    sys.stderr by a proxy that logs what is written to it, and writing there would loop the lines away.
    """

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    def emit(self, record: logging.LogRecord) -> None:
        """Write the record, first moving to the current sys.stderr if the stream of setup was closed."""
        if getattr(self.stream, "closed", False):
            self.stream = sys.stderr
        super().emit(record)


def setup_logging(level: str = "info", with_time: bool = False) -> None:
    """Send every slopewatch log line to stderr in key=value form (call once per process)."""
    handler = StderrHandler()
    handler.setFormatter(KeyValueFormatter(with_time=with_time))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
