"""A TCP proxy that cuts every connection after a byte budget (link drops in tests and benches)."""

from __future__ import annotations

import contextlib
import socket
import threading


class CutProxy:
    """Forwards 127.0.0.1:port to a target; the link drops each time another cut_after_bytes went upstream.

    The budget counts across connections (a link that drops every 2 MB, whoever is using it).
    """

    def __init__(self, target_port: int, cut_after_bytes: int | None = None, target_host: str = "127.0.0.1") -> None:
        self.target = (target_host, target_port)
        self.cut_after_bytes = cut_after_bytes
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(8)
        self.listener.settimeout(0.2)
        self.port: int = self.listener.getsockname()[1]
        self.upstream_bytes = 0
        self.cuts = 0
        self._next_cut = cut_after_bytes
        self.down = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._accept, name="cutproxy", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self.listener.accept()
            except (TimeoutError, OSError):
                continue
            if self.down:
                client.close()
                continue
            try:
                server = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            pair = (client, server)
            threading.Thread(target=self._pump, args=(client, server, pair, True), daemon=True).start()
            threading.Thread(target=self._pump, args=(server, client, pair, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, pair: tuple[socket.socket, socket.socket],
              upstream: bool) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                if upstream:
                    with self._lock:
                        cut = self._next_cut is not None and self.upstream_bytes + len(data) >= self._next_cut
                        if cut and self._next_cut is not None and self.cut_after_bytes is not None:
                            data = data[: self._next_cut - self.upstream_bytes]
                            self._next_cut += self.cut_after_bytes
                            self.cuts += 1
                        self.upstream_bytes += len(data)
                    if cut:
                        dst.sendall(data)
                        break
                dst.sendall(data)
        except OSError:
            pass
        for sock in pair:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()

    def close(self) -> None:
        """Stop accepting."""
        self._stop.set()
        self._thread.join(2.0)
        self.listener.close()
