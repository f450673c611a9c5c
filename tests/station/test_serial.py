"""Sensor board and GSM modem over a real pty: protocol, garbage, bad checksums, silence."""

from __future__ import annotations

import pytest

from shared.wire import SensorReadings
from station.hardware.modem.base import ModemError, parse_cclk, parse_cops, parse_creg, parse_csq
from station.hardware.modem.serial import AtModem, LinkManager
from station.hardware.sensors.base import SensorError, format_line, parse_line
from station.hardware.sensors.serial import SerialSensorBoard
from station.sim.pty_device import ModemSim, SensorSim


def test_protocol_round_trip_and_refusals() -> None:
    readings = SensorReadings(battery_v=12.34, box_temperature_c=-5.5, camera_temperature_c=None,
                              humidity_pct=80.0)
    line = format_line(7, readings)
    assert line.startswith("$SW1,7,12.34,-5.50,,80.00*")
    assert parse_line(line) == (7, readings)
    with pytest.raises(SensorError, match="checksum"):
        parse_line(line.replace("12.34", "12.35"))
    with pytest.raises(SensorError, match="not a sensor line"):
        parse_line("\x00\xffgarbage")
    body = "SW1,1,500,1,1,1"
    from station.hardware.sensors.base import checksum

    assert parse_line(f"${body}*{checksum(body)}")[1].battery_v is None  # out of range -> no reading


def test_board_skips_garbage_and_reads() -> None:
    sim = SensorSim(garbage_lines=3)
    board = SerialSensorBoard(sim.port, timeout_s=2.0)
    try:
        status = board.read()
    finally:
        board.close()
        sim.close()
    assert status.ok and status.readings.battery_v == pytest.approx(12.6)
    assert status.readings.humidity_pct == pytest.approx(45.0)


@pytest.mark.parametrize("mode", ["silent", "bad_checksum"])
def test_board_silence_or_bad_checksum_gives_no_reading(mode: str) -> None:
    sim = SensorSim(silent=mode == "silent", bad_checksum=mode == "bad_checksum")
    board = SerialSensorBoard(sim.port, timeout_s=0.6)
    try:
        status = board.read()
        assert not status.ok and status.readings == SensorReadings() and board.lost
        sim.silent, sim.bad_checksum = False, False
        assert board.read().ok and not board.lost  # back after the fault clears
    finally:
        board.close()
        sim.close()


def test_at_parsers() -> None:
    assert parse_csq("+CSQ: 18,99") == (18, -77)
    assert parse_csq("+CSQ: 99,99") == (None, None)
    assert parse_creg("+CREG: 0,5") == "roaming"
    assert parse_cops('+COPS: 0,0,"Swisscom"') == "Swisscom"
    assert parse_cops("+COPS: 0") is None
    assert parse_cclk('+CCLK: "26/12/12,10:05:00+04"') == "26/12/12,10:05:00+04"
    with pytest.raises(ModemError):
        parse_csq("ERROR")


def test_modem_status_over_pty_with_echo_turned_off() -> None:
    sim = ModemSim(csq=21, operator="Salt")
    modem = AtModem(sim.port, timeout_s=2.0)
    try:
        status = modem.status()
        assert modem.reset()
    finally:
        modem.close()
        sim.close()
    assert status.ok and status.csq == 21 and status.rssi_dbm == -71
    assert status.registration == "home" and status.operator == "Salt"
    assert sim.echo is False and sim.resets == 1
    assert sim.device.received[:2] == ["AT", "ATE0"]


def test_silent_modem_is_reported_not_raised() -> None:
    sim = ModemSim(silent=True)
    modem = AtModem(sim.port, timeout_s=0.5)
    try:
        status = modem.status()
    finally:
        modem.close()
        sim.close()
    assert not status.ok and "no answer" in (status.error or "")


def test_link_manager_backs_off_and_resets_the_modem(tmp_path: object) -> None:
    sim = ModemSim()
    modem = AtModem(sim.port, timeout_s=1.0)
    link = LinkManager(modem, up=["false"], down=None, check=["false"], backoff_initial_s=10,
                       backoff_max_s=25, reset_after_failures=2)
    try:
        assert not link.ensure_up(now=0.0) and link.next_try == 10.0
        assert not link.ensure_up(now=5.0) and link.failures == 1   # still backing off: no new try
        assert not link.ensure_up(now=10.0) and link.next_try == 30.0 and sim.resets == 1
        assert not link.ensure_up(now=30.0) and link.next_try == 55.0  # capped at 25 s
        link.check_cmd = ["true"]
        assert link.ensure_up(now=31.0) and link.failures == 0 and link.state == "up"
    finally:
        modem.close()
        sim.close()
