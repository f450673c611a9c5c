"""Log lines go to the sys.stderr of the moment they are logged, not the one logging was set up with."""

from __future__ import annotations

import io
import logging
import sys

import pytest

from shared.log import get_logger, setup_logging


def test_a_line_logged_after_stderr_was_replaced_goes_to_the_new_stream(monkeypatch: pytest.MonkeyPatch) -> None:
    root = logging.getLogger()
    saved_handlers, saved_level = root.handlers[:], root.level
    try:
        first = io.StringIO()
        monkeypatch.setattr(sys, "stderr", first)
        setup_logging("info")
        first.close()  # what a test runner does with its capture when the test ends
        second = io.StringIO()
        monkeypatch.setattr(sys, "stderr", second)
        get_logger("test.log").info("after_replacement", n=1)
        assert "event=after_replacement" in second.getvalue()
    finally:
        root.handlers[:] = saved_handlers
        root.setLevel(saved_level)
