"""SNTP client against a local UDP responder with a known shift."""

from __future__ import annotations

import pytest

from station.clock import ClockWatch, SntpError, from_ntp, sntp_query, to_ntp
from station.sim.sntp_responder import SntpResponder


def test_ntp_timestamp_round_trip() -> None:
    assert from_ntp(*to_ntp(1_800_000_000.25)) == pytest.approx(1_800_000_000.25, abs=1e-6)


@pytest.mark.parametrize("shift_s", [0.0, 2.5, -30.0])
def test_offset_is_measured(shift_s: float) -> None:
    responder = SntpResponder(shift_s=shift_s)
    try:
        check = sntp_query("127.0.0.1", responder.port, timeout_s=2.0)
    finally:
        responder.close()
    # station minus server: a server ahead by +2.5 s means the station is 2.5 s behind
    assert check.offset_s == pytest.approx(-shift_s, abs=0.05)
    assert check.stratum == 2 and check.delay_s >= -0.01


def test_watch_reports_synced_only_within_tolerance() -> None:
    responder = SntpResponder(shift_s=2.0)
    try:
        watch = ClockWatch("127.0.0.1", responder.port, 2.0, tolerance_s=0.5)
        watch.check()
        assert not watch.state().synced and watch.state().offset_s == pytest.approx(-2.0, abs=0.05)
        responder.shift_s = 0.0
        watch.check()
        assert watch.state().synced
        responder.silent = True
        watch.timeout_s = 0.3
        watch.check()
        assert watch.last_error is not None and not watch.state().synced
    finally:
        responder.close()


def test_silent_server_raises() -> None:
    responder = SntpResponder(silent=True)
    try:
        with pytest.raises(SntpError):
            sntp_query("127.0.0.1", responder.port, timeout_s=0.3)
    finally:
        responder.close()
