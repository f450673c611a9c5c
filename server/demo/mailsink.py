"""A local SMTP server (aiosmtpd) that writes every message it receives as an .eml file: the demo's mail sink."""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

from aiosmtpd.controller import Controller

from shared.fsutil import atomic_write_bytes


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (aiosmtpd's own port=0 breaks its self-check)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


class EmlWriter:
    """aiosmtpd handler: one .eml file per message, numbered in arrival order."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.count = len(list(folder.glob("*.eml")))

    async def handle_DATA(self, server: Any, session: Any, envelope: Any) -> str:
        """Store the message with its envelope recipients."""
        self.count += 1
        header = f"X-Envelope-To: {', '.join(envelope.rcpt_tos)}\r\n".encode()
        atomic_write_bytes(self.folder / f"{self.count:04d}.eml", header + envelope.original_content)
        return "250 Message accepted for delivery"


class MailSink:
    """Start and stop the sink on loopback."""

    def __init__(self, folder: Path, host: str = "127.0.0.1", port: int | None = None) -> None:
        self.host = host
        self.port = port or free_port(host)
        self.handler = EmlWriter(folder)
        self._controller = Controller(self.handler, hostname=host, port=self.port)

    def __enter__(self) -> MailSink:
        self._controller.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._controller.stop()
