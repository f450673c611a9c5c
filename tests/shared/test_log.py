"""Log lines are single key=value lines with level and component."""

from __future__ import annotations

import logging

import pytest

from shared.log import KeyValueFormatter, get_logger


def test_event_line_has_level_component_and_fields(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    get_logger("station.spool").info("stored", capture_id="20260501T120000000Z-left-cam-0001", bytes=42,
                                      note='two words "quoted"\nnext')
    line = KeyValueFormatter().format(caplog.records[0])
    assert line.startswith("level=info component=station.spool event=stored ")
    assert "capture_id=20260501T120000000Z-left-cam-0001 bytes=42" in line
    assert 'note="two words \\"quoted\\"\\nnext"' in line
    assert "\n" not in line


def test_exceptions_stay_on_one_line(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    try:
        raise OSError("disk full")
    except OSError:
        get_logger("station.upload").error("failed", exc_info=True, attempt=3)
    line = KeyValueFormatter().format(caplog.records[0])
    assert "\n" not in line
    assert "OSError: disk full" in line
    assert "attempt=3" in line
