"""The short human status for a technician on a slow link: one line per topic, sizes in MB, times in UTC."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

MB = 1_000_000


def utc_text(value: Any) -> str:
    """An ISO UTC time from status.json as 'YYYY-MM-DD HH:MM:SS UTC' ('never' when missing)."""
    if not value:
        return "never"
    try:
        when = datetime.fromisoformat(str(value).replace("Z", "+00:00")).astimezone(UTC)
    except ValueError:
        return str(value)
    return when.strftime("%Y-%m-%d %H:%M:%S UTC")


def mb(value: Any) -> str:
    """Bytes as 'N.N MB'."""
    return f"{(value or 0) / MB:.1f} MB"


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    if seconds >= 3600:
        return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"
    if seconds >= 60:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds} s"


def upload_lines(upload: dict[str, Any] | None) -> list[str]:
    """The upload: the file on the link with progress, rate and time left; next retry; last error."""
    if upload is None:
        return ["upload: no transport configured (upload.transport)"]
    lines = []
    current = upload.get("current")
    if isinstance(current, dict) and current.get("total_bytes"):
        done, total, rate = current["done_bytes"], current["total_bytes"], current.get("rate_bytes_s") or 0.0
        left = f", {_duration((total - done) / rate)} left" if rate > 0 else ""
        lines.append(f"upload: sending {current['file']}: {mb(done)} of {mb(total)} ({100 * done / total:.0f} %) "
                     f"at {rate / 1000:.1f} kB/s{left}")
    else:
        lines.append(f"upload: idle; last success {utc_text(upload.get('last_success_utc'))}, "
                     f"{mb(upload.get('bytes_sent_total'))} sent since start")
    if upload.get("consecutive_failures"):
        lines.append(f"  {upload['consecutive_failures']} failed round(s) in a row; next retry "
                     f"{utc_text(upload.get('next_retry_utc')) if upload.get('next_retry_utc') else 'now'}")
    if upload.get("last_error"):
        lines.append(f"  last error: {upload['last_error']}")
    return lines


def summary(status: dict[str, Any], warning: str | None = None) -> str:
    """The whole summary as text (`station status`; `--json` prints the full document instead)."""
    lines = []
    running = status.get("daemon_running")
    state = f"running (pid {status.get('pid')})" if running else "NOT RUNNING"
    if not running and status.get("last_status_said_running"):
        state += " - the last status says it was running: it crashed or was killed (see `station logs`)"
    written = status.get("updated_at_utc")
    lines.append(f"station {status.get('station_id')}: {state}; "
                 + (f"status of {utc_text(written)}" if written else "no status written by the daemon yet"))
    if warning:
        lines.append(f"CONFIG: {warning.removeprefix('warning: ')}")
    last = status.get("last_capture")
    if isinstance(last, dict):
        why = f" ({last['reason']})" if last.get("reason") else ""
        lines.append(f"last shot: {last.get('result')}{why} at {utc_text(last.get('at_utc'))}"
                     f"{' ' + str(last['capture_id']) if last.get('capture_id') else ''}")
    else:
        lines.append("last shot: none yet")
    lines.append(f"next shot: {utc_text(status.get('next_capture_utc'))}")
    if isinstance(status.get("spool_write"), dict):
        lines.append(f"SPOOL WRITE FAILED at {utc_text(status['spool_write'].get('at_utc'))}: "
                     f"{status['spool_write'].get('error')} (captures throttled until there is room)")
    queue = status.get("queue") or {}
    extra = [f"{queue[k]} {k}" for k in ("quarantined", "orphans") if queue.get(k)]
    lines.append(f"queue: {queue.get('count', 0)} picture(s), {mb(queue.get('bytes'))} of "
                 f"{mb(queue.get('quota_bytes'))} quota; {mb(queue.get('free_bytes'))} free on the spool volume"
                 + (f"; {', '.join(extra)}" if extra else ""))
    if "upload" in status:
        lines += upload_lines(status["upload"])
    else:
        lines.append("upload: unknown (the daemon has written no status yet)")
    clock = status.get("clock") or {}
    if clock.get("offset_s") is None:
        clock_text = "never checked" + (f" ({clock['error']})" if clock.get("error") else "")
    else:
        clock_text = f"offset {clock['offset_s']:+.3f} s, {'synced' if clock.get('synced') else 'NOT synced'}"
        if clock.get("error"):
            clock_text += f"; last check failed: {clock['error']}"
    lines.append(f"clock: {clock_text}")
    sensors = status.get("sensors") or {}
    if sensors:
        parts = [f"{label} {sensors[key]}{unit}" for key, label, unit in (
            ("battery_v", "battery", " V"), ("box_temperature_c", "box", " degC"),
            ("camera_temperature_c", "camera", " degC"), ("humidity_pct", "humidity", " %"))
            if sensors.get(key) is not None]
        lines.append("sensors: " + (", ".join(parts) or "no reading") +
                     ("" if sensors.get("ok", True) else f" (FAULT: {sensors.get('error')})"))
    modem = status.get("modem")
    if isinstance(modem, dict):
        if modem.get("csq") is None and modem.get("error"):
            lines.append(f"modem: {modem['error']}; link {status.get('link') or 'not managed'}")
        else:
            lines.append(f"modem: signal {modem.get('rssi_dbm')} dBm (csq {modem.get('csq')}), "
                         f"{modem.get('registration')}, link {status.get('link') or 'not managed'}"
                         + (f" (FAULT: {modem['error']})" if modem.get("error") else ""))
    if status.get("camera_lost"):
        lines.append("CAMERA LOST: the last shot failed after retry, USB reset and power cycle")
    return "\n".join(lines) + "\n"
