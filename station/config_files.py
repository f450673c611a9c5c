"""Files station.toml names that must exist on the box: SFTP key and known_hosts, serial ports, the twin folder."""

from __future__ import annotations

import os
from pathlib import Path

from shared.config.station import SftpTransportConfig, StationConfig, TwinCamera


def missing_files(cfg: StationConfig) -> list[str]:
    """One problem line per named file that does not exist or cannot be read, naming the key and the path."""
    problems: list[str] = []

    def need(key: str, path: str | None, what: str, readable: bool = True) -> None:
        if path is None:
            return
        target = Path(path)
        if not target.exists():
            problems.append(f"key '{key}': {what} {path} does not exist")
        elif readable and not os.access(target, os.R_OK):
            problems.append(f"key '{key}': {what} {path} exists but cannot be read by this user")

    transport = cfg.upload.transport
    if isinstance(transport, SftpTransportConfig):
        need("upload.transport.key_file", transport.key_file, "private key")
        need("upload.transport.known_hosts_file", transport.known_hosts_file, "known_hosts file")
    if cfg.sensors.type == "serial":
        need("sensors.port", cfg.sensors.port, "serial port", readable=False)
    if cfg.modem.type == "serial":
        need("modem.port", cfg.modem.port, "serial port", readable=False)
    if isinstance(cfg.camera, TwinCamera):
        need("camera.twin_dir", cfg.camera.twin_dir, "twin folder")
    return problems
