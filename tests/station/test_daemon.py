"""The daemon as a subprocess: capture-now, reload through `config set`, SIGTERM, sd_notify, kill -9 resume."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from shared.fsutil import sha256_file
from shared.wire import load_sidecar
from station.sim.receipt_writer import process_inbox
from tests.station.helpers import cli, wait_for, write_config


def test_capture_now_upload_receipt_and_clean_stop(tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]
                                                   ) -> None:
    config = write_config(tmp_path)
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.settimeout(10)
    proc = start_daemon(config, env={"NOTIFY_SOCKET": str(tmp_path / "notify.sock"),
                                     "WATCHDOG_USEC": "2000000"})
    messages = [notify.recv(4096).decode() for _ in range(2)]
    assert messages[0].startswith("READY=1") and "WATCHDOG=1" in messages
    out = json.loads(cli(config, "capture-now", "--wait-s", "30").stdout)
    assert out["result"] == "stored"
    sidecar_path = tmp_path / "inbox" / f"{out['capture_id']}.jpg.json"
    wait_for(sidecar_path.exists)
    sidecar = load_sidecar(sidecar_path.read_bytes())
    assert sidecar.sensors.battery_v == pytest.approx(12.7)
    assert sha256_file(tmp_path / "inbox" / sidecar.image.file_name) == sidecar.image.sha256
    process_inbox(tmp_path / "inbox", tmp_path / "archive")
    wait_for(lambda: json.loads(cli(config, "queue", "list").stdout)["count"] == 0)
    status = json.loads(cli(config, "status", "--json").stdout)
    assert status["daemon_running"] and status["last_capture"]["capture_id"] == out["capture_id"]
    assert status["next_capture_utc"].startswith(f"{time.gmtime().tm_year + 1}-01-01T00:00")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0
    assert not (tmp_path / "state" / "daemon.pid").exists()
    assert "event=stopped" in cli(config, "logs", "-n", "5").stdout
    notify.close()


def test_config_set_reloads_the_running_daemon(tmp_path: Path,
                                               start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path)
    start_daemon(config)
    done = json.loads(cli(config, "config", "set", "schedule.capture_cron", "30 6 * * *").stdout)
    assert done["daemon_reloaded"] is True
    wait_for(lambda: "T06:30:00" in (json.loads((tmp_path / "state" / "status.json").read_text())
                                     .get("next_capture_utc") or ""))
    bad = cli(config, "config", "set", "rules.min_battery_v", "'twelve'", check=False)
    assert bad.returncode == 1 and "rules.min_battery_v" in bad.stderr
    assert "30 6 * * *" in config.read_text()  # the refused change wrote nothing


def test_battery_rule_skips_and_force_overrides(tmp_path: Path,
                                                start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path, rules__min_battery_v=13.0)
    start_daemon(config)
    skipped = cli(config, "capture-now", "--wait-s", "30", check=False)
    assert skipped.returncode == 1 and json.loads(skipped.stdout)["reason"] == "battery_low"
    assert json.loads(cli(config, "capture-now", "--force", "--wait-s", "30").stdout)["result"] == "stored"
    assert json.loads(cli(config, "status", "--json").stdout)["skipped"] == {"battery_low": 1}


def test_kill_9_mid_upload_resumes_from_the_servers_prefix(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path, camera={"type": "fake", "image_bytes": 1_500_000},
                          upload={"poll_interval_s": 0.2, "bandwidth_limit_bytes_s": 600_000,
                                  "transport": {"type": "folder", "path": str(tmp_path / "inbox")}})
    proc = start_daemon(config)
    out = json.loads(cli(config, "capture-now", "--wait-s", "30").stdout)
    part = tmp_path / "inbox" / f"{out['capture_id']}.jpg.part"
    wait_for(lambda: part.exists() and part.stat().st_size > 300_000)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    cut_at = part.stat().st_size
    assert cut_at < 1_500_000
    start_daemon(config)
    sidecar_path = tmp_path / "inbox" / f"{out['capture_id']}.jpg.json"
    wait_for(sidecar_path.exists, timeout_s=30)
    sidecar = load_sidecar(sidecar_path.read_bytes())
    assert sha256_file(tmp_path / "inbox" / sidecar.image.file_name) == sidecar.image.sha256
    log = (tmp_path / "state" / "daemon.log").read_text()
    resumed = [line for line in log.splitlines() if "event=resume" in line]
    assert resumed and int(resumed[0].split("offset=")[1].split()[0]) > 0


def test_commands_refuse_bad_input_clearly(tmp_path: Path) -> None:
    missing = cli(tmp_path / "nope.toml", "status", check=False)
    assert missing.returncode == 1 and "nope.toml" in missing.stderr
    config = write_config(tmp_path)
    no_daemon = cli(config, "capture-now", check=False)
    assert no_daemon.returncode == 1 and "no station daemon is running" in no_daemon.stderr
    unknown = cli(config, "config", "set", "camera.colour", "red", check=False)
    assert unknown.returncode == 1 and "camera.colour" in unknown.stderr
    assert cli(config, "queue", "retry", "nothere", check=False).returncode == 1
    status = json.loads(cli(config, "status", "--json").stdout)
    assert status["daemon_running"] is False and status["queue"]["count"] == 0


def test_pty_sensor_board_and_modem_reach_status_and_sidecar(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    from shared.wire import SensorReadings
    from station.sim.pty_device import ModemSim, SensorSim

    sensors = SensorSim(SensorReadings(battery_v=12.2, box_temperature_c=-3.0, camera_temperature_c=-2.5,
                                       humidity_pct=71.0), garbage_lines=2)
    modem = ModemSim(csq=14, operator="AlpNet")
    try:
        config = write_config(tmp_path, sensors={"type": "serial", "port": sensors.port, "timeout_s": 2.0},
                              modem={"type": "serial", "port": modem.port, "timeout_s": 2.0})
        start_daemon(config)
        wait_for(lambda: (json.loads((tmp_path / "state" / "status.json").read_text()).get("modem") or {})
                 .get("csq") == 14)
        out = json.loads(cli(config, "capture-now", "--wait-s", "30").stdout)
        status = json.loads(cli(config, "status", "--json").stdout)
        assert status["modem"]["operator"] == "AlpNet" and status["modem"]["rssi_dbm"] == -85
        assert status["sensors"]["box_temperature_c"] == pytest.approx(-3.0)
        # no receipts in this test, so the capture stays in the spool
        sidecar = json.loads((tmp_path / "spool" / "queue" / f"{out['capture_id']}.jpg.json").read_text())
        assert sidecar["sensors"]["humidity_pct"] == pytest.approx(71.0)
    finally:
        sensors.close()
        modem.close()


def test_sigterm_mid_upload_abandons_safely_and_the_restart_completes(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path, camera={"type": "fake", "image_bytes": 2_000_000},
                          upload={"poll_interval_s": 0.2, "bandwidth_limit_bytes_s": 500_000,
                                  "transport": {"type": "folder", "path": str(tmp_path / "inbox")}})
    proc = start_daemon(config)
    out = json.loads(cli(config, "capture-now", "--wait-s", "30").stdout)
    part = tmp_path / "inbox" / f"{out['capture_id']}.jpg.part"
    wait_for(lambda: part.exists() and part.stat().st_size > 200_000)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(20) == 0
    assert part.exists() and part.stat().st_size < 2_000_000  # abandoned between chunks, prefix kept
    assert "upload_abandoned" in (tmp_path / "state" / "daemon.log").read_text()
    start_daemon(config)
    wait_for((tmp_path / "inbox" / f"{out['capture_id']}.jpg.json").exists, timeout_s=30)


def test_six_field_cron_fires_every_few_seconds(tmp_path: Path,
                                                start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path, schedule={"capture_cron": "*/2 * * * * *", "misfire_grace_s": 5})
    start_daemon(config)
    wait_for(lambda: len(list((tmp_path / "inbox").glob("*.jpg.json"))) >= 2, timeout_s=30)
    names = sorted(p.name for p in (tmp_path / "inbox").glob("*.jpg.json"))
    seconds = [int(n[13:15]) for n in names]  # YYYYMMDDTHHMMSS: both shots on even seconds
    assert all(s % 2 == 0 for s in seconds)


def test_kill_9_during_a_hung_shot_leaves_no_process_and_a_clean_spool(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path, camera={"type": "fake", "faults": ["hang"], "hang_s": 60,
                                            "capture_timeout_s": 60, "image_bytes": 1000})
    proc = start_daemon(config)
    cli(config, "capture-now")
    queue = tmp_path / "spool" / "queue"
    wait_for(lambda: any(p.name.endswith(".hang-pid") for p in queue.iterdir()))
    marker = next(p for p in queue.iterdir() if p.name.endswith(".hang-pid"))
    wait_for(lambda: marker.read_text() != "")
    shot_pid = int(marker.read_text())
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    def shot_gone() -> bool:
        try:
            stat = Path(f"/proc/{shot_pid}/stat").read_text()
        except FileNotFoundError:
            return True
        return stat.rsplit(")", 1)[1].split()[0] == "Z"

    wait_for(shot_gone, timeout_s=10)
    start_daemon(config)  # the request survived the kill and runs again; the fault script restarts: hangs
    wait_for(lambda: not marker.exists())  # crash leftovers are dropped on start
    status = json.loads(cli(config, "status", "--json").stdout)
    assert status["queue"]["count"] == 0 and status["queue"]["orphans"] == 0


def test_queue_list_and_retry_clear_a_quarantine_without_a_daemon(tmp_path: Path) -> None:
    from shared.config.station import SpoolSection
    from station.spool import Spool
    from tests.station.helpers import store_fake_capture

    config = write_config(tmp_path)
    spool = Spool(tmp_path / "spool", SpoolSection())
    capture = store_fake_capture(spool)
    (spool.queue_dir / "broken.jpg").write_bytes(b"x")
    (spool.queue_dir / "broken.jpg.json").write_text("{not json")  # a damaged sidecar is skipped, not fatal
    spool.set_state(capture.capture_id, quarantined=True, reason="unknown station", attempts=2)
    listed = json.loads(cli(config, "queue", "list").stdout)
    assert listed["count"] == 1 and listed["captures"][0]["quarantined"] is True
    assert listed["captures"][0]["reason"] == "unknown station"
    retried = json.loads(cli(config, "queue", "retry", capture.capture_id).stdout)
    assert retried["retried"] == [capture.capture_id]
    assert spool.state(capture.capture_id)["quarantined"] is False


def test_status_keeps_the_last_capture_across_a_kill_9_and_restart(
        tmp_path: Path, start_daemon: Callable[..., subprocess.Popen[bytes]]) -> None:
    config = write_config(tmp_path)
    proc = start_daemon(config)
    shot = json.loads(cli(config, "capture-now", "--wait-s", "30").stdout)
    wait_for(lambda: (json.loads((tmp_path / "state" / "status.json").read_text()).get("last_capture") or {})
             .get("capture_id") == shot["capture_id"])
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    restarted = start_daemon(config)
    wait_for(lambda: json.loads((tmp_path / "state" / "status.json").read_text())["pid"] == restarted.pid)
    last = json.loads(cli(config, "status", "--json").stdout)["last_capture"]
    assert last["capture_id"] == shot["capture_id"] and last["result"] == "stored"
