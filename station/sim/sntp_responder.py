"""A local UDP SNTP server whose clock is shifted by a known offset (tests of the clock check)."""

from __future__ import annotations

import socket
import struct
import threading
import time

from station.clock import to_ntp


class SntpResponder:
    """Answers mode-3 requests on 127.0.0.1 with time.time() + shift_s (stratum 2)."""

    def __init__(self, shift_s: float = 0.0, silent: bool = False) -> None:
        self.shift_s = shift_s
        self.silent = silent
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port: int = self.sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sntp", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, peer = self.sock.recvfrom(512)
            except (TimeoutError, OSError):
                continue
            if self.silent or len(data) < 48 or data[0] & 0x7 != 3:
                continue
            now = time.time() + self.shift_s
            reply = bytearray(48)
            reply[0] = (0 << 6) | (4 << 3) | 4
            reply[1] = 2
            struct.pack_into("!II", reply, 16, *to_ntp(now - 10))
            reply[24:32] = data[40:48]
            struct.pack_into("!II", reply, 32, *to_ntp(now))
            struct.pack_into("!II", reply, 40, *to_ntp(time.time() + self.shift_s))
            self.sock.sendto(bytes(reply), peer)

    def close(self) -> None:
        """Stop answering."""
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()
